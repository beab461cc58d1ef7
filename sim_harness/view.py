"""`gammapilot view`: demonstrations of a dataset as a Rerun recording.

Open it with `rerun FILE.rrd`: one tab per demonstration, in the same entities as a rollout's
(client/recording.py).

The tissue is rebuilt from the scene the demonstration names (a built-in index, or a user mesh
of the dataset's generator config) and cached like the generator's; standoff and tilt are read
off it along the recorded probe axis, the covered area under the metrics client's rule. A
dataset whose scene cannot be rebuilt (a hand-made file) is still shown, without the tissue and
those series. The demonstrations hold the expert's motion only (its N-step action); a policy's
prediction appears in rollouts (`gammapilot metrics --rrd`). Where the dataset holds the
probe's counts and the sources, they are shown too: counts per tick, the count-rate map over
the tissue and the true nodes (nothing is localised here: the nodes found are the metrics
client's).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gammapilot.client.metrics import CoverageRule
from gammapilot.client.recording import (
    EpisodeRecording,
    TissueMesh,
    close_recording,
    episode_blueprint,
    eye_for,
    open_recording,
)
from gammapilot.common.atomic import atomic_path
from gammapilot.contract.paths import input_file
from gammapilot.contract.pose import pose_to_matrix
from gammapilot.sim_harness.dataset import demo_names

log = logging.getLogger("gammapilot.view")


def view_demos(
    h5_path: str | Path,
    out: str | Path,
    demos: Sequence[int] | None = None,
    cache_dir: str | Path = "runs/scenes",
    rule: CoverageRule | None = None,
) -> list[dict[str, Any]]:
    """Write demonstrations `demos` (indices; default the first) of the dataset to `out`.

    Written atomically; covered area by `rule` (default: the metrics client's). Returns one
    line of figures per demonstration.
    """
    rule = rule or CoverageRule()
    h5_path = input_file(h5_path, "dataset file")
    names = demo_names(h5_path)
    if not names:
        raise ValueError(f"{h5_path}: holds no demonstrations")
    chosen = [names[0]] if not demos else [f"demo_{int(i)}" for i in demos]
    missing = [n for n in chosen if n not in names]
    if missing:
        raise ValueError(f"--demo: {h5_path} has no {', '.join(missing)} (it holds "
                         f"{names[0]} .. {names[-1]}, {len(names)} in all)")
    rows = []
    with h5py.File(h5_path, "r") as f, atomic_path(out) as tmp:
        gen = _generator_config(f)
        rec = open_recording(tmp, recording_id=f"{h5_path.stem}-{'-'.join(chosen)}")
        try:
            eyes = {name: _eye(f["data"][name]) for name in chosen}
            rec.send_blueprint(episode_blueprint(chosen, eyes, errors=False))
            scenes: dict[str, Any] = {}
            for name in chosen:
                rows.append(record_demo(rec, f["data"][name], name, gen, scenes, cache_dir, rule))
        finally:
            close_recording(rec)
    return rows


def _eye(g: h5py.Group):
    """Return the 3-D view's eye: behind the camera, looking at the target's middle."""
    target = (np.mean(g["target_polygon_world"][()], axis=0) if "target_polygon_world" in g
              else np.asarray(g["obs/pose_world"][0, :3]))
    return eye_for(g["camera/T_world_cam"][()], target)


def _generator_config(f: h5py.File) -> dict[str, Any]:
    raw = f["data"].attrs.get("generator_config")
    try:
        return json.loads(raw.decode() if isinstance(raw, bytes) else raw) if raw else {}
    except ValueError:
        return {}


def record_demo(rec, g: h5py.Group, root: str, gen: dict[str, Any], scenes: dict[str, Any],
                cache_dir: str | Path, rule: CoverageRule) -> dict[str, Any]:
    """One demonstration (an HDF5 `data/demo_<i>` group) into `rec` under `root`."""
    ep = EpisodeRecording(rec, root)
    scene_name = str(g.attrs.get("scene", ""))
    if scene_name not in scenes:
        scenes[scene_name] = _scene(scene_name, gen, cache_dir)
    scene = scenes[scene_name]
    standoff_target = float(gen.get("expert", {}).get("standoff_m", 0.03))
    spacing = float(gen.get("coverage", {}).get("spacing_m", 0.022))
    pose_world = np.asarray(g["obs/pose_world"], np.float64)
    polygon_xy = np.asarray(g["target_polygon"], np.float64)
    ep.scene(
        TissueMesh.from_trimesh(scene.mesh, scene.base_rgba) if scene is not None else None,
        polygon_xy=polygon_xy,
        polygon_world=g["target_polygon_world"][()] if "target_polygon_world" in g else None,
        planned_path_world=g["planned_path_world"][()] if "planned_path_world" in g else None,
        standoff_target_m=standoff_target,
        reference_points=pose_world[:, :3],
    )
    if scene is None:
        ep.note(f"scene {scene_name!r}: no tissue (not a built-in or a mesh of this dataset's "
                "generator config, or the sim extra is missing), so no standoff, tilt or "
                "covered area", static=True)
    obs = g["obs"]
    rgb, depth, mask = obs["rgb"], obs["depth"], obs["mask"]
    ep.camera(g["camera/K"][()], g["camera/T_world_cam"][()], rgb.shape[2], rgb.shape[1])
    actions = np.asarray(g["actions"], np.float64)
    axis = _axis_hits(scene, pose_world) if scene is not None else None
    counts = np.asarray(obs["counts"], np.int64) if "counts" in obs else None
    for t in range(len(pose_world)):
        series = {} if axis is None else {"standoff_m": axis["standoff_m"][t],
                                          "tilt_rad": axis["tilt_rad"][t]}
        if counts is not None:
            series["counts"] = counts[t]
        ep.tick(t, pose_world[t], rgb=rgb[t], depth=depth[t], mask=mask[t],
                expert_delta_cam=actions[t],
                series={_SERIES_OF[k]: v for k, v in series.items()})
    ep.flush()
    row: dict[str, Any] = {"demo": root, "scene": scene_name, "ticks": len(pose_world)}
    if axis is not None:
        ok = rule.counts(axis["standoff_m"], axis["tilt_rad"], standoff_target)
        radius = rule.footprint_radius_m or spacing / 2
        row.update(ep.coverage(range(len(pose_world)), axis["hit_xy"], ok, radius, polygon_xy))
        if counts is not None:
            rate_hz = float(g.parent.attrs.get("control_rate_hz", 10.0))
            row.update(ep.count_rate(range(len(pose_world)), axis["hit_world"],
                                     counts * rate_hz))
    if "sources" in g:
        _record_sources(ep, g["sources"])
    return row


def _record_sources(ep: EpisodeRecording, s: h5py.Group) -> None:
    """Record the demonstration's radiotracer sources (sim_harness/dataset.py's `sources` group).

    Nodes are marked by the metrics client's detection limit.
    """
    from gammapilot.client.localise import DetectionRule

    kinds = [k.decode() if isinstance(k, bytes) else str(k) for k in s["kind"][()]]
    activity, depth = s["activity_mbq"][()], s["depth_m"][()]
    nodes = [i for i, k in enumerate(kinds) if k == "node"]
    ep.sources(s["position_world"][()], kinds, activity, depth,
               surface_world=s["surface_world"][()],
               detectable=DetectionRule().detectable(activity[nodes], depth[nodes]))


# the step quantities (SI, as telemetry names them) -> the recording's series
_SERIES_OF = {"standoff_m": "standoff_cm", "tilt_rad": "tilt_deg", "counts": "gamma_counts"}


def _scene(name: str, gen: dict[str, Any], cache_dir: str | Path):
    """Return the Scene a demonstration names, rebuilt (or read from the cache), or None.

    None when the name is neither a built-in nor one of the generator config's scenes, or when
    the sim extra (trimesh and friends) is not installed.
    """
    from gammapilot.sim_harness.scenes import N_BUILTIN, load_scene, scene_from_json, scene_name

    spec = None
    for value in gen.get("scenes", ()):
        if scene_name(scene_from_json(value)) == name:
            spec = scene_from_json(value)
    prefix, _, index = name.partition("_")
    if spec is None and prefix == "tissue" and index.isdigit() and int(index) < N_BUILTIN:
        spec = int(index)
    if spec is None:
        return None
    try:
        return load_scene(spec, cache_dir)
    except ImportError as e:
        log.warning("scene %s drawn without its tissue: %s (the sim extra)", name, e)
        return None


def _axis_hits(scene, pose_world: np.ndarray) -> dict[str, np.ndarray]:
    """Return where each pose's probe axis (tip z) meets the tissue.

    standoff_m [T] along the axis, tilt_rad [T] against the smooth normal, hit_world [T, 3] and
    hit_xy [T, 2]; NaN where it misses (as the rollout harness measures them, with trimesh's ray
    test instead of pybullet's).
    """
    from gammapilot.sim_harness.surface import SurfaceModel

    T = pose_to_matrix(pose_world)
    axis, tip = T[:, :3, 2], T[:, :3, 3]
    back = 0.1  # start behind the tip, so a tip inside the tissue reads a negative standoff
    origins = tip - back * axis
    loc, ray, _ = scene.mesh.ray.intersects_location(origins, axis, multiple_hits=True)
    n = len(pose_world)
    standoff = np.full(n, np.nan)
    hit = np.full((n, 3), np.nan)
    for i in range(n):  # the nearest hit along each ray
        mine = np.flatnonzero(ray == i)
        if len(mine):
            d = (loc[mine] - origins[i]) @ axis[i]
            j = mine[np.argmin(d)]
            standoff[i], hit[i] = float(d.min()) - back, loc[j]
    tilt = np.full(n, np.nan)
    ok = np.isfinite(standoff)
    if ok.any():
        normal = SurfaceModel(scene.mesh).smooth_normals(hit[ok])
        cos = np.abs(np.sum(normal * axis[ok], axis=1))
        tilt[ok] = np.arccos(np.clip(cos, -1.0, 1.0))
    return {"standoff_m": standoff, "tilt_rad": tilt, "hit_xy": hit[:, :2], "hit_world": hit}


def format_rows(rows: Sequence[dict[str, Any]]) -> str:
    """Format a line per demonstration for the terminal."""
    lines = []
    for r in rows:
        extra = ""
        if "covered_cm2" in r:
            pct = r["coverage_pct"]
            extra = (f", covered {r['covered_cm2']:.2f} cm²"
                     + (f" ({pct:.0f}% of the target)" if math.isfinite(pct) else ""))
        lines.append(f"{r['demo']}: {r['scene']}, {r['ticks']} ticks{extra}")
    return "\n".join(lines)
