"""Median time to render one RGB + depth + target-mask frame of a full scene (tissue + robot),
for each rendered-tissue face budget side by side (`WorldConfig.tissue_render_faces`).

    .venv/bin/python benchmarks/bench_render.py [--frames 200] [--size 128] \\
        [--tissue-faces full 5000]

Target (issue 3): <= 15 ms at 128 x 128 on the 2-core machine. The budgets take turns frame by
frame (the same jittered camera for each), so a noisy machine slows them alike; beside each
budget after the first, how its picture differs from the first's: mean |RGB| difference in
levels of 255, mean depth difference where both see tissue, and the share of pixels whose
tissue / background label differs. Prints a table per scene and budget.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _budget(text: str) -> int | None:
    if text == "full":
        return None
    if not text.isdigit() or int(text) < 2:
        raise argparse.ArgumentTypeError(f"a face budget is 'full' or an integer >= 2, got "
                                         f"{text!r}")
    return int(text)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200, help="frames per scene and budget")
    ap.add_argument("--size", type=int, default=128, help="image width = height [px]")
    ap.add_argument("--scenes", type=int, nargs="*", default=[0, 1, 2, 3, 4])
    ap.add_argument("--tissue-faces", type=_budget, nargs="+", default=[None, 5000],
                    metavar="N", help="rendered-tissue face budgets, 'full' for the scene's own "
                    "mesh (default: full 5000, the default world's)")
    ap.add_argument("--cache-dir", default="runs/scenes")
    args = ap.parse_args()

    from tqdm import tqdm

    from gammapilot.sim_harness.scenes import builtin_scene, render_mesh
    from gammapilot.sim_harness.show import (
        ShowConfig,
        clear_view_camera,
        example_polygon,
        place_probe_over,
    )
    from gammapilot.sim_harness.world import SimWorld, WorldConfig

    rows = []
    for i in args.scenes:
        scene = builtin_scene(i, args.cache_dir)
        worlds = [SimWorld(scene, WorldConfig(cache_dir=args.cache_dir, tissue_render_faces=n))
                  for n in args.tissue_faces]
        try:
            poly = example_polygon(worlds[0], 0.015, seed=i)
            for w in worlds:
                place_probe_over(w, poly.mean(axis=0), 0.03)  # the probe and arm are in view
            cam = clear_view_camera(worlds[0], ShowConfig(width=args.size, height=args.size))
            rng = np.random.default_rng(i)
            k = len(worlds)
            times, render_only = [[] for _ in range(k)], [[] for _ in range(k)]
            diff = [[] for _ in range(k)]
            for _ in tqdm(range(args.frames), desc=f"scene {i}", leave=False, disable=None):
                # Jitter the camera a little so nothing is cached between frames.
                T = cam.T_world_cam.copy()
                T[:3, 3] += rng.normal(0, 0.002, 3)
                c = cam.with_pose(T)
                frames = []
                for j, w in enumerate(worlds):
                    t0 = time.perf_counter()
                    frames.append(w.render(c, polygon_xy=poly))
                    times[j].append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    w.render(c)
                    render_only[j].append(time.perf_counter() - t0)
                ref = frames[0]
                for j, f in enumerate(frames):
                    both = ref.tissue & f.tissue
                    diff[j].append((np.abs(ref.rgb.astype(int) - f.rgb.astype(int)).mean(),
                                    np.abs(ref.depth[both] - f.depth[both]).mean(),
                                    (ref.tissue != f.tissue).mean()))
            import trimesh

            for j, n in enumerate(args.tissue_faces):
                shown = render_mesh(scene, n)
                faces = len(trimesh.load(shown, force="mesh", process=False).faces)
                d = np.mean(diff[j], axis=0)
                rows.append((i, "full" if n is None else n, faces, 1e3 * np.median(times[j]),
                             1e3 * np.percentile(times[j], 90), 1e3 * np.median(render_only[j]),
                             float(frames[j].tissue.mean()), int(frames[j].mask.sum()),
                             d[0], 1e3 * d[1], 100 * d[2]))
        finally:
            for w in worlds:
                w.close()
    print(
        f"\nrender benchmark: {args.size}x{args.size}, RGB + depth + mask, tissue + robot, "
        f"TinyRenderer, {args.frames} frames per scene and budget, taking turns"
    )
    print("| scene | budget | faces rendered | median ms | p90 ms | median ms, no mask | "
          "tissue share | mask px | RGB diff | depth diff mm | label diff % |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]:.2f} | {r[4]:.2f} | {r[5]:.2f} | {r[6]:.2f} "
              f"| {r[7]} | {r[8]:.2f} | {r[9]:.3f} | {r[10]:.3f} |")
    for n in args.tissue_faces:
        key = "full" if n is None else n
        med = float(np.median([r[3] for r in rows if r[1] == key]))
        print(f"budget {key}: median over scenes {med:.2f} ms per frame (target <= 15 ms)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
