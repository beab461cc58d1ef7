"""Batch-1 latency: the service against its floor, in-process onnxruntime plus a raw Zenoh
round trip carrying the same bytes, all interleaved in one run; and where the difference goes.

Rows, each call of each row taken in turn (round-robin, the order rotated every round), so a
noisy neighbour hits every row alike:
- in-process onnxruntime (the model alone);
- raw Zenoh echo: the request's bytes to a bare queryable in its own process, which replies
  with the same bytes (the issue's figure), and one that replies with a response-sized payload
  (the bytes the service sends back: the transport the service really uses); both with Zenoh's
  shared memory off, as `gammapilot serve` has it, and a third row with it on (Zenoh's
  default, which local peers then use for payloads over 3 KiB);
- the service, pre-encoded request bytes over a bare session (no client SDK);
- the service through PolicyClient.predict (encode, spread, decode: what a harness pays).

Each server process gets a client session of its own (a Zenoh client routed through one peer
would add a hop). Overhead = service - (in-process + raw echo). Then the service's own steps,
timed in this process on the same request (encode, decode with validation, the batcher's
hand-off to a worker thread and back, the response's encode and decode), to account for it.
Targets (issue 12, item 5): overhead <= 0.2 ms at p50, service p99 <= 1.5 x its p50. On a
shared machine the wall times follow the neighbours; the CPU time each server process spends
per request (from /proc, over the interleaved run, warm-up included) does not, so it is printed
too: the service's CPU beside the echo's is its own work.

    .venv/bin/python benchmarks/bench_service_latency.py [--model policy.onnx] [--n 2000]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import multiprocessing as mp
import os
import platform
import sys
import threading
import time
from pathlib import Path

import numpy as np
from service_common import (
    fixture_model,
    free_port,
    percentiles_ms,
    print_table,
    service_process,
    timed,
)

ECHO_SAME = "bench/echo/same"  # replies with the request's bytes
ECHO_RESPONSE = "bench/echo/response"  # replies with a response-sized payload


@dataclasses.dataclass
class LatencyBenchConfig:
    model: str = ""  # empty: the test fixture policy (see --conv-layers)
    conv_layers: int = 0  # fixture only: 0 is a near-free model, so overhead is what shows
    n: int = 2000  # timed calls per row
    warmup: int = 200
    ort_threads: int = 1
    out_dir: str = "runs/bench"  # the fixture model and latency.png go here
    # one service per entry, each its own rows: more `gammapilot serve` flags ("" = defaults)
    variants: tuple[str, ...] = ("",)


def _echo_server(port: int, response_size: int, ready, stop, shared_memory: bool) -> None:
    """A bare Zenoh queryable in its own process: the transport floor, nothing else. Zenoh's
    shared memory off as in the service (gammapilot serve), or on (Zenoh's default)."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "true" if shared_memory else "false")
    response = b"\0" * response_size

    def same(query: zenoh.Query) -> None:
        with query:
            query.reply(ECHO_SAME, query.payload.to_bytes())

    def sized(query: zenoh.Query) -> None:
        with query:
            query.payload.to_bytes()  # the service copies the payload out too
            query.reply(ECHO_RESPONSE, response)

    with zenoh.open(conf) as session:
        q1 = session.declare_queryable(ECHO_SAME, same, complete=True)
        q2 = session.declare_queryable(ECHO_RESPONSE, sized, complete=True)
        ready.set()
        stop.wait(600)
        q1.undeclare()
        q2.undeclare()


def _session(port: int):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _get(session, key: str, payload: bytes) -> bytes:
    for reply in session.get(key, payload=payload, timeout=5.0):
        if reply.ok is None:
            raise RuntimeError(f"{key}: error reply {reply.err.payload.to_bytes()[:200]!r}")
        return reply.ok.payload.to_bytes()
    raise RuntimeError(f"{key}: no reply")


def cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far [s], from /proc (its threads included)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def interleaved(calls: dict[str, object], n: int, warmup: int) -> dict[str, list[float]]:
    """n timed calls of each, in rounds; each round starts one row later than the last."""
    from tqdm import tqdm

    names = list(calls)
    for _ in range(warmup):
        for name in names:
            calls[name]()
    out: dict[str, list[float]] = {name: [] for name in names}
    for i in tqdm(range(n), desc="interleaved rounds", leave=False, disable=None):
        k = i % len(names)
        for name in names[k:] + names[:k]:
            t0 = time.perf_counter()
            calls[name]()
            out[name].append(time.perf_counter() - t0)
    return out


def handoff_calls(n: int) -> list[float]:
    """The batcher's submit -> worker -> done round trip with a model that does nothing."""
    from gammapilot.contract.spec import example_observation
    from gammapilot.service.batcher import MicroBatcher

    obs = example_observation(1, 8, 8, 0)
    batcher = MicroBatcher(lambda o: (o["pose"], o["pose"], None), max_batch=8, workers=2)
    done = threading.Event()
    try:
        def one() -> None:
            done.clear()
            batcher.submit(obs, lambda out, err, b: done.set())
            if not done.wait(5.0):
                raise RuntimeError("the batcher did not answer within 5 s")

        timed(one, 200)
        return timed(one, n)
    finally:
        batcher.close(5.0)


def main(argv: list[str] | None = None) -> int:
    d = LatencyBenchConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default=d.model, help="ONNX policy (default: the test fixture)")
    p.add_argument("--conv-layers", type=int, default=d.conv_layers,
                   help="fixture CNN depth (default 0)")
    p.add_argument("--n", type=int, default=d.n, help="timed calls per row (default 2000)")
    p.add_argument("--warmup", type=int, default=d.warmup, help="untimed calls of each row first")
    p.add_argument("--ort-threads", type=int, default=d.ort_threads,
                   help="onnxruntime intra-op threads, in-process and service (default 1)")
    p.add_argument("--out-dir", default=d.out_dir,
                   help="where the fixture model and latency.png are written (default runs/bench)")
    p.add_argument("--variant", dest="variants", action="append", default=None,
                   metavar="FLAGS", help="a service with these extra `gammapilot serve` flags, "
                   "its rows interleaved with the others (repeat; write "
                   "--variant=--inline-when-idle; default: one service with the defaults)")
    args = vars(p.parse_args(argv))
    args["variants"] = tuple(args["variants"] or d.variants)
    cfg = LatencyBenchConfig(**args)
    if cfg.n < 10:
        raise SystemExit("bench_service_latency: --n must be >= 10")

    from gammapilot.client import PolicyClient
    from gammapilot.contract import keys
    from gammapilot.contract.spec import example_observation
    from gammapilot.contract.wire import (
        decode_request,
        decode_response,
        encode_request,
        encode_response,
    )
    from gammapilot.service.model import PolicyModel

    model_path = Path(cfg.model) if cfg.model else fixture_model(Path(cfg.out_dir),
                                                                 cfg.conv_layers)
    model = PolicyModel(model_path, intra_threads=cfg.ort_threads)
    spec = model.spec
    batched = example_observation(1, spec.height, spec.width, 0,
                                  history_length=spec.history_length)
    single = {k: v[0] for k, v in batched.items()}
    request = encode_request(batched, spec=spec)
    delta, std, stop = model.run(batched)
    response = encode_response(delta, std, "0" * 32, model.model_version, done=stop)

    ctx = mp.get_context("spawn")  # Zenoh sessions do not survive fork
    echoes, stop_echo = [], ctx.Event()
    for shm in (False, True):
        port, ready = free_port(), ctx.Event()
        proc = ctx.Process(target=_echo_server, daemon=True,
                           args=(port, len(response), ready, stop_echo, shm))
        proc.start()
        if not ready.wait(60):
            raise SystemExit("bench_service_latency: the echo server did not start in 60 s")
        echoes.append((port, proc))
    infer = keys.infer_key(keys.DEFAULT_NAMESPACE)
    try:
        with contextlib.ExitStack() as stack:
            echo_s, shm_s = (stack.enter_context(_session(port)) for port, _ in echoes)
            calls = {
                "in-process onnxruntime": lambda: model.run(batched),
                "raw Zenoh echo, same bytes back": lambda: _get(echo_s, ECHO_SAME, request),
                "raw Zenoh, response-sized reply": lambda: _get(echo_s, ECHO_RESPONSE, request),
                "raw Zenoh echo, shared memory on": lambda: _get(shm_s, ECHO_SAME, request),
            }
            # CPU per request (busy-machine proof): server -> (pid, rows it serves)
            servers = {"raw Zenoh echo": (echoes[0][1].pid, 2),
                       "raw Zenoh echo, shared memory on": (echoes[1][1].pid, 1)}
            for flags in cfg.variants:
                port = free_port()
                proc = stack.enter_context(service_process(
                    model_path, port, "--ort-threads", str(cfg.ort_threads), *flags.split()))
                servers[f"service [{flags}]" if len(cfg.variants) > 1 else "service"] = (
                    proc.pid, 2)
                raw_s = stack.enter_context(_session(port))
                client = stack.enter_context(
                    PolicyClient(connect=f"tcp/127.0.0.1:{port}", timeout_s=5.0))
                client.wait_ready(30)
                tag = f" [{flags}]" if len(cfg.variants) > 1 else ""
                calls[f"service, raw session (bytes){tag}"] = (
                    lambda s=raw_s: _get(s, infer, request))
                calls[f"service, PolicyClient.predict{tag}"] = (
                    lambda c=client: c.predict(single))
            cpu0 = {name: cpu_s(pid) for name, (pid, _) in servers.items()}
            t = interleaved(calls, cfg.n, cfg.warmup)
            cpu = {name: (cpu_s(pid) - cpu0[name]) / (rows * (cfg.n + cfg.warmup))
                   for name, (pid, rows) in servers.items()}
    finally:
        stop_echo.set()
        for _, proc in echoes:
            proc.join(10)

    stages = {
        "client: encode_request (validates)": timed(
            lambda: encode_request(single, spec=spec), cfg.n),
        "service: decode_request (validates)": timed(
            lambda: decode_request(request, spec, len(request)), cfg.n),
        "service: batcher hand-off and back": handoff_calls(cfg.n),
        "service: encode_response": timed(
            lambda: encode_response(delta, std, "0" * 32, model.model_version, done=stop), cfg.n),
        "client: decode_response": timed(lambda: decode_response(response), cfg.n),
    }

    pct = {name: percentiles_ms(v) for name, v in t.items()}
    names = list(t)
    floor_p50 = pct[names[0]]["p50"]
    print(f"model {model_path.name} ({spec.height}x{spec.width}), batch 1, request "
          f"{len(request)} B, response {len(response)} B, {cfg.n} interleaved calls/row, "
          f"ort threads {cfg.ort_threads}, python {platform.python_version()}, load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())} at the end")
    rows = [[name, pct[name]["p50"], pct[name]["p99"], pct[name]["mean"],
             pct[name]["p99"] / pct[name]["p50"]] for name in names]
    print_table(["path", "p50 [ms]", "p99 [ms]", "mean [ms]", "p99/p50"], rows)
    print()
    print_table(["server process", "CPU per request [ms]"],
                [[name, 1e3 * c] for name, c in cpu.items()])
    print()
    sp = {name: percentiles_ms(v) for name, v in stages.items()}
    print_table(["step (timed alone, this process)", "p50 [ms]", "p99 [ms]"],
                [[name, s["p50"], s["p99"]] for name, s in sp.items()])
    print()
    same, sized = pct[names[1]]["p50"], pct[names[2]]["p50"]
    rows = []
    for raw_name, sdk_name in zip(names[4::2], names[5::2], strict=True):
        rows += [[f"{raw_name} - onnxruntime - echo", pct[raw_name]["p50"] - floor_p50 - same],
                 [f"{sdk_name} - onnxruntime - echo", pct[sdk_name]["p50"] - floor_p50 - same],
                 [f"{sdk_name} - onnxruntime - response-sized",
                  pct[sdk_name]["p50"] - floor_p50 - sized]]
    rows.append(["the steps above, summed", sum(s["p50"] for s in sp.values())])
    print_table(["overhead at p50", "ms"], rows)
    for sdk_name in names[5::2]:
        over = pct[sdk_name]["p50"] - floor_p50 - same
        ratio = pct[sdk_name]["p99"] / pct[sdk_name]["p50"]
        print(f"{sdk_name}: overhead <= 0.2 ms: {over:.3f} ms -> "
              f"{'met' if over <= 0.2 else 'NOT met'}; p99 <= 1.5 x p50: {ratio:.2f}x -> "
              f"{'met' if ratio <= 1.5 else 'NOT met'}")
    png = plot_cdf(t, Path(cfg.out_dir) / "latency.png", model_path.name)
    print(f"wrote {png}")
    return 0


def plot_cdf(samples: dict[str, list[float]], path: Path, title: str) -> Path:
    """Latency distributions of every row as empirical CDFs (log time axis)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gammapilot.contract.atomic import atomic_path

    fig, ax = plt.subplots(figsize=(7, 4))
    for label, xs in samples.items():
        ms = np.sort(np.asarray(xs) * 1e3)
        ax.step(ms, np.arange(1, len(ms) + 1) / len(ms), where="post", label=label)
    ax.set_xscale("log")
    ax.set_xlabel("latency [ms]")
    ax.set_ylabel("fraction of calls")
    ax.set_title(f"batch-1 latency, {title}")
    ax.axhline(0.5, color="grey", lw=0.5)
    ax.axhline(0.99, color="grey", lw=0.5)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return path


if __name__ == "__main__":
    sys.exit(main())
