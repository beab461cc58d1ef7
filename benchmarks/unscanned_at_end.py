"""What the coverage features say along the expert's own scans: for each demonstration of a
split, the share of the visible target not yet scanned (`ProbeChannels.unscanned`, at the
preset's radius and at 1.5 x) at the first tick, half way, 5 ticks before the end and at the
last tick, and the summary over the split. Prints a table.

    .venv/bin/python benchmarks/unscanned_at_end.py runs/data/demos.h5 --split valid
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gammapilot.training.configuration_gamma import PRESETS, preset
from gammapilot.training.dataset import camera_intrinsics, dataset_attrs, read_split
from gammapilot.training.modeling_gamma import build_policy


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", nargs="?", default="runs/data/demos.h5", help="demonstrations HDF5")
    ap.add_argument("--split", default="valid", choices=["train", "valid", "test"])
    ap.add_argument("--config", default="coverage", choices=PRESETS,
                    help="the preset whose image size, history and radius to use")
    args = ap.parse_args()
    pc = preset(args.config).policy
    if not pc.history_length:
        ap.error(f"--config {args.config}: has no scan memory, so nothing counts as scanned")
    data = read_split(args.data, args.split, pc.action_horizon, pc.image_hw,
                      history=(pc.history_length, pc.history_stride))
    model = build_policy(pc)
    attrs = dataset_attrs(args.data)
    model.set_camera(camera_intrinsics(args.data),
                     (int(attrs["image_height"]), int(attrs["image_width"])))
    starts = data.start.numpy()
    lengths = np.diff(np.concatenate([starts, [len(data)]]))
    rows = []
    with torch.no_grad():
        for s, n in zip(starts, lengths, strict=True):
            b = data.batch(torch.arange(s, s + n))
            _, f = model.probe.unscanned(b["image"][:, 3], b["image"][:, 4], b["pose"],
                                         b["history"], pc.coverage_radius_m)
            f = f.numpy()
            rows.append((int(n), f[0, 0], f[n // 2, 0], f[max(n - 6, 0), 0], f[-1, 0], f[-1, 2],
                         f[-1, 4]))
    rows.sort()
    print(f"| ticks | share at r: start | half way | 5 before the end | last | last at 1.5 r "
          f"| visible target cm^2 (last) |  ({args.split}, r = {100 * pc.coverage_radius_m} cm)")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print("| {} | {:.3f} | {:.3f} | {:.3f} | {:.3f} | {:.3f} | {:.2f} |".format(*r))
    a = np.array(rows)
    for name, col in (("last, at r", 4), ("last, at 1.5 r", 5), ("5 before the end, at r", 3)):
        v = a[:, col]
        print(f"{name}: median {np.median(v):.3f}, range {v.min():.3f}-{v.max():.3f} "
              f"({len(v)} demonstrations)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
