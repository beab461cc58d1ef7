"""Median time to render one RGB + depth + target-mask frame of a full scene (tissue + robot).

    .venv/bin/python benchmarks/bench_render.py [--frames 200] [--size 128]

Target (issue 3): <= 15 ms at 128 x 128 on the 2-core machine. Prints a table per scene.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200, help="frames per scene")
    ap.add_argument("--size", type=int, default=128, help="image width = height [px]")
    ap.add_argument("--scenes", type=int, nargs="*", default=[0, 1, 2, 3, 4])
    ap.add_argument("--cache-dir", default="runs/scenes")
    args = ap.parse_args()

    from tqdm import tqdm

    from sim_harness.scenes import builtin_scene
    from sim_harness.show import ShowConfig, clear_view_camera, example_polygon, place_probe_over
    from sim_harness.world import SimWorld, WorldConfig

    rows = []
    for i in args.scenes:
        with SimWorld(builtin_scene(i, args.cache_dir), WorldConfig(cache_dir=args.cache_dir)) as w:
            poly = example_polygon(w, 0.015, seed=i)
            place_probe_over(w, poly.mean(axis=0), 0.03)  # the probe and arm are in view
            cam = clear_view_camera(w, ShowConfig(width=args.size, height=args.size))
            rng = np.random.default_rng(i)
            times, render_only = [], []
            for _ in tqdm(range(args.frames), desc=f"scene {i}", leave=False, disable=None):
                # Jitter the camera a little so nothing is cached between frames.
                T = cam.T_world_cam.copy()
                T[:3, 3] += rng.normal(0, 0.002, 3)
                c = cam.with_pose(T)
                t0 = time.perf_counter()
                f = w.render(c, polygon_xy=poly)
                times.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                w.render(c)
                render_only.append(time.perf_counter() - t0)
            seen = f.tissue.mean()
            rows.append(
                (
                    i,
                    len(w.scene.mesh.faces),
                    1e3 * np.median(times),
                    1e3 * np.percentile(times, 90),
                    1e3 * np.median(render_only),
                    seen,
                    int(f.mask.sum()),
                )
            )
    print(
        f"\nrender benchmark: {args.size}x{args.size}, RGB + depth + mask, tissue + robot, "
        f"TinyRenderer, {args.frames} frames per scene"
    )
    print("| scene | faces | median ms | p90 ms | median ms, no mask | tissue share | mask px |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.2f} | {r[3]:.2f} | {r[4]:.2f} | {r[5]:.2f} | {r[6]} |")
    med = float(np.median([r[2] for r in rows]))
    print(f"\nmedian over scenes: {med:.2f} ms per frame (target <= 15 ms)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
