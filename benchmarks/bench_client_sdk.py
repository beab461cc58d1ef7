"""The client SDK's own cost per call: PolicyClient's steps in the calling thread's CPU time.

`time.thread_time` counts only this thread's work, so a loaded machine's neighbours move it far
less than wall time (which is printed too). Rows, each timed in blocks taken in turn:
- `new_request_id`, `encode_request` without and with the model's spec (the validation
  included), `decode_response` of the service's answer (with its checks);
- a raw Zenoh session's round trip with pre-encoded request bytes (no SDK) and
  `PolicyClient.predict` against the same service; their difference is what the SDK adds.

`--against DIR` runs the same rows for the code in DIR (another worktree, e.g. the base
branch) in a second worker process, the two workers alternating block by block against one
service, so both see the same machine:

    .venv/bin/python benchmarks/bench_client_sdk.py --against /work/wt-base [--rounds 20]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from service_common import fixture_model, free_port, print_table, service_process

ROWS = ("new_request_id", "encode_request (validates)", "encode_request, spec (validates)",
        "decode_response (checks)", "raw session round trip", "PolicyClient.predict")


def _worker(code: str, port: int) -> None:
    """Serve `run N` lines on stdin: N calls of every row, JSON of thread-CPU and wall ns."""
    from bench_service_latency import _get, _session  # (puts this checkout on sys.path)

    sys.path.insert(0, code)  # ahead of it, before the first import of the code under test

    from gammapilot.client import PolicyClient
    from gammapilot.contract import keys
    from gammapilot.contract.spec import example_observation
    from gammapilot.contract.wire import (
        decode_response,
        encode_request,
        encode_response,
        new_request_id,
    )

    where = Path(sys.modules["gammapilot.client"].__file__).resolve()
    assert where.is_relative_to(Path(code).resolve()), f"imported {where}, not from {code}"
    with _session(port) as raw, PolicyClient(connect=f"tcp/127.0.0.1:{port}",
                                              timeout_s=5.0) as client:
        client.wait_ready(30)
        spec = client.model_spec()
        batched = example_observation(1, spec.height, spec.width, 0,
                                      history_length=spec.history_length)
        single = {k: v[0] for k, v in batched.items()}
        request = encode_request(batched)
        response = encode_response(np.zeros((1, 7), np.float32), np.ones((1, 7), np.float32),
                                   "0" * 32, "m", done=np.zeros(1, np.float32)
                                   if spec.stop_output else None)
        infer = keys.infer_key(keys.DEFAULT_NAMESPACE)
        calls = dict(zip(ROWS, (
            new_request_id,
            lambda: encode_request(single),
            lambda: encode_request(single, spec=spec),
            lambda: decode_response(response),
            lambda: _get(raw, infer, request),
            lambda: client.predict(single),
        ), strict=True))
        deadline = time.monotonic() + 10
        while not client.known_replicas() and time.monotonic() < deadline:
            time.sleep(0.05)  # predict spreads over the replicas it knows, as a harness's does
        print(json.dumps({"ready": str(where.parent.parent)}), flush=True)
        for line in sys.stdin:
            n = int(line.split()[1])
            out = {}
            for name, fn in calls.items():
                cpu, wall = [], []
                for _ in range(n):
                    c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
                    fn()
                    wall.append(time.perf_counter_ns() - w0)
                    cpu.append(time.thread_time_ns() - c0)
                out[name] = [cpu, wall]
            print(json.dumps(out), flush=True)


def main(argv: list[str] | None = None) -> int:
    here = Path(__file__).resolve().parents[1]
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--against", default="", help="a second checkout to compare (e.g. the base)")
    p.add_argument("--rounds", type=int, default=20, help="blocks per worker (default 20)")
    p.add_argument("--block", type=int, default=100, help="calls of each row a block")
    p.add_argument("--warmup", type=int, default=2, help="untimed blocks first")
    p.add_argument("--out-dir", default="runs/bench", help="where the fixture model goes")
    p.add_argument("--worker", default="", help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        _worker(args.worker, args.port)
        return 0

    codes = [str(here)] + ([str(Path(args.against).resolve())] if args.against else [])
    model = fixture_model(Path(args.out_dir), 0)
    port = free_port()
    with service_process(model, port):
        workers = [subprocess.Popen(
            [sys.executable, __file__, "--worker", code, "--port", str(port)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=here,
        ) for code in codes]
        try:
            for w in workers:
                json.loads(w.stdout.readline())
            got = [{name: [[], []] for name in ROWS} for _ in workers]
            for i in range(args.warmup + args.rounds):
                order = workers if i % 2 == 0 else workers[::-1]
                for w in order:
                    w.stdin.write(f"run {args.block}\n")
                    w.stdin.flush()
                    block = json.loads(w.stdout.readline())
                    if i >= args.warmup:
                        for name, (cpu, wall) in block.items():
                            got[workers.index(w)][name][0] += cpu
                            got[workers.index(w)][name][1] += wall
        finally:
            for w in workers:
                w.stdin.close()
                w.wait(30)

    def p50_us(xs: list[int]) -> float:
        return float(np.median(xs)) / 1e3

    labels = ["this checkout"] + ([f"{args.against}"] if args.against else [])
    print(f"{args.rounds} blocks x {args.block} calls per row and checkout, alternating; "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())} at the end")
    for label, code in zip(labels, codes, strict=True):
        print(f"  {label}: {code}")
    heads = ["step (p50 per call)"]
    for label in labels:
        heads += [f"CPU [us] {label}", f"wall [us] {label}"]
    rows = []
    for name in ROWS:
        rows.append([name] + [v for g in got for v in (p50_us(g[name][0]), p50_us(g[name][1]))])
    sdk = ["predict - raw round trip"]
    for g in got:
        sdk += [p50_us(g[ROWS[-1]][0]) - p50_us(g[ROWS[-2]][0]),
                p50_us(g[ROWS[-1]][1]) - p50_us(g[ROWS[-2]][1])]
    print_table(heads, rows + [sdk])
    return 0


if __name__ == "__main__":
    sys.exit(main())
