"""Shared by the benchmarks: make (once) a synthetic demonstrations file of a given size."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.synthetic_h5 import write_synthetic  # noqa: E402


def synthetic_file(demos: int, steps: int, size: int, folder: str = "runs/synthetic") -> Path:
    """runs/synthetic/syn_<demos>x<steps>_<size>.h5, written on first use (120/40/90-like split)."""
    path = ROOT / folder / f"syn_{demos}x{steps}_{size}.h5"
    if not path.is_file():
        print(f"writing {path} ...", flush=True)
        write_synthetic(path, n_demos=demos, steps=steps, size=size)
    return path


def median_train_step_s(model, batch, steps: int, lr: float = 1e-4) -> float:
    """Median wall time [s] of one AdamW training step on `batch` (the first step, which warms
    up allocators, is not counted)."""
    import time

    import torch

    opt = torch.optim.AdamW(model.parameters(), lr=lr)
    model.train()
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        loss, _ = model(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]
