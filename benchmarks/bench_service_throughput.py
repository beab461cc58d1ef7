"""Service throughput with 1, 4 and 8 concurrent clients, with and without micro-batching.

Each client is its own process with its own Zenoh session, sending batch-1 requests back to
back for --seconds. "batching" serves with --max-batch 8, "no batching" with --max-batch 1;
both with the same workers and onnxruntime threads.

    .venv/bin/python benchmarks/bench_service_throughput.py [--model policy.onnx] [--seconds 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp
import sys
import time
from pathlib import Path

from service_common import fixture_model, free_port, print_table, service_process


@dataclasses.dataclass
class ThroughputBenchConfig:
    model: str = ""  # empty: the test fixture policy (see --conv-layers)
    conv_layers: int = 0
    seconds: float = 5.0  # measured time per row
    clients: tuple[int, ...] = (1, 4, 8)
    workers: int = 2
    ort_threads: int = 1
    max_batch: int = 8  # the "batching" rows
    out_dir: str = "runs/bench"


def _client(port: int, seconds: float, start_at: float, height: int, width: int, q) -> None:
    """One client process: back-to-back predictions until the window closes."""
    import numpy as np

    from gammapilot.client import PolicyClient
    from gammapilot.contract.spec import example_observation

    obs = {k: v[0] for k, v in example_observation(1, height, width, 0).items()}
    lat, errors = [], 0
    with PolicyClient(connect=f"tcp/127.0.0.1:{port}", timeout_s=10.0) as client:
        client.wait_ready(30)
        client.predict(obs)
        while time.time() < start_at:
            time.sleep(0.001)
        end = start_at + seconds
        while time.time() < end:
            try:
                lat.append(client.predict(obs).latency_s)
            except Exception:  # counted, not hidden: the table shows the error column
                errors += 1
    q.put((len(lat), errors, float(np.percentile(lat, 50)) if lat else float("nan")))


def run_row(model: Path, cfg: ThroughputBenchConfig, n_clients: int, max_batch: int,
            spec) -> list[object]:
    port = free_port()
    ctx = mp.get_context("spawn")  # Zenoh sessions do not survive fork
    with service_process(model, port, "--max-batch", str(max_batch), "--workers",
                         str(cfg.workers), "--ort-threads", str(cfg.ort_threads),
                         "--queue-bound", "256"):
        q = ctx.Queue()
        start_at = time.time() + 3.0 + 0.3 * n_clients  # all clients connected and warm
        procs = [ctx.Process(target=_client, args=(port, cfg.seconds, start_at, spec.height,
                                                   spec.width, q)) for _ in range(n_clients)]
        for p in procs:
            p.start()
        results = [q.get(timeout=120) for _ in procs]
        for p in procs:
            p.join(30)
    done = sum(r[0] for r in results)
    errors = sum(r[1] for r in results)
    p50 = sorted(r[2] for r in results)[len(results) // 2] * 1e3
    return [n_clients, "on" if max_batch > 1 else "off", done / cfg.seconds, p50, errors]


def main(argv: list[str] | None = None) -> int:
    d = ThroughputBenchConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default=d.model, help="ONNX policy (default: the test fixture)")
    p.add_argument("--conv-layers", type=int, default=d.conv_layers,
                   help="fixture CNN depth (default 0)")
    p.add_argument("--seconds", type=float, default=d.seconds, help="measured seconds per row")
    p.add_argument("--clients", type=int, nargs="+", default=list(d.clients),
                   help="client counts (default 1 4 8)")
    p.add_argument("--workers", type=int, default=d.workers, help="service workers (default 2)")
    p.add_argument("--ort-threads", type=int, default=d.ort_threads,
                   help="onnxruntime threads per call (default 1)")
    p.add_argument("--max-batch", type=int, default=d.max_batch,
                   help="max batch of the batching rows (default 8)")
    p.add_argument("--out-dir", default=d.out_dir, help="where the fixture model is written")
    args = vars(p.parse_args(argv))
    args["clients"] = tuple(args["clients"])
    cfg = ThroughputBenchConfig(**args)

    from tqdm import tqdm

    from gammapilot.service.model import PolicyModel

    model_path = Path(cfg.model) if cfg.model else fixture_model(Path(cfg.out_dir),
                                                                 cfg.conv_layers)
    spec = PolicyModel(model_path, intra_threads=1).spec
    plan = [(n, mb) for n in cfg.clients for mb in (1, cfg.max_batch)]
    rows = [run_row(model_path, cfg, n, mb, spec)
            for n, mb in tqdm(plan, desc="throughput rows", leave=False, disable=None)]
    print(f"model {model_path.name} ({spec.height}x{spec.width}), batch-1 requests, "
          f"{cfg.seconds:g} s per row, workers {cfg.workers}, ort threads {cfg.ort_threads}, "
          f"max batch {cfg.max_batch} when on")
    print_table(["clients", "batching", "requests/s", "client p50 [ms]", "errors"], rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
