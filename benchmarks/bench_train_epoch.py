"""Time per training epoch of each config on this machine, on a synthetic set the size of the
paper's (250 demonstrations; train split 120 of them), 128x128 camera images.

For each config: times `--steps` training steps at its batch size (after one warm-up step) and
one validation pass estimate, then extrapolates to the train split's size; with --full the
`cpu` config also runs one whole real epoch through training.train. Prints a table.

    .venv/bin/python benchmarks/bench_train_epoch.py [--demos 250 --steps 60 --size 128]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time

import torch
from _synthetic import median_train_step_s, synthetic_file

from gammapilot.training.configuration_gamma import preset
from gammapilot.training.dataset import fit_normalization, read_split
from gammapilot.training.modeling_gamma import build_policy, count_parameters
from gammapilot.training.train import train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--demos", type=int, default=250)
    ap.add_argument("--steps", type=int, default=60, help="frames per demonstration")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--configs", nargs="+", default=["tiny", "cpu", "paper"])
    ap.add_argument("--timed-steps", type=int, default=4)
    ap.add_argument("--full", action="store_true", help="also run one real epoch of `cpu`")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    path = synthetic_file(a.demos, a.steps, a.size)
    rows = []
    for name in a.configs:
        cfg = preset(name)
        pc = cfg.policy
        hw = pc.image_hw
        data = read_split(path, "train", pc.action_horizon, hw, max_demos=12)
        model = build_policy(pc)
        model.set_normalization(fit_normalization(data))
        bs = cfg.train.batch_size
        b = data.batch(torch.arange(min(bs, len(data))))
        step = median_train_step_s(model, b, a.timed_steps)
        model.eval()
        with torch.no_grad():
            t0 = time.perf_counter()
            model(b)
            fwd = time.perf_counter() - t0
        n_train = round(a.demos * 0.48) * a.steps
        n_val = round(a.demos * 0.16) * a.steps
        epoch = math.ceil(n_train / bs) * step + math.ceil(n_val / bs) * fwd
        rows.append((name, f"{hw[0]}x{hw[1]}", count_parameters(model) / 1e6, bs,
                     1e3 * step / bs, epoch, epoch * cfg.train.epochs / 60, cfg.train.epochs))
    print(f"\ntraining cost on this machine ({torch.get_num_threads()} threads), synthetic "
          f"{a.demos} demos x {a.steps} frames at {a.size}x{a.size}; train split "
          f"{round(a.demos * 0.48) * a.steps} samples")
    print("| config | input | params [M] | batch | ms / train sample | s / epoch (est.) | "
          "epochs | total [min] (est.) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.2f} | {r[3]} | {r[4]:.2f} | {r[5]:.0f} | {r[7]} | "
              f"{r[6]:.0f} |")
    if a.full:
        cfg = preset("cpu")
        cfg.train.epochs = 1
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            s = train(path, tmp, cfg, device="cpu", progress=False)
            total = time.perf_counter() - t0
        print(f"\ncpu config, one real epoch: {s['epoch_time_s']:.1f} s (train + validation), "
              f"{total:.1f} s including loading and hashing the file")


if __name__ == "__main__":
    main()
