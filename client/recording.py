"""Rerun recordings of scans (`.rrd`, open with `rerun FILE.rrd`) on a timeline of ticks.

One episode's tissue, target, probe, camera, motions and errors in 3-D, on one timeline,
`tick`, at the control rate.

`gammapilot view` writes demonstrations (sim_harness/view.py), `gammapilot metrics --rrd` rollouts
as their telemetry arrives (client/telemetry_recording.py); both go through `EpisodeRecording`, so a
demonstration and a rollout look alike. rerun-sdk is the `viz` extra (a 170 MB wheel, in no image):
it is imported when a recording is opened, never at module level.

Entities of an episode, under its root (`demo_3`, or `<run>/<policy>/ep<i>`; see ENTITIES):
world (z up, metres) holds the tissue mesh, the target polygon on it, the planned tip path, the
executed one (growing), the tip frame with the probe axis, the camera (frustum, RGB, depth,
target mask) and the expert's and the policy's motions as arrows from the tip, and where the
probe counts the count-rate map over the tissue (a dot per tick where the probe axis met it,
coloured by the rate) with the true nodes, the injection site and the nodes found; series
holds standoff, tilt, distance and angle error, the covered area, gamma counts and count
rate as scalars.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

TIMELINE = "tick"
PATH_CHUNK = 256  # executed-path points per entity: each tick re-logs at most this many
# Ticks held and sent together (one columnar message per entity: a tenth of the per-message
# cost of logging each tick); TelemetryRecording also sends them after FLUSH_S or when idle.
BATCH_TICKS = 32
LIFT_M = 0.0008  # lines drawn on the tissue sit this far above it, so the mesh does not hide them
POLYGON_STEP_M = 0.002  # target edges are resampled this finely to follow the curved surface
COVERED_TOLERANCE_M = 0.0002  # the covered area's outline is drawn simplified to this

# Paths below an episode's root. world/executed_path/<k> holds points k*PATH_CHUNK onwards.
ENTITIES = {
    "world": "world",
    "tissue": "world/tissue",
    "target": "world/target",
    "planned_path": "world/planned_path",
    "executed_path": "world/executed_path",
    "tip": "world/tip",
    "probe_axis": "world/tip/probe_axis",
    "covered": "world/covered",
    "count_rate": "world/count_rate",
    "true_nodes": "world/nodes/true",
    "injection": "world/nodes/injection",
    "found_nodes": "world/nodes/found",
    "node_depths": "world/nodes/depth",  # a line from each true node up to the surface
    "expert_motion": "world/motion/expert",
    "predicted_motion": "world/motion/predicted",
    "camera": "world/camera",
    "image": "world/camera/image",
    "rgb": "world/camera/image/rgb",
    "depth": "world/camera/image/depth",
    "mask": "world/camera/image/mask",
    "series": "series",
    "notes": "notes",
}
# Scalar series (under series/) and the factor from SI units: reports print cm and degrees.
SERIES = {
    "standoff_cm": 100.0,
    "tilt_deg": math.degrees(1.0),
    "distance_error_cm": 100.0,
    "angle_error_deg": math.degrees(1.0),
    "covered_cm2": 1e4,
    "coverage_pct": 100.0,
    "gamma_counts": 1.0,  # the probe's counts in the tick (telemetry version 2)
    "count_rate_cps": 1.0,  # the same as a rate, what the count-rate map shows
}
COLOURS = {
    "target": (255, 210, 0),
    "planned_path": (80, 160, 255),
    "executed_path": (255, 255, 255),
    "covered": (60, 220, 90),
    "expert_motion": (80, 160, 255),
    "predicted_motion": (255, 120, 30),
    "probe_axis": (230, 230, 230),
    "true_nodes": (0, 190, 230),  # the report's count-rate map's cyan
    "hidden_nodes": (0, 95, 115),  # true nodes below the detection limit
    "injection": (230, 60, 230),
    "found_nodes": (60, 255, 60),
}
# The count-rate map's colours: matplotlib's inferno (as the report's count-rate PNG), sampled
# at nine points from 0 to the episode's highest rate, linear between them.
INFERNO = np.array([(0, 0, 4), (31, 12, 72), (85, 15, 109), (136, 34, 106), (186, 54, 85),
                    (227, 89, 51), (249, 140, 10), (249, 201, 50), (252, 255, 164)], float)
COUNT_RATE_RADIUS_M = 0.0012  # a dot of the count-rate map


def inferno(value: np.ndarray, top: float) -> np.ndarray:
    """RGB uint8 [N, 3] of values [N] on a scale from 0 to `top` (clipped)."""
    x = np.clip(np.asarray(value, float) / max(float(top), 1e-12), 0.0, 1.0)
    stops = np.linspace(0.0, 1.0, len(INFERNO))
    return np.stack([np.interp(x, stops, INFERNO[:, c]) for c in range(3)], axis=1).round() \
        .astype(np.uint8)


class RerunMissingError(RuntimeError):
    """rerun-sdk is not installed (the `viz` extra)."""


def import_rerun():
    """Import rerun, or raise RerunMissingError saying how to get it."""
    try:
        import rerun
    except ImportError:
        raise RerunMissingError(
            "Rerun recordings need rerun-sdk: pip install 'gammapilot[viz]'"
        ) from None
    return rerun


def open_recording(path: str | Path, application_id: str = "gammapilot",
                   recording_id: str | None = None):
    """Open a RecordingStream that writes to `path` as data is logged.

    A viewer can follow the file while it grows; only the `tick` timeline is kept (no
    wall-clock `log_time`).
    """
    rr = import_rerun()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    rec.set_log_time_enabled(False)
    rec.save(str(path))
    return rec


def close_recording(rec) -> None:
    """Flush everything logged and close the file (it then carries its footer and index)."""
    rec.flush()
    rec.disconnect()


@dataclasses.dataclass
class TissueMesh:
    """The tissue in world coordinates [m], with its texture or one colour.

    Vertices [V,3], triangle indices [F,3], and when known vertex normals [V,3], texture
    coordinates [V,2] (OpenGL: v up) and the texture image (uint8 [H,W,3]); else one colour
    (RGBA in [0,1]).
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    rgba: tuple[float, float, float, float] = (0.80, 0.45, 0.42, 1.0)

    @classmethod
    def from_trimesh(cls, mesh, rgba=(0.80, 0.45, 0.42, 1.0)) -> TissueMesh:
        """From a trimesh.Trimesh (duck-typed: the client does not need trimesh)."""
        uv = texture = None
        visual = getattr(mesh, "visual", None)
        if getattr(visual, "uv", None) is not None:
            image = getattr(getattr(visual, "material", None), "image", None)
            if image is not None:
                uv = np.asarray(visual.uv, np.float32)
                texture = np.asarray(image.convert("RGB"), np.uint8)
        return cls(
            vertices=np.asarray(mesh.vertices, np.float32),
            faces=np.asarray(mesh.faces, np.uint32),
            normals=np.asarray(mesh.vertex_normals, np.float32),
            uv=uv,
            texture=texture,
            rgba=tuple(rgba),
        )


