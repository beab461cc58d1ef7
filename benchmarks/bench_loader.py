"""Loader benchmark: HDF5 decode into memory, then batch assembly + augmentation per epoch,
against the training step it feeds. Prints a table; the loader should cost a small fraction.

    .venv/bin/python benchmarks/bench_loader.py [--demos 250 --steps 60 --size 128]
"""

from __future__ import annotations

import argparse
import time

import torch
from _synthetic import median_train_step_s, synthetic_file

from gammapilot.training.configuration_gamma import preset
from gammapilot.training.dataset import augment_batch, fit_normalization, read_split
from gammapilot.training.modeling_gamma import build_policy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--demos", type=int, default=250)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--config", default="cpu", choices=["tiny", "cpu", "paper"])
    ap.add_argument("--train-steps", type=int, default=5, help="training steps to time")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    path = synthetic_file(a.demos, a.steps, a.size)
    cfg = preset(a.config)
    hw = cfg.policy.image_hw
    t0 = time.perf_counter()
    data = read_split(path, "train", cfg.policy.action_horizon, hw, progress=True)
    t_load = time.perf_counter() - t0
    bs = cfg.train.batch_size
    g = torch.Generator().manual_seed(0)
    perm = torch.randperm(len(data), generator=g)
    t0 = time.perf_counter()
    n_batches = 0
    for s in range(0, len(data), bs):
        augment_batch(data.batch(perm[s : s + bs]), cfg.train.augment, g)
        n_batches += 1
    t_batches = time.perf_counter() - t0
    model = build_policy(cfg.policy)
    model.set_normalization(fit_normalization(data))
    b = augment_batch(data.batch(perm[:bs]), cfg.train.augment, g)
    t_step = median_train_step_s(model, b, a.train_steps)
    n = len(data)
    print(f"\nloader benchmark: {path.name}, train split {n} samples, config {a.config} "
          f"(input {hw[0]}x{hw[1]}, batch {bs}), torch threads {torch.get_num_threads()}")
    print("| stage | time | per sample | samples/s |")
    print("|---|---|---|---|")
    print(f"| HDF5 decode + pool into memory (once) | {t_load:.1f} s | {1e3 * t_load / n:.2f} ms "
          f"| {n / t_load:.0f} |")
    print(f"| batch assembly + augmentation (per epoch) | {t_batches:.2f} s | "
          f"{1e3 * t_batches / n:.3f} ms | {n / t_batches:.0f} |")
    print(f"| training step (forward+backward+AdamW) | {t_step * n_batches:.1f} s/epoch | "
          f"{1e3 * t_step / bs:.2f} ms | {bs / t_step:.0f} |")
    print(f"\nloader share of an epoch: {100 * t_batches / (t_batches + t_step * n_batches):.1f} %")


if __name__ == "__main__":
    main()
