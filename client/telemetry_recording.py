"""`gammapilot metrics --rrd FILE`: rollout telemetry into a Rerun recording as it arrives.

One tab per episode (`<run>/<policy>/ep<i>`), in the entities of client/recording.py.

Each step is logged when the metrics client has decoded it: tip frame, executed path, camera
with RGB and mask (when the harness sends images) and depth (`rollout --depth`), the policy's
and the expert's motions, standoff, tilt, distance and angle error, the probe's counts. What
needs the episode's summary comes when the episode is scored: the target polygon, the planned
path, the tissue (read from the scene cache the harness wrote, when this machine has it and
trimesh is installed), the covered area tick by tick by the report's own rule, and where the
probe counted, the count-rate map tick by tick (client.localise.Scan: the surface points and
rates localisation fits) with the true nodes, the injection site and the nodes found.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gammapilot.client.localise import Scan
from gammapilot.client.recording import (
    TIMELINE,
    EpisodeRecording,
    TissueMesh,
    close_recording,
    episode_blueprint,
    eye_for,
    open_recording,
)
from gammapilot.contract.pose import angle_error, distance_error, quat_rotate

log = logging.getLogger("gammapilot.metrics")
Key = tuple[str, str, int]  # (run, policy, episode)

# Step tensors logged as series as they are: telemetry name -> series name (client/recording.py
# SERIES converts the unit); the probe's counts per tick where the telemetry carries them.
STEP_SERIES = {"standoff_m": "standoff_cm", "tilt_rad": "tilt_deg", "counts": "gamma_counts"}
# Held ticks (client/recording.py BATCH_TICKS) go out at the latest this long after the first
# of them arrived, checked as steps arrive; `poll` sends them when no step comes.
FLUSH_S = 0.5


def episode_root(key: Key) -> str:
    """Return the entity root of an episode (run, policy, episode): <run>/<policy>/ep<i>."""
    run, policy, episode = key
    return f"{run}/{policy}/ep{int(episode)}"


class TelemetryRecording:
    """The recording the metrics client writes.

    `on_step` for every accepted step, `on_scored` once per scored episode, `poll` when no
    telemetry came for a while, `close` at the end. Steps are held and sent in batches
    (EpisodeRecording.flush): a batch of BATCH_TICKS ticks, or what came in FLUSH_S, or what
    came before a pause (`poll`); a reader following the file sees each tick within about
    FLUSH_S plus Rerun's own 0.2 s.
    """

    def __init__(self, path: str | Path, scene_dir: str | Path = "runs/scenes"):
        self.path = Path(path)
        self.scene_dir = Path(scene_dir)
        self.rec = open_recording(self.path)
        self.episodes: dict[Key, EpisodeRecording] = {}
        self._camera: dict[Key, np.ndarray] = {}
        self._meshes: dict[str, TissueMesh | None] = {}
        self._eyes: dict[str, tuple] = {}  # root -> the 3-D view's eye, one tab each
        self.ticks = 0
        self._held_since: float | None = None  # when the oldest tick not yet sent arrived

    def on_step(self, key: Key, tensors: Mapping[str, np.ndarray]) -> None:
        """Log an accepted step of episode `key` (held until the next batch is sent)."""
        ep = self.episodes.get(key)
        if ep is None:
            ep = self.episodes[key] = EpisodeRecording(self.rec, episode_root(key))
            self._eyes[episode_root(key)] = eye_for(tensors["T_world_cam"],
                                                    np.asarray(tensors["tip_pose_world"])[:3])
            self.rec.send_blueprint(episode_blueprint(list(self._eyes), self._eyes))
        tick = int(tensors["tick"][0])
        T = np.asarray(tensors["T_world_cam"], np.float64)
        if key not in self._camera or not np.array_equal(self._camera[key], T):
            self.rec.set_time(TIMELINE, sequence=tick)
            image = tensors.get("rgb", tensors.get("depth"))
            h, w = image.shape[:2] if image is not None else _size_from_K(tensors["K"])
            ep.camera(tensors["K"], T, w, h, static=False)
            self._camera[key] = T
        pred = np.asarray(tensors["pred_delta"], np.float64)
        expert = np.asarray(tensors["expert_delta"], np.float64)
        series = {name: float(tensors[k][0]) for k, name in STEP_SERIES.items() if k in tensors}
        if np.all(np.isfinite(pred)):
            series["distance_error_cm"] = float(distance_error(pred, expert))
            series["angle_error_deg"] = float(angle_error(tensors["tip_pose_cam"], pred, expert))
        ep.tick(tick, tensors["tip_pose_world"], rgb=tensors.get("rgb"),
                depth=tensors.get("depth"), mask=tensors.get("mask"),
                expert_delta_cam=expert, pred_delta_cam=pred, series=series)
        self.ticks += 1
        now = time.monotonic()
        if not any(e.held for e in self.episodes.values()):  # a batch went out
            self._held_since = None
        elif self._held_since is None:
            self._held_since = now
        elif now - self._held_since >= FLUSH_S:
            self.flush()

    def flush(self) -> None:
        """Send every held tick (Rerun's stream then writes it to the file within 0.2 s)."""
        for ep in self.episodes.values():
            ep.flush()
        self._held_since = None

    def poll(self) -> None:
        """No telemetry for a while: send what is held, so a reader sees the latest tick."""
        if self._held_since is not None:
            self.flush()

    def on_scored(self, summary: Mapping[str, Any], steps: Sequence[Mapping[str, np.ndarray]],
                  metrics: Mapping[str, Any], valid: np.ndarray) -> None:
        """Log the episode's static scene and its covered area.

        steps are in tick order; valid: the ticks that count as scanned.
        """
        key = (summary["run"], summary["policy"], int(summary["episode"]))
        # done with it afterwards: the collector records no steps of a scored episode
        ep = self.episodes.pop(key, None) or EpisodeRecording(self.rec, episode_root(key))
        ep.flush()
        hits = _axis_points(steps)
        ep.scene(
            self._mesh(str(summary["scene"])),
            polygon_xy=np.asarray(summary["polygon_xy"], float),
            planned_path_world=np.asarray(summary["planned_tip_path_world"], float),
            standoff_target_m=float(summary["standoff_target_m"]),
            reference_points=hits,
        )
        if steps:
            ticks = [int(s["tick"][0]) for s in steps]
            hit_xy = np.stack([np.asarray(s["hit_xy"], float) for s in steps])
            ep.coverage(ticks, hit_xy, valid, float(metrics["footprint_radius_m"]),
                        np.asarray(summary["polygon_xy"], float), reference_points=hits)
            if all("counts" in s for s in steps):
                scan = Scan.from_steps(steps, float(summary["control_rate_hz"]))
                ep.count_rate(ticks, scan.surface, scan.rate_cps)
        radiation = summary.get("radiation")
        if isinstance(radiation, Mapping):
            src = radiation["sources"]
            ep.sources(src["position_world"], src["kind"], src["activity_mbq"], src["depth_m"],
                       surface_world=src["surface_world"], detectable=metrics.get("detectable"),
                       found_world=metrics.get("found_world"),
                       found_activity_mbq=metrics.get("found_activity_mbq"))
        self.rec.set_time(TIMELINE, sequence=int(summary["ticks"]))
        ep.note(f"episode end: {summary['end_reason']}; coverage "
                f"{100 * float(metrics.get('coverage', float('nan'))):.1f}%, success "
                f"{bool(metrics.get('success'))}")
        self._camera.pop(key, None)

    def _mesh(self, scene: str) -> TissueMesh | None:
        if scene not in self._meshes:
            self._meshes[scene] = cached_scene_mesh(self.scene_dir, scene)
        return self._meshes[scene]

    def close(self) -> None:
        """Send what is held and close the recording file."""
        try:  # the file is closed (footer, index) even if the last batch fails
            self.flush()
        finally:
            close_recording(self.rec)


def _size_from_K(K: np.ndarray) -> tuple[int, int]:
    """(height, width) [px] of a camera whose principal point is at the image centre."""
    K = np.asarray(K, float)
    return max(round(2 * K[1, 2]), 1), max(round(2 * K[0, 2]), 1)


def _axis_points(steps: Sequence[Mapping[str, np.ndarray]]) -> np.ndarray:
    """Return where the probe axis met the tissue in 3-D: tip + standoff along the tip's z [N, 3].

    NaN where it missed; the surface without a mesh.
    """
    if not steps:
        return np.zeros((0, 3))
    pose = np.stack([np.asarray(s["tip_pose_world"], float) for s in steps])
    standoff = np.array([float(s["standoff_m"][0]) for s in steps])
    axis = quat_rotate(pose[:, 3:], np.array([0.0, 0.0, 1.0]))
    return pose[:, :3] + standoff[:, None] * axis


def cached_scene_mesh(scene_dir: str | Path, scene: str) -> TissueMesh | None:
    """Return the tissue mesh the harness cached for `scene`, or None.

    The scene is tissue_<i>, or a user mesh's stem, under scene_dir (sim_harness/scenes.py
    writes <name>_<hash>/ or user_<stem>_<hash>/ with an OBJ); the newest if several; None when
    there is none or trimesh is missing.
    """
    folders = [d for pattern in (f"{scene}_*", f"user_{scene}_*")
               for d in Path(scene_dir).glob(pattern) if (d / "scene.json").is_file()]
    if not folders:
        log.info("rrd: no cached mesh of scene %s under %s", scene, scene_dir)
        return None
    folder = max(folders, key=lambda d: (d / "scene.json").stat().st_mtime)
    objs = sorted(folder.glob("*.obj"))
    try:
        import trimesh
    except ImportError:
        log.info("rrd: trimesh is not installed: scene %s drawn without its mesh", scene)
        return None
    if not objs:
        return None
    try:
        mesh = trimesh.load(objs[0], force="mesh", process=False)
    except Exception:
        log.exception("rrd: cannot read %s", objs[0])
        return None
    return TissueMesh.from_trimesh(mesh)