class HeightMap:
    """z of the tissue's top surface over world x-y, from its vertices.

    The highest vertex in each cell of a grid about as fine as the mesh, empty cells filled from
    their neighbours. Good to a fraction of a millimetre on a smooth patch: enough to draw lines
    onto it.
    """

    def __init__(self, vertices: np.ndarray, cell_m: float | None = None):
        v = np.asarray(vertices, np.float64)
        lo, hi = v[:, :2].min(axis=0), v[:, :2].max(axis=0)
        if cell_m is None:  # about two vertices per cell on a regular mesh
            cell_m = max(float(np.sqrt(np.prod(np.maximum(hi - lo, 1e-6)) / len(v))) * 1.5,
                         1e-4)
        self.lo, self.cell = lo, cell_m
        shape = np.maximum(np.ceil((hi - lo) / cell_m).astype(int), 1) + 1
        ij = self._cells(v[:, :2], shape)
        z = np.full(shape, -np.inf)
        np.maximum.at(z, (ij[:, 0], ij[:, 1]), v[:, 2])
        for _ in range(int(shape.max())):  # fill holes from the nearest filled cells
            empty = ~np.isfinite(z)
            if not empty.any():
                break
            padded = np.pad(z, 1, constant_values=-np.inf)
            near = np.max([padded[1 + di:padded.shape[0] - 1 + di, 1 + dj:padded.shape[1] - 1 + dj]
                           for di in (-1, 0, 1) for dj in (-1, 0, 1)], axis=0)
            z = np.where(empty, near, z)
        self.z = np.where(np.isfinite(z), z, float(v[:, 2].max()))

    def _cells(self, xy: np.ndarray, shape) -> np.ndarray:
        ij = np.floor((np.asarray(xy, np.float64) - self.lo) / self.cell + 0.5).astype(int)
        return np.clip(ij, 0, np.asarray(shape) - 1)

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        """Return z [N] [m] at points xy [N, 2] [m] (clamped to the mesh's extent)."""
        ij = self._cells(np.asarray(xy, np.float64).reshape(-1, 2), self.z.shape)
        return self.z[ij[:, 0], ij[:, 1]]


