"""IK accuracy and speed: Pinocchio + pink (ours) against pybullet's calculateInverseKinematics.

    .venv/bin/python benchmarks/bench_ik.py [--targets-per-scene 200] [--out runs/bench/ik.json]

Targets: random reachable tip poses over the five built-in tissue patches (probe along the
inward normal tilted up to 15 deg, 1-5 cm standoff, any spin about the axis), solved cold from
HOME_Q; then scanning paths (boustrophedon over 10 x 10 cm, 1 mm steps, 3 cm standoff,
perpendicular) tracked with warm starts. Success: <= 0.5 mm and <= 0.5 deg, checked by an
independent FK, and within the joint limits. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def scan_path_xy(size_m: float = 0.10, spacing_m: float = 0.02, step_m: float = 0.001):
    """Boustrophedon waypoints [M, 2] centred at the origin, row changes included."""
    xs = np.arange(-size_m / 2, size_m / 2 + 1e-9, step_m)
    ys = np.arange(-size_m / 2, size_m / 2 + 1e-9, spacing_m)
    parts = []
    for i, y in enumerate(ys):
        row = xs if i % 2 == 0 else xs[::-1]
        parts.append(np.column_stack([row, np.full_like(row, y)]))
        if i + 1 < len(ys):
            s = np.arange(y + step_m, ys[i + 1] - 1e-9, step_m)
            parts.append(np.column_stack([np.full_like(s, row[-1]), s]))
    return np.concatenate(parts)


class PybulletIK:
    """pybullet's own IK on the same URDF, null-space version (limits, rest pose = HOME_Q)."""

    def __init__(self, world, iters: int = 200, threshold: float = 1e-6, null_space: bool = True):
        import pybullet as p

        self.p, self.w = p, world
        k = world.kin
        self.kw = dict(
            maxNumIterations=iters, residualThreshold=threshold, physicsClientId=world.client
        )
        if null_space:
            self.kw.update(
                lowerLimits=k.q_lower.tolist(),
                upperLimits=k.q_upper.tolist(),
                jointRanges=(k.q_upper - k.q_lower).tolist(),
                restPoses=k.home_q.tolist(),
            )

    def solve(self, target, q_init):
        from gammapilot.contract.pose import pose_to_pos_quat_xyzw

        self.w.set_joints(q_init)
        pos, q_xyzw = pose_to_pos_quat_xyzw(target)
        q = self.p.calculateInverseKinematics(
            self.w.robot_id, self.w.tip_link, pos.tolist(), q_xyzw.tolist(), **self.kw
        )
        return np.asarray(q[:7])


def errors(kin, q, target):
    from gammapilot.contract.pose import quat_angle

    got = kin.tip_pose(q)
    return float(np.linalg.norm(got[:3] - target[:3])), float(quat_angle(got[3:], target[3:]))


