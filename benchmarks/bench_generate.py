"""Demonstrations per minute on this machine, for 1 and 2 workers, and the projected time of
the paper's 250-demonstration set. Prints a table.

    .venv/bin/python benchmarks/bench_generate.py [--demos 8] [--image-size 128]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from gammapilot.sim_harness.collect import GeneratorConfig
from gammapilot.sim_harness.generate import generate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=int, default=8, help="demonstrations per measurement")
    ap.add_argument("--image-size", type=int, default=128, help="square image side [px]")
    ap.add_argument("--workers", default="1,2", help="worker counts to measure")
    args = ap.parse_args()
    cfg = GeneratorConfig(
        n_demos=args.demos, image_height=args.image_size, image_width=args.image_size
    )
    rows = []
    for workers in (int(w) for w in args.workers.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "bench.h5"
            t0 = time.perf_counter()
            stats = generate(cfg, out, workers=workers, progress=False)
            dt = time.perf_counter() - t0
        per_min = args.demos / dt * 60
        rows.append(
            (
                workers,
                args.demos,
                stats["ticks"],
                dt,
                per_min,
                250 / per_min,
                dt / stats["ticks"] * 1e3 * workers,
            )
        )
    print(f"cores: {os.cpu_count()}, image {args.image_size}x{args.image_size}")
    print(
        f"{'workers':>8} {'demos':>6} {'ticks':>6} {'seconds':>8} {'demos/min':>10} "
        f"{'250 demos [min]':>16} {'ms/tick/worker':>15}"
    )
    for w, n, t, dt, pm, proj, mspt in rows:
        print(f"{w:8d} {n:6d} {t:6d} {dt:8.1f} {pm:10.1f} {proj:16.1f} {mspt:15.1f}")


if __name__ == "__main__":
    main()