def densify(points: np.ndarray, step_m: float, closed: bool = False) -> np.ndarray:
    """Return the polyline [N, D] with points inserted so no segment is over step_m [m] in x-y."""
    p = np.asarray(points, np.float64)
    if closed and len(p) > 1 and not np.allclose(p[0], p[-1]):
        p = np.vstack([p, p[:1]])
    if len(p) < 2:
        return p
    seg = p[1:] - p[:-1]
    n = np.maximum(np.ceil(np.linalg.norm(seg[:, :2], axis=1) / step_m), 1).astype(int)
    which = np.repeat(np.arange(len(seg)), n)  # segment of each new point
    first = np.cumsum(n) - n
    s = (np.arange(int(n.sum())) - first[which] + 1) / n[which]
    return np.vstack([p[:1], p[which] + s[:, None] * seg[which]])


@dataclasses.dataclass
class _Tick:
    """A tick held by EpisodeRecording until its next flush."""

    tick: int
    pose: np.ndarray  # x, y, z, qw, qx, qy, qz
    path_len: int  # executed-path points up to and including this tick
    rgb: np.ndarray | None
    depth: np.ndarray | None
    mask: np.ndarray | None
    motions: dict[str, np.ndarray | None]  # arrow vector in the world, None: cleared
    series: dict[str, float]  # in SERIES' units


