"""Batch-1 latency: in-process onnxruntime (the floor) vs a round trip through the service.

Same model, same onnxruntime thread count, same run. The service runs as its own process
(`gammapilot serve`) and the client talks to it over TCP loopback. Targets: service overhead
over in-process <= 1 ms at p50, and service p99 <= 2x its p50.

    .venv/bin/python benchmarks/bench_service_latency.py [--model policy.onnx] [--n 2000]
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
from pathlib import Path

from service_common import (
    fixture_model,
    free_port,
    percentiles_ms,
    print_table,
    service_process,
    timed,
)


@dataclasses.dataclass
class LatencyBenchConfig:
    model: str = ""  # empty: the test fixture policy (see --conv-layers)
    conv_layers: int = 0  # fixture only: 0 is a near-free model, so overhead is what shows
    n: int = 2000  # timed calls per row
    warmup: int = 200
    ort_threads: int = 1
    out_dir: str = "runs/bench"  # the fixture model and latency.png go here


def main(argv: list[str] | None = None) -> int:
    d = LatencyBenchConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default=d.model, help="ONNX policy (default: the test fixture)")
    p.add_argument("--conv-layers", type=int, default=d.conv_layers,
                   help="fixture CNN depth (default 0)")
    p.add_argument("--n", type=int, default=d.n, help="timed calls per row (default 2000)")
    p.add_argument("--warmup", type=int, default=d.warmup, help="untimed calls first")
    p.add_argument("--ort-threads", type=int, default=d.ort_threads,
                   help="onnxruntime intra-op threads, both rows (default 1)")
    p.add_argument("--out-dir", default=d.out_dir,
                   help="where the fixture model and latency.png are written (default runs/bench)")
    cfg = LatencyBenchConfig(**vars(p.parse_args(argv)))
    if cfg.n < 10:
        raise SystemExit("bench_service_latency: --n must be >= 10")

    from tqdm import tqdm

    from client import PolicyClient
    from contract.spec import example_observation
    from service.model import PolicyModel

    model_path = Path(cfg.model) if cfg.model else fixture_model(Path(cfg.out_dir),
                                                                 cfg.conv_layers)
    model = PolicyModel(model_path, intra_threads=cfg.ort_threads)
    spec = model.spec
    batched = example_observation(1, spec.height, spec.width, 0)
    single = {k: v[0] for k, v in batched.items()}

    timed(lambda: model.run(batched), cfg.warmup)
    floor = timed(lambda: model.run(batched), cfg.n)

    port = free_port()
    with service_process(model_path, port, "--ort-threads", str(cfg.ort_threads)), \
            PolicyClient(connect=f"tcp/127.0.0.1:{port}", timeout_s=5.0) as client:
        for _ in range(cfg.warmup):
            client.predict(single)
        service = []
        for _ in tqdm(range(cfg.n), desc="service round trips", leave=False, disable=None):
            service.append(client.predict(single).latency_s)

    f, s = percentiles_ms(floor), percentiles_ms(service)
    rows = [
        ["in-process onnxruntime", f["p50"], f["p99"], f["mean"]],
        ["service over TCP loopback", s["p50"], s["p99"], s["mean"]],
        ["overhead (service - floor)", s["p50"] - f["p50"], s["p99"] - f["p99"],
         s["mean"] - f["mean"]],
    ]
    print(f"model {model_path.name} ({spec.height}x{spec.width}), batch 1, "
          f"{cfg.n} calls/row, ort threads {cfg.ort_threads}, python {platform.python_version()}")
    print_table(["path", "p50 [ms]", "p99 [ms]", "mean [ms]"], rows)
    overhead = s["p50"] - f["p50"]
    ratio = s["p99"] / s["p50"]
    print(f"target p50 overhead <= 1 ms: {overhead:.3f} ms -> "
          f"{'met' if overhead <= 1.0 else 'NOT met'}")
    print(f"target service p99 <= 2x p50: {ratio:.2f}x -> {'met' if ratio <= 2.0 else 'NOT met'}")
    print("(a PyTorch eager in-process row belongs to the export room's benchmark)")
    png = plot_cdf(floor, service, Path(cfg.out_dir) / "latency.png", model_path.name)
    print(f"wrote {png}")
    return 0


def plot_cdf(floor: list[float], service: list[float], path: Path, title: str) -> Path:
    """Latency distributions of both paths as empirical CDFs (log time axis)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from contract.atomic import atomic_path

    fig, ax = plt.subplots(figsize=(7, 4))
    for label, samples in (("in-process onnxruntime", floor), ("service, TCP loopback", service)):
        ms = np.sort(np.asarray(samples) * 1e3)
        ax.step(ms, np.arange(1, len(ms) + 1) / len(ms), where="post", label=label)
    ax.set_xscale("log")
    ax.set_xlabel("latency [ms]")
    ax.set_ylabel("fraction of calls")
    ax.set_title(f"batch-1 latency, {title}")
    ax.axhline(0.5, color="grey", lw=0.5)
    ax.axhline(0.99, color="grey", lw=0.5)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return path


if __name__ == "__main__":
    sys.exit(main())
