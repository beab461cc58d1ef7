"""Where the service's CPU and memory go: the service in this process, clients as children.

    .venv/bin/python benchmarks/service_anatomy.py cpu [--n 1500] [--no-inline]
    .venv/bin/python benchmarks/service_anatomy.py memory [--seconds 15] [--shared-memory]

`cpu`: one raw Zenoh session (a child process) sends the fixture request back to back; the CPU
each of the service's threads spent per request (from /proc/self/task, by thread name) and the
client's wall time per request. `memory`: bench_service_flood's 8 flooders and good client
against the service; its RSS by kind of mapping (from /proc/self/smaps: Zenoh's shared-memory
segments under /dev/shm, anonymous memory, the heap, libraries) idle, after the flood, and after
an explicit malloc_trim. A diagnosis, not a test: it prints lines.
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import multiprocessing as mp
import os
import sys
import threading
import time
from pathlib import Path

from service_common import fixture_model, free_port


def _client(port: int, n: int, ready, go) -> None:
    from bench_service_latency import _get, _session

    from gammapilot.contract import keys
    from gammapilot.contract.spec import example_observation
    from gammapilot.contract.wire import encode_request

    req = encode_request(example_observation(1, 128, 128, 0))
    infer = keys.infer_key(keys.DEFAULT_NAMESPACE)
    with _session(port) as s:
        time.sleep(1.0)
        for _ in range(200):
            _get(s, infer, req)
        ready.set()
        go.wait()
        t0 = time.perf_counter()
        for _ in range(n):
            _get(s, infer, req)
        print(f"client: {1e3 * (time.perf_counter() - t0) / n:.3f} ms per request (wall)",
              flush=True)
        ready.set()


def _thread_cpu() -> dict[int, float]:
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            stat = Path(f"/proc/self/task/{tid}/stat").read_text()
        except OSError:
            continue
        f = stat.rsplit(")", 1)[1].split()
        out[int(tid)] = (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    return out


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _anatomy(tag: str) -> None:
    kinds: collections.Counter[str] = collections.Counter()
    segments, kind = set(), "[anon]"
    for line in Path("/proc/self/smaps").read_text().splitlines():
        parts = line.split()
        if "-" in parts[0] and not parts[0].endswith(":"):
            name = parts[5] if len(parts) > 5 else "[anon]"
            if name.startswith("/dev/shm/") and "zenoh" in name:
                kind = "zenoh shared memory"
                segments.add(name)
            elif ".so" in name:
                kind = "libraries"
            else:
                kind = name if name.startswith("[") else "other files"
        elif parts[0] == "Rss:":
            kinds[kind] += int(parts[1])
    print(f"{tag}: RSS {_rss_mb():.0f} MB = " + ", ".join(
        f"{k} {v / 1024:.0f}" for k, v in kinds.most_common(5))
        + f" (zenoh shared-memory segments mapped: {len(segments)})", flush=True)


def _service(model: Path, port: int, **kw):
    from gammapilot.service.config import ServiceConfig
    from gammapilot.service.server import PolicyService

    return PolicyService(ServiceConfig(model=str(model), listen=(f"tcp/127.0.0.1:{port}",),
                                       ort_intra_threads=1, metrics_port=0, **kw))


def cpu(model: Path, n: int, inline: bool) -> None:
    port = free_port()
    with _service(model, port, inline_when_idle=inline):
        ctx = mp.get_context("spawn")
        ready, go = ctx.Event(), ctx.Event()
        p = ctx.Process(target=_client, args=(port, n, ready, go))
        p.start()
        ready.wait(120)
        ready.clear()
        c0 = _thread_cpu()
        go.set()
        ready.wait(600)
        c1 = _thread_cpu()
        names = {t.native_id: t.name for t in threading.enumerate()}
        per: collections.Counter[str] = collections.Counter()
        for tid, v in c1.items():
            name = names.get(tid) or Path(f"/proc/self/task/{tid}/comm").read_text().strip()
            per[name] += v - c0.get(tid, 0.0)
        print(f"service, inline {'on' if inline else 'off'}: CPU {1e3 * sum(per.values()) / n:.3f}"
              " ms per request = " + ", ".join(
                  f"{k} {1e3 * v / n:.3f}" for k, v in per.most_common() if v > 0))
        p.join(60)


def memory(model: Path, seconds: float, shared_memory: bool) -> None:
    from bench_service_flood import _flooder, _good

    from gammapilot.client import PolicyClient
    from gammapilot.contract.spec import example_observation

    port = free_port()
    cfg_file = None
    if shared_memory:
        cfg_file = Path("runs/bench/shared-memory-on.json5")
        cfg_file.parent.mkdir(parents=True, exist_ok=True)
        cfg_file.write_text("{transport: {shared_memory: {enabled: true}}}\n")
    with _service(model, port, zenoh_config=None if cfg_file is None else str(cfg_file)) as svc:
        with PolicyClient(connect=f"tcp/127.0.0.1:{port}") as c:
            c.wait_ready(30)
            limit = int(c.info()["max_request_bytes"])
            obs = {k: v[0] for k, v in example_observation(1, 128, 128, 0).items()}
            for _ in range(50):
                c.predict(obs)
        _anatomy("idle")
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        start_at = time.time() + 8.0
        end_at = start_at + seconds
        procs = [ctx.Process(target=_flooder, args=(port, limit, start_at, end_at, 128, 128, q))
                 for _ in range(8)]
        procs.append(ctx.Process(target=_good, args=(port, start_at, end_at, 128, 128, q)))
        peak, stop = [0.0], threading.Event()

        def sample() -> None:
            while not stop.is_set():
                peak[0] = max(peak[0], _rss_mb())
                time.sleep(0.05)

        threading.Thread(target=sample, daemon=True).start()
        for p in procs:
            p.start()
        results = [q.get(timeout=seconds + 300) for _ in procs]
        for p in procs:
            p.join(60)
        time.sleep(2.0)
        stop.set()
        good = next(r for r in results if r[0] == "good")
        print(f"peak RSS {peak[0]:.0f} MB; counters {svc.counts()}; good answered {len(good[1])},"
              f" failed {good[2]}")
        _anatomy("after the flood")
        ctypes.CDLL(None).malloc_trim(0)
        _anatomy("after malloc_trim(0)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    c = sub.add_parser("cpu", help="CPU per request by service thread")
    c.add_argument("--n", type=int, default=1500)
    c.add_argument("--no-inline", action="store_true", help="--no-inline-when-idle")
    m = sub.add_parser("memory", help="RSS by kind of mapping around a flood")
    m.add_argument("--seconds", type=float, default=15.0)
    m.add_argument("--shared-memory", action="store_true",
                   help="Zenoh's shared memory on in the service (its old default)")
    args = p.parse_args(argv)
    model = fixture_model(Path("runs/bench"), 0)
    if args.what == "cpu":
        cpu(model, args.n, not args.no_inline)
    else:
        memory(model, args.seconds, args.shared_memory)
    return 0


if __name__ == "__main__":
    sys.exit(main())
