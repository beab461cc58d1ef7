"""What another view would tell about two nodes close together: the Cramer-Rao bound on their
positions (client.localise.position_bound, the localiser's own model) from a raster over flat
tissue, and from the same raster with one more look of each kind (a pass along the pair and
one across it at the 3 cm standoff, two passes tilted to either side, a pass nearer the
tissue). Counts are not drawn: the bound is what the scan's geometry allows at any draw.

    .venv/bin/python studies/pair_views.py [--separations-cm 1 1.5 2] [--depth-cm 1]

The raster: lines 1 cm apart, 6 cm long, at 1 cm/s and 10 Hz (a tick a millimetre), the probe
pointing down; the pair on the middle line's side, along the lines; 2 cps of background.
Prints, per separation, the mean over the two nodes of the bound's 3-D RMS [mm] and the ticks.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gammapilot.client.gamma import ProbeModel
from gammapilot.client.localise import Scan, position_bound


def line(start, end, standoff_m: float = 0.03, tilt_deg: float = 0.0, step_m: float = 0.001):
    """(faces, axes, surface points) of a straight pass over flat tissue (z = 0): the axis
    tilted `tilt_deg` to the pass's left (negative: right), meeting the tissue `standoff_m`
    from the face along it, over the line from `start` to `end` (x-y, m)."""
    a, b = np.asarray(start, float), np.asarray(end, float)
    n = round(float(np.linalg.norm(b - a)) / step_m) + 1
    xy = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    d = (b - a) / np.linalg.norm(b - a)
    left, t = np.array([-d[1], d[0]]), np.radians(tilt_deg)
    axis = np.tile([np.sin(t) * left[0], np.sin(t) * left[1], -np.cos(t)], (n, 1))
    surface = np.column_stack([xy, np.zeros(n)])
    return surface - standoff_m * axis, axis, surface


def bound_mm(parts, probe: ProbeModel, nodes: np.ndarray, activity_mbq: float) -> float:
    """The mean over the nodes of the Cramer-Rao bound's 3-D RMS [mm] from the passes."""
    face, axis, surface = (np.concatenate([p[k] for p in parts]) for k in range(3))
    scan = Scan(face, axis, surface, np.zeros(len(face)), 0.1)
    fixed = np.full((1, len(face)), scan.dt)  # the background, 2 cps
    cov = position_bound(scan, probe, nodes, np.full(len(nodes), activity_mbq), fixed,
                         np.array([2.0]))
    return float(np.mean(1000 * np.sqrt(np.trace(cov, axis1=1, axis2=2))))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--separations-cm", type=float, nargs="+", default=[1.0, 1.5, 2.0])
    ap.add_argument("--depth-cm", type=float, default=1.0)
    ap.add_argument("--activity-mbq", type=float, default=2.0, help="each node's")
    ap.add_argument("--lines", type=int, default=5, help="raster lines, 1 cm apart")
    ap.add_argument("--offset-mm", type=float, default=3.0,
                    help="the pair's distance beside the middle line")
    args = ap.parse_args()
    if args.lines < 1 or min(args.separations_cm) <= 0:
        ap.error("--lines must be >= 1 and the separations > 0")
    probe = ProbeModel()
    ys = 0.01 * (np.arange(args.lines) - (args.lines - 1) / 2)
    raster = [line([-0.03, y], [0.03, y]) for y in ys]
    y0 = args.offset_mm / 1000
    along, across = ([-0.03, y0], [0.03, y0]), ([0.0, y0 - 0.03], [0.0, y0 + 0.03])
    views = [("the raster alone", [])]
    views += [("+ a pass along the pair", [line(*along)]),
              ("+ a pass across it", [line(*across)])]
    for tilt in (20, 30):
        views += [(f"+ two passes along, tilted {tilt} deg to either side",
                   [line(*along, tilt_deg=tilt), line(*along, tilt_deg=-tilt)]),
                  (f"+ two passes across, tilted {tilt} deg to either side",
                   [line(*across, tilt_deg=tilt), line(*across, tilt_deg=-tilt)])]
    views += [(f"+ a pass along at {h * 100:g} cm standoff", [line(*along, standoff_m=h)])
              for h in (0.02, 0.015)]
    print(f"{args.lines} raster lines 1 cm apart; two nodes {args.depth_cm:g} cm deep, "
          f"{args.activity_mbq:g} MBq each, {args.offset_mm:g} mm beside the middle line")
    print("| look | " + " | ".join(f"{s:g} cm apart: bound mm" for s in args.separations_cm)
          + " | ticks |")
    print("|---|" + "---|" * (len(args.separations_cm) + 1))
    for name, extra in views:
        cells = []
        for sep in args.separations_cm:
            half = sep / 200
            nodes = np.array([[-half, y0, -args.depth_cm / 100], [half, y0, -args.depth_cm / 100]])
            cells.append(f"{bound_mm(raster + extra, probe, nodes, args.activity_mbq):.1f}")
        ticks = sum(len(p[0]) for p in raster + extra)
        print(f"| {name} | " + " | ".join(cells) + f" | {ticks} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