def summarise(name, errs, within, times):
    e = np.asarray(errs)
    ok = (e[:, 0] <= 5e-4) & (e[:, 1] <= np.radians(0.5)) & np.asarray(within)
    return {
        "solver": name,
        "n": len(e),
        "success_pct": 100.0 * ok.mean(),
        "within_limits_pct": 100.0 * np.mean(within),
        "pos_err_median_mm": 1e3 * float(np.median(e[:, 0])),
        "pos_err_p99_mm": 1e3 * float(np.percentile(e[:, 0], 99)),
        "ang_err_median_deg": float(np.degrees(np.median(e[:, 1]))),
        "ang_err_p99_deg": float(np.degrees(np.percentile(e[:, 1], 99))),
        "solves_per_s": float(1.0 / np.median(times)),
        "mean_ms": 1e3 * float(np.mean(times)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets-per-scene", type=int, default=200)
    ap.add_argument("--cache-dir", default="runs/scenes")
    ap.add_argument("--out", default="runs/bench/ik.json")
    ap.add_argument("--no-path", action="store_true", help="skip the path-tracking rows")
    args = ap.parse_args()

    from tqdm import tqdm

    from gammapilot.contract.atomic import atomic_write_text
    from gammapilot.sim_harness.scenes import N_BUILTIN, builtin_scene
    from gammapilot.sim_harness.surface import random_probe_poses, tip_pose_over_surface
    from gammapilot.sim_harness.world import SimWorld, WorldConfig

    rows, acc = (
        [],
        {
            k: ([], [], [])
            for k in ("pin", "pyb", "pyb_plain", "pin_path", "pyb_path", "pyb_plain_path")
        },
    )
    path_stats = {"pin_path": [0, 0.0], "pyb_path": [0, 0.0], "pyb_plain_path": [0, 0.0]}
    for i in range(N_BUILTIN):
        with SimWorld(builtin_scene(i, args.cache_dir), WorldConfig(cache_dir=args.cache_dir)) as w:
            kin, pyb, pyb_plain = w.kin, PybulletIK(w), PybulletIK(w, null_space=False)
            targets = random_probe_poses(w.scene.mesh, args.targets_per_scene, seed=100 + i)
            for t in tqdm(targets, desc=f"scene {i} random targets", leave=False, disable=None):
                t0 = time.perf_counter()
                r = kin.solve_ik(t)
                dt = time.perf_counter() - t0
                e = errors(kin, r.q, t)
                # A solve that reports failure counts as a failure even if FK were close.
                acc["pin"][0].append(e if r.ok else (max(e[0], 1.0), e[1]))
                acc["pin"][1].append(kin.within_limits(r.q))
                acc["pin"][2].append(dt)
                t0 = time.perf_counter()
                q = pyb.solve(t, kin.home_q)
                acc["pyb"][2].append(time.perf_counter() - t0)
                acc["pyb"][0].append(errors(kin, q, t))
                acc["pyb"][1].append(kin.within_limits(q))
                t0 = time.perf_counter()
                q = pyb_plain.solve(t, kin.home_q)
                acc["pyb_plain"][2].append(time.perf_counter() - t0)
                acc["pyb_plain"][0].append(errors(kin, q, t))
                acc["pyb_plain"][1].append(kin.within_limits(q))
            if args.no_path:
                continue
            pts, normals, hit = w.project_down(scan_path_xy())
            path = tip_pose_over_surface(pts[hit], normals[hit], 0.03)
            for key in ("pin_path", "pyb_path", "pyb_plain_path"):
                q_prev = kin.solve_ik(path[0]).q
                for t in tqdm(path, desc=f"scene {i} {key}", leave=False, disable=None):
                    t0 = time.perf_counter()
                    if key == "pin_path":
                        r = kin.solve_ik(t, q_prev)
                        q, ok = r.q, r.ok
                    else:
                        solver = pyb if key == "pyb_path" else pyb_plain
                        q, ok = solver.solve(t, q_prev), True
                    acc[key][2].append(time.perf_counter() - t0)
                    e = errors(kin, q, t)
                    acc[key][0].append(e if ok else (max(e[0], 1.0), e[1]))
                    acc[key][1].append(kin.within_limits(q))
                    path_stats[key][1] = max(path_stats[key][1], float(np.abs(q - q_prev).max()))
                    q_prev = q
                path_stats[key][0] += len(path)
    names = {
        "pin": "pinocchio + pink (ours), cold from HOME_Q",
        "pyb": "pybullet calculateInverseKinematics (null space: limits, rest pose), cold",
        "pyb_plain": "pybullet calculateInverseKinematics (plain DLS), cold from HOME_Q",
        "pin_path": "pinocchio + pink, scan path, warm start",
        "pyb_path": "pybullet IK (null space), scan path, warm start",
        "pyb_plain_path": "pybullet IK (plain DLS), scan path, warm start",
    }
    for key, (e, wl, t) in acc.items():
        if e:
            row = summarise(names[key], e, wl, t)
            if key in path_stats:
                row["max_joint_step_rad"] = path_stats[key][1]
                row["failed_waypoints"] = round(row["n"] * (1 - row["success_pct"] / 100))
            rows.append(row)
    print("\nIK benchmark: success = <= 0.5 mm and <= 0.5 deg (independent FK) and within limits")
    print(
        "| solver | targets | success % | within limits % | pos err median / p99 [mm] | "
        "angle err median / p99 [deg] | solves/s (median) | mean ms |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['solver']} | {r['n']} | {r['success_pct']:.1f} | "
            f"{r['within_limits_pct']:.1f} | {r['pos_err_median_mm']:.4f} / "
            f"{r['pos_err_p99_mm']:.3f} | {r['ang_err_median_deg']:.4f} / "
            f"{r['ang_err_p99_deg']:.3f} | {r['solves_per_s']:.0f} | {r['mean_ms']:.2f} |"
        )
    for r in rows:
        if "failed_waypoints" in r:
            print(
                f"{r['solver']}: {r['failed_waypoints']} failed waypoints of {r['n']}, "
                f"largest joint step between waypoints {r['max_joint_step_rad']:.3f} rad"
            )
    out = Path(args.out)
    atomic_write_text(out, json.dumps(rows, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