class EpisodeRecording:
    """One episode in a recording stream, under `root`.

    Log the scene once (`scene`, `camera`), then each tick (`tick`; sent `batch_ticks` at a
    time, and by `flush`), then, when known, the covered area (`coverage`). Call `flush` after
    the last tick.
    """

    def __init__(self, rec, root: str, batch_ticks: int | None = None):
        self.rr = import_rerun()
        self.rec = rec
        self.root = root.strip("/")
        self.height: HeightMap | None = None
        self.standoff_target_m: float = 0.03
        self.T_world_cam: np.ndarray | None = None
        self._path: list[np.ndarray] = []
        self.batch_ticks = max(int(BATCH_TICKS if batch_ticks is None else batch_ticks), 1)
        self._held: list[_Tick] = []  # ticks not yet sent (tick, then flush)

    def path(self, name: str) -> str:
        """Return the full entity path of ENTITIES[name] (or of a series name)."""
        sub = ENTITIES.get(name) or f"{ENTITIES['series']}/{name}"
        return f"{self.root}/{sub}"

    def _log(self, name: str, *archetypes, static: bool = False) -> None:
        self.rec.log(self.path(name), *archetypes, static=static)

    # --- once per episode --------------------------------------------------------------------

    def scene(
        self,
        tissue: TissueMesh | None,
        polygon_xy: np.ndarray | None = None,
        polygon_world: np.ndarray | None = None,
        planned_path_world: np.ndarray | None = None,
        standoff_target_m: float = 0.03,
        reference_points: np.ndarray | None = None,
    ) -> None:
        """Log the static scene: world axes, tissue, target polygon, planned tip path, probe axis.

        The target polygon is lifted onto the tissue (without a mesh, onto the nearest of
        `reference_points`, or given as polygon_world); the probe axis is drawn in the tip frame.
        """
        rr = self.rr
        self.standoff_target_m = float(standoff_target_m)
        self._log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if tissue is not None:
            self.height = HeightMap(tissue.vertices)
            kwargs: dict[str, Any] = {"vertex_normals": tissue.normals}
            if tissue.texture is not None and tissue.uv is not None:
                # OBJ's v runs upward; Rerun samples textures with v running down the image.
                uv = np.column_stack([tissue.uv[:, 0], 1.0 - tissue.uv[:, 1]])
                kwargs.update(vertex_texcoords=uv, albedo_texture=tissue.texture)
            else:
                kwargs.update(albedo_factor=tissue.rgba)
            self._log("tissue", rr.Mesh3D(vertex_positions=tissue.vertices,
                                          triangle_indices=tissue.faces, **kwargs), static=True)
        else:
            self.note("no tissue mesh: the scene's mesh was not found", static=True)
        target = self._target(polygon_xy, polygon_world, reference_points)
        if target is not None:
            self._log("target", rr.LineStrips3D([target], colors=[COLOURS["target"]],
                                                radii=[0.0006]), static=True)
        if planned_path_world is not None and len(planned_path_world) > 1:
            self._log("planned_path", rr.LineStrips3D(
                [np.asarray(planned_path_world, np.float32)[:, :3]],
                colors=[COLOURS["planned_path"]], radii=[0.0004]), static=True)
        axis = [[0.0, 0.0, self.standoff_target_m]]
        self._log("probe_axis", rr.Arrows3D(origins=[[0.0, 0.0, 0.0]], vectors=axis,
                                            colors=[COLOURS["probe_axis"]], radii=[0.0005]),
                  static=True)

    def _target(self, polygon_xy, polygon_world, reference_points) -> np.ndarray | None:
        if polygon_xy is None and polygon_world is None:
            return None
        if self.height is not None or polygon_world is None:
            xy = np.asarray(polygon_xy if polygon_xy is not None else polygon_world, float)[:, :2]
            ring = densify(xy, POLYGON_STEP_M, closed=True)
            return np.column_stack([ring, self.surface_z(ring, reference_points)]).astype(
                np.float32)
        return densify(np.asarray(polygon_world, float), POLYGON_STEP_M, closed=True).astype(
            np.float32)

    def surface_z(self, xy: np.ndarray, reference_points: np.ndarray | None = None) -> np.ndarray:
        """Return z [N] just above the tissue at xy [N, 2].

        From the mesh; without one, the z of the nearest reference point (e.g. where the probe axis
        met the tissue), else 0.
        """
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        if self.height is not None:
            return self.height(xy) + LIFT_M
        ref = None if reference_points is None else np.asarray(reference_points, float)
        if ref is not None:
            ref = ref[np.all(np.isfinite(ref), axis=1)]
        if ref is None or not len(ref):
            return np.zeros(len(xy))
        d = np.linalg.norm(xy[:, None, :] - ref[None, :, :2], axis=2)
        return ref[np.argmin(d, axis=1), 2] + LIFT_M

    def camera(self, K: np.ndarray, T_world_cam: np.ndarray, width: int, height: int,
               static: bool = True) -> None:
        """Log the camera's pose (OpenCV axes: x right, y down, z forward) and its pinhole.

        Drawn as a frustum in the 3-D view.
        """
        rr = self.rr
        T = np.asarray(T_world_cam, np.float64)
        self.T_world_cam = T
        self._log("camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]),
                  static=static)
        self._log("image", rr.Pinhole(image_from_camera=np.asarray(K, np.float64),
                                      resolution=[int(width), int(height)],
                                      camera_xyz=rr.ViewCoordinates.RDF,
                                      image_plane_distance=0.02), static=static)
        self._log("mask", rr.AnnotationContext([(0, "background", (0, 0, 0, 0)),
                                                (1, "target", (255, 210, 0, 110))]),
                  static=True)

    def note(self, text: str, static: bool = False) -> None:
        """Log a line of text under the episode's notes."""
        self._log("notes", self.rr.TextLog(text), static=static)

    # --- every tick --------------------------------------------------------------------------

    def tick(
        self,
        tick: int,
        tip_pose_world: np.ndarray,
        rgb: np.ndarray | None = None,
        depth: np.ndarray | None = None,
        mask: np.ndarray | None = None,
        expert_delta_cam: np.ndarray | None = None,
        pred_delta_cam: np.ndarray | None = None,
        series: Mapping[str, float] | None = None,
    ) -> None:
        """Log one tick: the tip frame, the path so far, the camera's images, motions and series.

        The tip frame is (x, y, z, qw, qx, qy, qz) in the world; the motions are the position part
        of each N-step delta, camera frame, drawn from the tip in the world; scalar series are in
        SI units (SERIES' names, converted here; a NaN is logged as a gap). Held until `flush` (by
        itself every `batch_ticks` ticks), which sends the held ticks in one columnar message per
        entity.
        """
        self.rec.set_time(TIMELINE, sequence=int(tick))  # what is logged next goes at this tick
        pose = np.array(tip_pose_world, np.float64)
        self._path.append(pose[:3].astype(np.float32))
        motions: dict[str, np.ndarray | None] = {}  # world vector, or None: cleared
        for name, delta in (("expert_motion", expert_delta_cam),
                            ("predicted_motion", pred_delta_cam)):
            if delta is None:
                continue
            d = np.asarray(delta, np.float64)[:3]
            ok = self.T_world_cam is not None and np.all(np.isfinite(d))
            motions[name] = self.T_world_cam[:3, :3] @ d if ok else None
        self._held.append(_Tick(
            int(tick), pose, len(self._path),
            *(None if a is None else np.asarray(a, dt) for a, dt in (
                (rgb, np.uint8), (depth, np.float32), (mask, np.uint8))),
            motions,
            {name: float(v) * SERIES.get(name, 1.0) for name, v in (series or {}).items()},
        ))
        if len(self._held) >= self.batch_ticks:
            self.flush()

    @property
    def held(self) -> int:
        """Ticks logged but not yet sent (see `flush`)."""
        return len(self._held)

    def flush(self) -> None:
        """Send the ticks held since the last flush.

        Per entity one `send_columns` message (its rows at their ticks), the same data `rr.log` per
        tick would have written.
        """
        rows, self._held = self._held, []
        if not rows:
            return
        rr = self.rr
        ticks = np.array([r.tick for r in rows], np.int64)

        def send(path: str, which: Sequence[int] | None, columns) -> None:
            t = ticks if which is None else ticks[np.asarray(which, int)]
            self.rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, sequence=t)],
                                  columns=columns)

        n = len(rows)
        pose = np.stack([r.pose for r in rows])
        send(self.path("tip"), None, [
            *rr.Transform3D.columns(translation=pose[:, :3], quaternion=pose[:, [4, 5, 6, 3]]),
            *rr.TransformAxes3D.columns(axis_length=np.full(n, 0.01, np.float32)),
        ])
        # the executed path: each tick the whole line so far, in entities of PATH_CHUNK points
        # (chunk k starts at point k*PATH_CHUNK - 1, so the chunks join)
        path = np.stack(self._path)
        by_chunk: dict[int, list[int]] = {}
        for i, r in enumerate(rows):
            by_chunk.setdefault((r.path_len - 1) // PATH_CHUNK, []).append(i)
        for k, which in by_chunk.items():
            start = max(k * PATH_CHUNK - 1, 0)
            m = len(which)
            send(f"{self.path('executed_path')}/{k:04d}", which, rr.LineStrips3D.columns(
                strips=[path[start:rows[i].path_len] for i in which],
                colors=np.tile(np.array([(*COLOURS["executed_path"], 255)], np.uint8), (m, 1)),
                radii=np.full(m, 0.0004, np.float32)))
        for name, archetype, model, kind, extra in (
                ("rgb", rr.Image, "RGB", "U8", {}),
                ("depth", rr.DepthImage, None, "F32", {"meter": 1.0}),
                ("mask", rr.SegmentationImage, None, "U8", {})):
            shapes: dict[tuple[int, ...], list[int]] = {}
            for i, r in enumerate(rows):
                image = getattr(r, name)
                if image is not None:
                    shapes.setdefault(image.shape, []).append(i)
            for shape, which in shapes.items():  # one message per image size
                m = len(which)
                fmt = rr.components.ImageFormat(width=shape[1], height=shape[0],
                                                color_model=model, channel_datatype=kind)
                buffer = np.stack([getattr(rows[i], name) for i in which]).reshape(m, -1)
                send(self.path(name), which, archetype.columns(
                    buffer=buffer.view(np.uint8), format=[fmt] * m,
                    **{key: np.full(m, v, np.float32) for key, v in extra.items()}))
        for name in ("expert_motion", "predicted_motion"):
            drawn = [i for i, r in enumerate(rows) if r.motions.get(name) is not None]
            cleared = [i for i, r in enumerate(rows)
                       if name in r.motions and r.motions[name] is None]
            if drawn:
                m = len(drawn)
                send(self.path(name), drawn, rr.Arrows3D.columns(
                    origins=pose[drawn, :3], vectors=np.stack([rows[i].motions[name]
                                                               for i in drawn]),
                    colors=np.tile(np.array([(*COLOURS[name], 255)], np.uint8), (m, 1)),
                    radii=np.full(m, 0.0006, np.float32)))
            if cleared:
                send(self.path(name), cleared,
                     rr.Clear.columns(is_recursive=np.zeros(len(cleared), bool)))
        names: dict[str, list[int]] = {}
        for i, r in enumerate(rows):
            for name in r.series:
                names.setdefault(name, []).append(i)
        for name, which in names.items():
            send(self.path(name), which, rr.Scalars.columns(
                scalars=np.array([rows[i].series[name] for i in which], np.float64)))

    # --- once the episode is known in full ----------------------------------------------------

    def coverage(
        self,
        ticks: Sequence[int],
        hits_xy: np.ndarray,
        valid: np.ndarray,
        radius_m: float,
        polygon_xy: np.ndarray | None = None,
        reference_points: np.ndarray | None = None,
    ) -> dict[str, float]:
        """Log the covered area tick by tick; return the final figures (covered_cm2, coverage_pct).

        A disc of radius_m swept along the valid hit points, as client.metrics.covered_area counts
        it: its outline on the tissue, its area and, with the target polygon, the share of the
        target covered. May be logged after the ticks themselves (Rerun places data at any tick).
        """
        import shapely
        from shapely.geometry import Point, Polygon

        rr = self.rr
        target = Polygon(polygon_xy) if polygon_xy is not None else None
        covered = Polygon()
        prev: np.ndarray | None = None
        ticks = [int(t) for t in ticks]
        area = np.zeros(len(ticks))
        share = np.full(len(ticks), np.nan)
        outlines: list[tuple[int, list[np.ndarray]]] = []  # (tick, its rings) where it grew
        for i, (tick, p, ok) in enumerate(zip(ticks, np.asarray(hits_xy, float),
                                              np.asarray(valid, bool), strict=True)):
            if ok and np.all(np.isfinite(p)):
                piece = (Point(p).buffer(radius_m, quad_segs=32) if prev is None
                         else shapely.LineString([prev, p]).buffer(radius_m, quad_segs=32))
                covered = shapely.union(covered, piece)
                prev = p
                outlines.append((tick, self._rings(covered.simplify(COVERED_TOLERANCE_M),
                                                   reference_points)))
            else:
                prev = None
            area[i] = covered.area
            if target is not None and target.area > 0:
                share[i] = target.intersection(covered).area / target.area
        if outlines:  # the outlines in one message: a row of strips per tick
            n = len(outlines)
            strips = rr.LineStrips3D.columns(strips=[r for _, rings in outlines for r in rings])
            self.rec.send_columns(
                self.path("covered"),
                indexes=[rr.TimeColumn(TIMELINE, sequence=[t for t, _ in outlines])],
                columns=[*strips.partition([len(rings) for _, rings in outlines]),
                         *rr.LineStrips3D.columns(
                             colors=np.tile(np.array([(*COLOURS["covered"], 255)], np.uint8),
                                            (n, 1)),
                             radii=np.full(n, 0.0007, np.float32))])
        # the series in one message each
        index = [rr.TimeColumn(TIMELINE, sequence=ticks)]
        self.rec.send_columns(self.path("covered_cm2"), indexes=index,
                              columns=rr.Scalars.columns(scalars=area * SERIES["covered_cm2"]))
        if target is not None:
            self.rec.send_columns(self.path("coverage_pct"), indexes=index,
                                  columns=rr.Scalars.columns(
                                      scalars=share * SERIES["coverage_pct"]))
        last = len(ticks) - 1
        return {"covered_cm2": float(area[last]) * 1e4 if ticks else 0.0,
                "coverage_pct": float(share[last]) * 100 if ticks else float("nan")}

    def count_rate(self, ticks: Sequence[int], surface_world: np.ndarray,
                   rate_cps: np.ndarray) -> dict[str, float]:
        """Log the count-rate map over the tissue tick by tick; return the highest rate.

        A dot where the probe axis met the tissue (surface_world [T, 3], NaN: it missed; lifted
        onto the mesh when there is one) coloured by that tick's count rate [cps] on the episode's
        scale (inferno, 0 to its highest rate), each tick showing every dot so far (entities
        count_rate/<k> of PATH_CHUNK dots each, one message per entity), and the rate as the
        count_rate_cps series. May be logged after the ticks themselves.
        """
        rr = self.rr
        ticks = np.asarray([int(t) for t in ticks])
        rate = np.asarray(rate_cps, float)
        points = np.asarray(surface_world, float).reshape(-1, 3).copy()
        ok = np.all(np.isfinite(points), axis=1) & np.isfinite(rate)
        if self.height is not None and ok.any():
            points[ok, 2] = self.surface_z(points[ok, :2])
        top = float(rate[ok].max()) if ok.any() else 0.0
        colours = inferno(rate, top)
        self.rec.send_columns(self.path("count_rate_cps"),
                              indexes=[rr.TimeColumn(TIMELINE, sequence=ticks)],
                              columns=rr.Scalars.columns(scalars=rate))
        for k in range(0, len(ticks), PATH_CHUNK):
            # tick i of this chunk shows the chunk's dots k .. i (those that hit the tissue)
            mine = np.arange(k, min(k + PATH_CHUNK, len(ticks)))
            index = [np.flatnonzero(ok[k:i + 1]) + k for i in mine]
            flat = np.concatenate(index)
            self.rec.send_columns(
                f"{self.path('count_rate')}/{k // PATH_CHUNK:04d}",
                indexes=[rr.TimeColumn(TIMELINE, sequence=ticks[mine])],
                columns=rr.Points3D.columns(
                    positions=points[flat].astype(np.float32), colors=colours[flat],
                    radii=np.full(len(flat), COUNT_RATE_RADIUS_M, np.float32),
                ).partition([len(i) for i in index]),
            )
        return {"max_count_rate_cps": top}

    def sources(self, position_world: np.ndarray, kinds: Sequence[str],
                activity_mbq: Sequence[float], depth_m: Sequence[float],
                surface_world: np.ndarray | None = None,
                detectable: Sequence[bool] | None = None,
                found_world: np.ndarray | None = None,
                found_activity_mbq: Sequence[float] | None = None) -> None:
        """Log the radio-labelled sources in the tissue (static).

        The true nodes (labelled with activity and depth; dimmer when below the detection limit,
        `detectable` per node) with a line up to the surface point above each (`surface_world`),
        so the mesh does not hide where they are, the injection site and, when the counts were
        localised, the nodes found.
        """
        rr = self.rr
        pos = np.asarray(position_world, float).reshape(-1, 3)
        nodes = [i for i, k in enumerate(kinds) if k == "node"]
        if nodes:
            ok = list(detectable) if detectable is not None else [True] * len(nodes)
            if surface_world is not None:
                top = np.asarray(surface_world, float).reshape(-1, 3)
                self._log("node_depths", rr.LineStrips3D(
                    [np.stack([pos[i], top[i] + [0.0, 0.0, LIFT_M]]) for i in nodes],
                    colors=[COLOURS["true_nodes" if o else "hidden_nodes"] for o in ok],
                    radii=[0.0003]), static=True)
            self._log("true_nodes", rr.Points3D(
                pos[nodes], radii=[0.0008 + 0.0004 * min(float(activity_mbq[i]), 5.0)
                                   for i in nodes],
                colors=[COLOURS["true_nodes" if o else "hidden_nodes"] for o in ok],
                labels=[f"{activity_mbq[i]:.1f} MBq, {100 * depth_m[i]:.1f} cm deep"
                        + ("" if o else " (below the limit)") for i, o in zip(nodes, ok,
                                                                              strict=True)]),
                static=True)
        inj = [i for i, k in enumerate(kinds) if k == "injection"]
        if inj:
            self._log("injection", rr.Points3D(
                pos[inj], radii=[0.002], colors=[COLOURS["injection"]],
                labels=[f"injection site, {activity_mbq[i]:.0f} MBq" for i in inj]), static=True)
        if found_world is not None and len(found_world):
            found = np.asarray(found_world, float).reshape(-1, 3)
            act = list(found_activity_mbq or [float("nan")] * len(found))
            self._log("found_nodes", rr.Points3D(
                found, radii=[0.0012], colors=[COLOURS["found_nodes"]],
                labels=[f"found: {a:.2f} MBq" for a in act]), static=True)

    def _rings(self, geometry, reference_points) -> list[np.ndarray]:
        polys = getattr(geometry, "geoms", [geometry])
        rings = []
        for poly in polys:
            for ring in (poly.exterior, *poly.interiors):  # buffers' rings are fine already
                xy = np.asarray(ring.coords)[:, :2]
                rings.append(np.column_stack([xy, self.surface_z(xy, reference_points)])
                             .astype(np.float32))
        return rings


def eye_for(T_world_cam: np.ndarray, target_m: np.ndarray, turn_deg: float = 55.0,
            back: float = 1.4):
    """Return a 3-D view's eye (position, look target) beside the scene's camera.

    The camera turned `turn_deg` about the vertical through `target_m` and `back` times as far,
    so the camera's frustum, the probe and the paths are seen from the side rather than through
    the camera's image.
    """
    cam = np.asarray(T_world_cam, float)[:3, 3]
    target = np.asarray(target_m, float)
    a = math.radians(turn_deg)
    R = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                  [0.0, 0.0, 1.0]])
    return target + back * (R @ (cam - target)), target


