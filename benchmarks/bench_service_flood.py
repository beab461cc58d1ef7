"""The service under abuse: 8 clients flood it with maximum-size and oversized requests while a
good client asks for one action after another; the service's RSS and the good requests'
latency, for each service variant in one run (by default the old 64 MiB request limit beside
the defaults; `--variant FLAGS` names others, e.g. another bulk budget).

Each flooding client is its own process with its own Zenoh session and alternates two payloads
made once: the largest valid batch that fits under the limit (it is served) and garbage 1 MiB
over the limit (refused with `too_large`). The good client sends batch-1 observations back to
back. RSS is sampled every 50 ms from /proc: idle (after a warm-up), the peak during the flood,
and after it (2 s later). A benchmark, not a test: it prints a table.

    .venv/bin/python benchmarks/bench_service_flood.py [--seconds 30] [--variant=FLAGS ...]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import multiprocessing as mp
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
)


@dataclasses.dataclass
class FloodBenchConfig:
    model: str = ""  # empty: the test fixture policy
    seconds: float = 30.0  # flood time per row
    flood_clients: int = 8
    # one row per entry: a service with these extra `gammapilot serve` flags ("" = defaults)
    variants: tuple[str, ...] = ("--max-request-mb 64", "")
    ort_threads: int = 1
    out_dir: str = "runs/bench"
    zenoh_config: str = ""  # the service's --zenoh-config (e.g. transport/link/rx limits)


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _flooder(port: int, limit: int, start_at: float, end_at: float, height: int, width: int,
             q) -> None:
    """Alternate the largest valid request under `limit` and garbage 1 MiB over it."""
    from gammapilot.client import PolicyClient, PolicyClientError, ServerError
    from gammapilot.contract.spec import example_observation
    from gammapilot.contract.wire import encode_request

    n = max(1, limit // len(encode_request(example_observation(1, height, width, 0))))
    big = encode_request(example_observation(n, height, width, 0))
    while len(big) > limit and n > 1:  # the header grows with n: step down until it fits
        n -= 1
        big = encode_request(example_observation(n, height, width, 0))
    over = np.random.default_rng(0).bytes(limit + 1024 * 1024)
    counts: collections.Counter[str] = collections.Counter()
    with PolicyClient(connect=f"tcp/127.0.0.1:{port}", timeout_s=30.0) as client:
        client.wait_ready(60)
        while time.time() < start_at:
            time.sleep(0.001)
        i = 0
        while time.time() < end_at:
            payload, kind = (big, "max") if i % 2 == 0 else (over, "over")
            i += 1
            try:
                client.send_raw(payload)
                counts[f"{kind} ok"] += 1
            except ServerError as e:
                counts[f"{kind} {e.code}"] += 1
            except PolicyClientError as e:
                counts[f"{kind} {type(e).__name__}"] += 1
    q.put(("flood", dict(counts), n))


def _good(port: int, start_at: float, end_at: float, height: int, width: int, q) -> None:
    """Batch-1 predictions back to back through the flood; latencies and failures."""
    from gammapilot.client import PolicyClient
    from gammapilot.contract.spec import example_observation

    obs = {k: v[0] for k, v in example_observation(1, height, width, 0).items()}
    lat, failed = [], 0
    with PolicyClient(connect=f"tcp/127.0.0.1:{port}", timeout_s=10.0) as client:
        client.wait_ready(60)
        for _ in range(20):
            client.predict(obs)
        while time.time() < start_at:
            time.sleep(0.001)
        while time.time() < end_at:
            try:
                lat.append(client.predict(obs).latency_s)
            except Exception:  # counted: the table's "failed" column
                failed += 1
    q.put(("good", lat, failed))


def run_row(model: Path, cfg: FloodBenchConfig, flags: str, spec) -> list[object]:
    from gammapilot.client import PolicyClient

    port = free_port()
    extra = flags.split()
    if cfg.zenoh_config:
        extra += ["--zenoh-config", cfg.zenoh_config]
    ctx = mp.get_context("spawn")  # Zenoh sessions do not survive fork
    with service_process(model, port, "--ort-threads", str(cfg.ort_threads), *extra) as proc:
        with PolicyClient(connect=f"tcp/127.0.0.1:{port}") as c:
            card = c.info()
            limit = int(card["max_request_bytes"])
            budget = card.get("bulk_budget_bytes")
            obs = {k: v[0] for k, v in _example(spec).items()}
            for _ in range(50):  # warm-up: allocator pools, onnxruntime arenas
                c.predict(obs)
        idle = _rss_mb(proc.pid)
        q = ctx.Queue()
        start_at = time.time() + 4.0 + 0.5 * cfg.flood_clients  # every process connected
        end_at = start_at + cfg.seconds
        procs = [ctx.Process(target=_flooder, args=(port, limit, start_at, end_at, spec.height,
                                                    spec.width, q))
                 for _ in range(cfg.flood_clients)]
        procs.append(ctx.Process(target=_good, args=(port, start_at, end_at, spec.height,
                                                     spec.width, q)))
        peak = [idle]
        sampling = threading.Event()

        def sample() -> None:
            while not sampling.is_set():
                peak[0] = max(peak[0], _rss_mb(proc.pid))
                time.sleep(0.05)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        for p in procs:
            p.start()
        results = [q.get(timeout=cfg.seconds + 300) for _ in procs]
        for p in procs:
            p.join(60)
        time.sleep(2.0)
        sampling.set()
        sampler.join(5)
        after = _rss_mb(proc.pid)
    flood = collections.Counter()
    batch_n = 0
    for r in results:
        if r[0] == "flood":
            flood.update(r[1])
            batch_n = r[2]
    (_, lat, failed), = [r for r in results if r[0] == "good"]
    pct = percentiles_ms(lat) if lat else {"p50": float("nan"), "p99": float("nan")}
    return [flags or "(defaults)", f"{limit / 2**20:.1f}",
            "-" if budget is None else f"{budget / 2**20:.1f}", batch_n, idle, peak[0], after,
            len(lat), failed, pct["p50"], pct["p99"],
            1e3 * max(lat) if lat else float("nan"),
            " ".join(f"{k}:{v}" for k, v in sorted(flood.items()))]


def _example(spec):
    from gammapilot.contract.spec import example_observation

    return example_observation(1, spec.height, spec.width, 0)


def main(argv: list[str] | None = None) -> int:
    d = FloodBenchConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default=d.model, help="ONNX policy (default: the test fixture)")
    p.add_argument("--seconds", type=float, default=d.seconds, help="flood seconds per row")
    p.add_argument("--flood-clients", type=int, default=d.flood_clients,
                   help="flooding client processes (default 8)")
    p.add_argument("--variant", dest="variants", action="append", default=None,
                   metavar="FLAGS", help="a row: the service with these extra `gammapilot "
                   "serve` flags (repeat; write --variant='--bulk-budget-mb 8', --variant= for "
                   "the defaults; default: '--max-request-mb 64' and the defaults)")
    p.add_argument("--ort-threads", type=int, default=d.ort_threads,
                   help="onnxruntime threads per call (default 1)")
    p.add_argument("--out-dir", default=d.out_dir, help="where the fixture model is written")
    p.add_argument("--zenoh-config", default=d.zenoh_config, metavar="FILE",
                   help="the service's Zenoh configuration (gammapilot serve --zenoh-config)")
    args = vars(p.parse_args(argv))
    args["variants"] = tuple(args["variants"] if args["variants"] is not None
                             else d.variants)
    cfg = FloodBenchConfig(**args)

    from gammapilot.service.model import PolicyModel

    model_path = Path(cfg.model) if cfg.model else fixture_model(Path(cfg.out_dir), 0)
    spec = PolicyModel(model_path, intra_threads=1).spec
    rows = [run_row(model_path, cfg, flags, spec) for flags in cfg.variants]
    print(f"model {model_path.name} ({spec.height}x{spec.width}); {cfg.flood_clients} clients "
          f"flood for {cfg.seconds:g} s with the largest valid batch under the limit and "
          "garbage 1 MiB over it; one good client sends batch-1 requests back to back")
    print_table(["serve flags", "limit MiB", "bulk budget MiB", "max batch sent",
                 "idle RSS MB", "peak RSS MB", "after RSS MB",
                 "good", "good failed", "good p50 ms", "good p99 ms", "good max ms",
                 "flood outcomes"], rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
