"""Test fixture: writes a small demonstrations HDF5 in the project's layout, with learnable data.

Each demonstration sweeps the probe in a straight line in the camera frame at a constant speed,
in a direction theta, while rolling about the camera z axis with sign s. The image reveals both:
the target-mask disc sits off-centre in direction theta (its radius shrinks as the scan goes on,
so the end of a scan is visible too), and the RGB tint is red for s = +1, blue for s = -1 (so a
swapped channel order changes the answer). Not product code: the real data come from sim_harness.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from gammapilot.contract.pose import n_step_delta, quat_multiply


def _rotz(angle: np.ndarray) -> np.ndarray:
    a = np.asarray(angle) / 2.0
    return np.stack([np.cos(a), np.zeros_like(a), np.zeros_like(a), np.sin(a)], axis=-1)


def write_synthetic(
    path: str | Path,
    n_demos: int = 12,
    steps: int = 20,
    size: int = 32,
    action_horizon: int = 10,
    split: tuple[int, int, int] | None = None,
    seed: int = 0,
    speed_m: float = 0.004,
    roll_rad: float = 0.02,
    compression: str = "lzf",
) -> Path:
    """Write `n_demos` demonstrations of `steps` frames at size x size; returns the path.

    `split` = (train, valid, test) demo counts; default 48%/16%/36% as the paper's 120/40/90.
    speed_m is the probe's motion per tick [m]; roll_rad its roll per tick [rad].
    """
    rng = np.random.default_rng(seed)
    if split is None:
        n_tr = max(1, round(n_demos * 0.48))
        n_va = max(1, round(n_demos * 0.16))
        split = (n_tr, n_va, n_demos - n_tr - n_va)
    if sum(split) != n_demos or min(split) < 1:
        raise ValueError(f"split {split} must be positive and add up to {n_demos}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    K = np.array([[size, 0, (size - 1) / 2], [0, size, (size - 1) / 2], [0, 0, 1]],
                 dtype=np.float64)  # principal point at the centre (OpenCV pixel centres)
    T_world_cam = np.eye(4)
    T_world_cam[:3, 3] = [0.5, 0.0, 0.6]
    total = 0
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for i in range(n_demos):
            theta = rng.uniform(0, 2 * np.pi)
            s = rng.choice([-1.0, 1.0])
            t = np.arange(steps, dtype=np.float64)
            pos0 = np.array([rng.normal(0, 0.02), rng.normal(0, 0.02), 0.15])
            direction = np.array([np.cos(theta), np.sin(theta), 0.0])
            pos = pos0 + speed_m * t[:, None] * direction
            q0 = np.array([0.0, 1.0, 0.0, 0.0])  # probe axis along -z_cam: facing the camera
            quat = quat_multiply(_rotz(s * roll_rad * t), q0)
            pose = np.concatenate([pos, quat], axis=1)

            texture = rng.uniform(0, 60, size=(size, size, 3)).astype(np.float32)
            tint = np.array([150.0, 60.0, 40.0] if s > 0 else [40.0, 60.0, 150.0], np.float32)
            cx = size / 2 + 0.3 * size * np.cos(theta)
            cy = size / 2 + 0.3 * size * np.sin(theta)
            radius = 0.2 * size * (1.0 - t / steps) + 1.5
            mask = ((xx - cx) ** 2 + (yy - cy) ** 2)[None] <= (radius**2)[:, None, None]
            rgb = np.clip(texture[None] + tint + mask[..., None] * 50.0, 0, 255).astype(np.uint8)
            depth = (0.15 + 0.02 * xx / size)[None] + rng.normal(0, 5e-4, (steps, size, size))
            depth[:, :2, :2] = 0.0  # a corner with no return, as a real sensor has

            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = steps
            g.attrs["scene"] = f"synthetic_{i}"
            obs = g.create_group("obs")
            chunk = (1, size, size)
            obs.create_dataset("rgb", data=rgb, chunks=(1, size, size, 3), compression=compression)
            obs.create_dataset(
                "depth", data=depth.astype(np.float32), chunks=chunk, compression=compression
            )
            obs.create_dataset(
                "mask", data=mask.astype(np.uint8), chunks=chunk, compression=compression
            )
            obs.create_dataset("pose", data=pose.astype(np.float32))
            obs.create_dataset("pose_world", data=pose.copy())
            obs.create_dataset("joints", data=rng.normal(0, 0.5, (steps, 7)))
            obs.create_dataset("time", data=t / 10.0)
            # the probe's counts per tick: background, and in every other demonstration a
            # node under the middle of its path (its own stream: the images stay as they were)
            crng = np.random.default_rng([seed, i, 7])
            node = 8000.0 * (i % 2 == 0) * np.exp(
                -np.sum((pos - pos[steps // 2]) ** 2, axis=1) / (2 * 0.008**2))
            obs.create_dataset("counts", data=crng.poisson((300.0 + node) * 0.1).astype(np.int64))
            act = g.create_dataset(
                "actions",
                data=n_step_delta(pose.astype(np.float32), action_horizon).astype(np.float32),
            )
            act.attrs["action_horizon"] = action_horizon
            g.create_dataset("camera/K", data=K)
            g.create_dataset("camera/T_world_cam", data=T_world_cam)
            g.create_dataset("target_polygon", data=rng.uniform(0, 0.05, (6, 2)))
            g.create_dataset("planned_path_world", data=pose.copy())
            total += steps
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps({"env_name": "synthetic", "type": "test-fixture"})
        data.attrs["generator_config"] = json.dumps({"seed": seed, "steps": steps})
        data.attrs["seed"] = seed
        data.attrs["version"] = "synthetic-1"
        data.attrs["action_horizon"] = action_horizon
        data.attrs["control_rate_hz"] = 10.0
        data.attrs["image_height"] = size
        data.attrs["image_width"] = size
        names = [f"demo_{i}".encode() for i in range(n_demos)]
        a, b = split[0], split[0] + split[1]
        for key, part in (("train", names[:a]), ("valid", names[a:b]), ("test", names[b:])):
            f.create_dataset(f"mask/{key}", data=np.array(part, dtype="S"))
    return path


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="write a synthetic demonstrations HDF5")
    ap.add_argument("out")
    ap.add_argument("--demos", type=int, default=12)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--size", type=int, default=32)
    a = ap.parse_args()
    print(write_synthetic(a.out, a.demos, a.steps, a.size))