def episode_blueprint(roots: Sequence[str], eyes: Mapping[str, tuple] | None = None,
                      errors: bool = True):
    """Return the viewer's layout: a tab per episode.

    Each tab has the 3-D scene (its eye from `eyes`, see `eye_for`), the camera's RGB with the
    target mask and its depth, and the series (standoff and tilt; distance and angle error when
    `errors`, i.e. a policy predicted; coverage). The depth image stays out of the 3-D view,
    where Rerun would draw it as a point cloud over the tissue.
    """
    import rerun.blueprint as rrb

    tabs = []
    for root in roots:
        s = f"{root}/{ENTITIES['series']}"
        depth = f"{root}/{ENTITIES['depth']}"
        eye = (eyes or {}).get(root)
        controls = (rrb.EyeControls3D(position=eye[0], look_target=eye[1], eye_up=[0, 0, 1])
                    if eye is not None else None)
        plots = [rrb.TimeSeriesView(origin=s, name="standoff cm, tilt deg",
                                    contents=[f"{s}/standoff_cm", f"{s}/tilt_deg"])]
        if errors:
            plots.append(rrb.TimeSeriesView(
                origin=s, name="distance error cm, angle error deg",
                contents=[f"{s}/distance_error_cm", f"{s}/angle_error_deg"]))
        plots.append(rrb.TimeSeriesView(origin=s, name="covered cm², coverage %",
                                        contents=[f"{s}/covered_cm2", f"{s}/coverage_pct"]))
        plots.append(rrb.TimeSeriesView(origin=s, name="gamma counts per tick, count rate cps",
                                        contents=[f"{s}/gamma_counts", f"{s}/count_rate_cps"]))
        tabs.append(rrb.Horizontal(
            rrb.Spatial3DView(origin=f"{root}/world", name="scene",
                              contents=["$origin/**", f"- {depth}"], eye_controls=controls),
            rrb.Vertical(
                rrb.Horizontal(
                    rrb.Spatial2DView(origin=f"{root}/{ENTITIES['image']}", name="camera",
                                      contents=["$origin/**", f"- {depth}"]),
                    rrb.Spatial2DView(origin=f"{root}/{ENTITIES['image']}", name="depth",
                                      contents=[depth]),
                ),
                *plots,
                row_shares=[2] + [1] * len(plots),
            ),
            column_shares=[3, 2],
            name=root,
        ))
    return rrb.Blueprint(rrb.Tabs(*tabs) if len(tabs) != 1 else tabs[0],
                         rrb.TimePanel(state="expanded"), collapse_panels=False)
