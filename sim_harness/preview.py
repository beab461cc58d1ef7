"""Pictures of demonstrations, as in the paper's Fig. 1c.

The first frame, with the target mask and the planned path drawn into the image.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from gammapilot.common.atomic import atomic_path


def project_points(points_world: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """Pixel coordinates [M, 2] (u right, v down) of world points [M, 3]; NaN behind the camera."""
    from gammapilot.sim_harness.camera import Camera

    uv, z = Camera(K=K, T_world_cam=T_world_cam).project(points_world)
    return np.where((z > 1e-6)[:, None], uv, np.nan)


def axis_hits(pose_world: np.ndarray, standoff_m: float) -> np.ndarray:
    """Return points standoff_m [m] ahead of each tip pose along its axis (tip z).

    They lie on the tissue when the probe holds its standoff.
    """
    from gammapilot.contract.pose import quat_rotate

    return pose_world[:, :3] + standoff_m * quat_rotate(pose_world[:, 3:], np.array([0, 0, 1.0]))


def overlay_mask(rgb: np.ndarray, mask: np.ndarray, colour=(0, 255, 120), alpha=0.35):
    """RGB with the mask's pixels tinted."""
    out = rgb.astype(np.float32).copy()
    m = mask.astype(bool)
    out[m] = (1 - alpha) * out[m] + alpha * np.asarray(colour, np.float32)
    return out.clip(0, 255).astype(np.uint8)


def write_preview(dataset: str | Path, out_png: str | Path, n: int = 4) -> Path:
    """Write a row of up to n demonstrations' first frames with the mask and the planned path."""
    import h5py
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gammapilot.sim_harness.dataset import demo_names

    names = demo_names(dataset)[:n]
    with h5py.File(dataset, "r") as f:  # demo_names above named an unreadable file
        gen = json.loads(f["data"].attrs["generator_config"])
    standoff_m = float(gen.get("expert", {}).get("standoff_m", 0.03))
    if not names:
        raise ValueError(f"{dataset}: no demonstrations to show")
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.4), squeeze=False)
    with h5py.File(dataset, "r") as f:
        for ax, name in zip(axes[0], names, strict=True):
            g = f["data"][name]
            img = overlay_mask(g["obs/rgb"][0], g["obs/mask"][0])
            ax.imshow(img)
            K, T = g["camera/K"][()], g["camera/T_world_cam"][()]
            # Drawn on the tissue, as the paper's Fig. 1c: where the probe axis meets it.
            path = project_points(axis_hits(g["planned_path_world"][()], standoff_m), K, T)
            ax.plot(path[:, 0], path[:, 1], "-", color="yellow", lw=1.2, label="planned path")
            ax.plot(path[:1, 0], path[:1, 1], "o", color="yellow", ms=4, label="start")
            # (the executed path is not drawn: the expert follows the plan to within a pixel)
            ax.set_title(f"{name} ({g.attrs['scene']}, {g.attrs['num_samples']} ticks)", fontsize=8)
            ax.set_xlim(0, img.shape[1])
            ax.set_ylim(img.shape[0], 0)
            ax.axis("off")
    axes[0][0].legend(loc="lower left", fontsize=6)
    fig.suptitle(
        "first frame: target mask (green), planned path on the tissue (yellow, dot = start)",
        fontsize=9,
    )
    fig.tight_layout()
    out_png = Path(out_png)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return out_png
