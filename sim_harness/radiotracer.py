"""The simulated radiotracer and the probe's counts.

Sentinel nodes under the target area, an injection site beside it and a uniform body
background (drawn from an episode's seed), and the Poisson counts the probe records each tick
(client/gamma.py's response model, the path through tissue ray-cast through the scene's mesh).

The activities follow a SENSEI study's protocol: 240 MBq of Tc-99m nanocolloid injected; the
scan 2-6 h later (decay to 79-50 %). Sentinel nodes take up about 1 % of the dose, from 0.2 to
2 % (0.5-4.8 MBq at injection), so 0.2-4 MBq at the scan, drawn log-uniform; the injection site
keeps > 90 %: 110-170 MBq at the scan. What is neither (< 10 %) spreads through blood and
lymph, about 70 L: 20-150 MBq/m^3 (2e-5 to 1.5e-4 MBq/ml) of uniform background.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from gammapilot.client.gamma import ProbeModel, probe_axis

NODE, INJECTION = "node", "injection"


@dataclasses.dataclass(frozen=True)
class SourceConfig:
    """How sources are drawn (ranges are [low, high]; m, MBq).

    n_nodes: 0 to 3 nodes, each under a uniform point of the target area, depth_m below the
    surface along the inward normal, at least node_spacing_m apart; the injection site
    injection_distance_m outside the target area's edge, on the tissue; background a uniform
    concentration [MBq/m^3].
    """

    n_nodes: tuple[int, int] = (0, 3)
    depth_m: tuple[float, float] = (0.005, 0.03)
    node_activity_mbq: tuple[float, float] = (0.2, 4.0)  # log-uniform
    node_spacing_m: float = 0.015
    injection: bool = True
    injection_activity_mbq: tuple[float, float] = (110.0, 170.0)
    injection_depth_m: tuple[float, float] = (0.01, 0.03)
    injection_distance_m: tuple[float, float] = (0.03, 0.06)
    background_mbq_per_m3: tuple[float, float] = (20.0, 150.0)

    def __post_init__(self) -> None:
        lo, hi = self.n_nodes
        if not 0 <= lo <= hi:
            raise ValueError(f"n_nodes: need 0 <= low <= high, got {self.n_nodes}")
        for name in ("depth_m", "node_activity_mbq", "injection_activity_mbq",
                     "injection_depth_m", "injection_distance_m", "background_mbq_per_m3"):
            a, b = getattr(self, name)
            if not 0 <= a <= b:
                raise ValueError(f"{name}: need 0 <= low <= high, got {(a, b)}")
        if self.node_activity_mbq[0] <= 0:
            raise ValueError("node_activity_mbq: the low end must be > 0 (log-uniform)")


@dataclasses.dataclass(frozen=True)
class RadiationConfig:
    """Sources, the probe's response and whether counts are simulated at all.

    counts=False: sources are still drawn and recorded, no counts.
    """

    sources: SourceConfig = dataclasses.field(default_factory=SourceConfig)
    probe: ProbeModel = dataclasses.field(default_factory=ProbeModel)
    counts: bool = True

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RadiationConfig:
        """Build a config from its `dataclasses.asdict` form (missing parts take the defaults)."""
        src = {k: tuple(v) if isinstance(v, list) else v for k, v in d.get("sources", {}).items()}
        return cls(SourceConfig(**src), ProbeModel.from_dict(d.get("probe", {})),
                   bool(d.get("counts", True)))


@dataclasses.dataclass
class Sources:
    """The point sources of one episode (world frame, m, MBq) and the body background.

    position_world [S, 3]; surface_world [S, 3], the surface point above each (the source is
    depth_m below it along -normal_world [S, 3], the outward normal); kind: "node" or
    "injection" each. background_cps: the background's rate for the probe model it was made
    with (client.gamma.ProbeModel.background_cps).
    """

    position_world: np.ndarray
    surface_world: np.ndarray
    normal_world: np.ndarray
    depth_m: np.ndarray
    activity_mbq: np.ndarray
    kind: tuple[str, ...]
    background_mbq_per_m3: float
    background_cps: float

    @property
    def nodes(self) -> np.ndarray:
        """Indices of the sentinel nodes."""
        return np.array([i for i, k in enumerate(self.kind) if k == NODE], int)

    def to_dict(self) -> dict[str, Any]:
        """JSON form (the dataset's demo_config and the episode summary carry it)."""
        return {
            "position_world": np.round(self.position_world, 6).tolist(),
            "surface_world": np.round(self.surface_world, 6).tolist(),
            "normal_world": np.round(self.normal_world, 6).tolist(),
            "depth_m": np.round(self.depth_m, 6).tolist(),
            "activity_mbq": np.round(self.activity_mbq, 6).tolist(),
            "kind": list(self.kind),
            "background_mbq_per_m3": round(float(self.background_mbq_per_m3), 6),
            "background_cps": round(float(self.background_cps), 6),
        }


def _empty3() -> np.ndarray:
    return np.zeros((0, 3))


def _points_in(polygon, rng: np.random.Generator, n: int) -> np.ndarray:
    """Draw n points uniform in a shapely polygon (rejection from its bounding box)."""
    import shapely

    x0, y0, x1, y1 = polygon.bounds
    out = np.zeros((0, 2))
    for _ in range(100):
        cand = rng.uniform((x0, y0), (x1, y1), (4 * n + 8, 2))
        out = np.concatenate([out, cand[shapely.contains_xy(polygon, cand[:, 0], cand[:, 1])]])
        if len(out) >= n:
            break
    return out[:n]


def draw_sources(world, polygon, rng: np.random.Generator,
                 cfg: RadiationConfig = RadiationConfig()) -> Sources:
    """Draw the sources of one episode over its target polygon, on the world's tissue.

    The polygon is in world x-y (shapely). Draws from rng only (the caller gives the episode's
    own stream).
    """
    s = cfg.sources
    n_want = int(rng.integers(s.n_nodes[0], s.n_nodes[1] + 1))
    pos, surf, nrm, depth, act, kind = [], [], [], [], [], []
    tries = 0
    while len(pos) < n_want and tries < 50:
        tries += 1
        xy = _points_in(polygon, rng, 1)
        if not len(xy):
            break
        p, n, hit = world.project_down(xy)
        if not hit[0]:
            continue
        d = rng.uniform(*s.depth_m)
        a = math.exp(rng.uniform(*np.log(s.node_activity_mbq)))
        x = p[0] - d * n[0]
        if any(np.linalg.norm(x - q) < s.node_spacing_m for q in pos):
            continue
        pos.append(x), surf.append(p[0]), nrm.append(n[0]), depth.append(d), act.append(a)
        kind.append(NODE)
    if s.injection:
        site = _injection_site(world, polygon, rng, s)
        if site is not None:
            p, n, d, a = site
            pos.append(p - d * n), surf.append(p), nrm.append(n), depth.append(d), act.append(a)
            kind.append(INJECTION)
    conc = float(rng.uniform(*s.background_mbq_per_m3))
    as_arr = (lambda v: np.array(v, float).reshape(-1, 3)) if pos else (lambda v: _empty3())
    return Sources(as_arr(pos), as_arr(surf), as_arr(nrm), np.array(depth, float),
                   np.array(act, float), tuple(kind), conc, cfg.probe.background_cps(conc))


def _injection_site(world, polygon, rng: np.random.Generator, s: SourceConfig):
    """Return (surface point, normal, depth, activity) of the injection site, or None.

    The site lies injection_distance_m beyond the target area's supporting line in a random
    direction, on the tissue; None when 20 directions all miss the tissue.
    """
    c = np.array(polygon.centroid.coords[0])
    corners = np.asarray(polygon.exterior.coords)[:-1]
    for _ in range(20):
        gap = rng.uniform(*s.injection_distance_m)
        phi = rng.uniform(0, 2 * math.pi)
        u = np.array([math.cos(phi), math.sin(phi)])
        # gap beyond the area's supporting line across u (the area is convex)
        xy = c + (float(np.max((corners - c) @ u)) + gap) * u
        d = rng.uniform(*s.injection_depth_m)
        a = rng.uniform(*s.injection_activity_mbq)
        p, n, hit = world.project_down(xy[None])
        if hit[0]:
            return p[0], n[0], d, a
    return None


# --- the path through tissue --------------------------------------------------------------------


def tissue_path_m(world, sources_world: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    """Return the path length through tissue [T, S] [m] from each source to each point.

    The straight line from each source [S, 3] (in the tissue) to each point [T, 3] is ray-cast
    through the world's tissue mesh.

    One batch of rays both ways: from the source the first hit is where the line leaves the
    tissue, from the point the first hit is where it last enters; where the two agree (one
    crossing: the usual case) the path is the stretch to the exit. Where they differ (a fold
    between them) the crossings in between are found by casting on from each exit, up to 4
    more crossings. A point inside the tissue (no hit) has the whole line in tissue.
    """
    src = np.asarray(sources_world, float).reshape(-1, 3)
    pts = np.asarray(points_world, float).reshape(-1, 3)
    a = np.broadcast_to(src[None], (len(pts), len(src), 3)).reshape(-1, 3)
    b = np.broadcast_to(pts[:, None], (len(pts), len(src), 3)).reshape(-1, 3)
    r = np.linalg.norm(b - a, axis=1)
    frac = _hit_fractions(world, np.concatenate([a, b]), np.concatenate([b, a]))
    fa, fb = frac[: len(a)], frac[len(a):]
    exit_m = fa * r  # from the source
    entry_m = (1.0 - fb) * r  # the last entry, from the source
    path = np.where(np.isfinite(fa), exit_m, r)
    folded = np.isfinite(fa) & np.isfinite(fb) & (entry_m - exit_m > 1e-4)
    if folded.any():
        path[folded] += _inner_stretches(world, a[folded], b[folded], exit_m[folded],
                                         entry_m[folded], r[folded])
    return path.reshape(len(pts), len(src))


def _inner_stretches(world, a, b, exit_m, entry_m, r, max_crossings: int = 4) -> np.ndarray:
    """Return the tissue length between the first exit and the last crossing (from a) [m].

    Walking on from a + exit, each hit toggles outside / inside; the last crossing, at entry_m
    (where the line from b first meets the tissue), leaves the tissue.
    """
    eps = 1e-5
    u = (b - a) / np.maximum(r, 1e-12)[:, None]
    extra = np.zeros(len(a))
    s = exit_m.copy()  # current position along the line, outside the tissue
    inside = np.zeros(len(a), bool)
    open_at = np.zeros(len(a))
    live = np.ones(len(a), bool)
    for _ in range(max_crossings):
        if not live.any():
            break
        start = a[live] + (s[live] + eps)[:, None] * u[live]
        f = _hit_fractions(world, start, b[live])
        d = s[live] + eps + f * (r[live] - s[live] - eps)
        idx = np.flatnonzero(live)
        hit = np.isfinite(f) & (d < entry_m[idx] - 1e-4)
        for i, di, h in zip(idx, d, hit, strict=True):
            if not h:
                live[i] = False
                continue
            if inside[i]:
                extra[i] += di - open_at[i]
            else:
                open_at[i] = di
            inside[i] = not inside[i]
            s[i] = di
    # still inside at the end (or out of crossings inside): the stretch closes at entry_m
    return extra + np.where(inside, entry_m - open_at, 0.0)


def _hit_fractions(world, origins: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Return the fraction of each segment to its first tissue hit (inf: none).

    Plain pybullet ray tests, without the smooth normals SimWorld.raycast adds.
    """
    from gammapilot.sim_harness.world import _TISSUE_GROUP, MAX_RAYS_PER_CALL

    p, cid = world._p, world._cid()
    out = np.full(len(origins), np.inf)
    for lo in range(0, len(origins), MAX_RAYS_PER_CALL):
        hi = min(lo + MAX_RAYS_PER_CALL, len(origins))
        res = p.rayTestBatch(origins[lo:hi].tolist(), ends[lo:hi].tolist(),
                             collisionFilterMask=_TISSUE_GROUP, physicsClientId=cid)
        for i, h in enumerate(res):
            if h[0] == world.tissue_id:
                out[lo + i] = h[2]
    return out


# --- counts -------------------------------------------------------------------------------------


class ProbeCounter:
    """The probe's expected rate and Poisson counts over one episode's sources.

    At the control rate; the tissue paths are ray-cast at every pose asked for.
    """

    def __init__(self, world, sources: Sources, probe: ProbeModel, rate_hz: float,
                 rng: np.random.Generator):
        self.world, self.sources, self.probe, self.rng = world, sources, probe, rng
        self.dt = 1.0 / rate_hz

    def expected_cps(self, tip_pose_world: np.ndarray) -> np.ndarray:
        """Return the expected rate [cps] at tip poses [T, 7] (or [7]: a [1] array).

        The background is included.
        """
        poses = np.asarray(tip_pose_world, float).reshape(-1, 7)
        rate = np.full(len(poses), self.sources.background_cps)
        if not len(self.sources.kind):
            return rate
        face, axis = poses[:, :3], probe_axis(poses)
        src = self.sources.position_world
        unit = self.probe.unit_rate_cps(face, axis, src, tissue_path_m(self.world, src, face))
        return rate + unit @ self.sources.activity_mbq

    def counts(self, tip_pose_world: np.ndarray) -> np.ndarray:
        """Draw the counts over one tick [T] (int64) at each pose: Poisson(rate * dt)."""
        return self.rng.poisson(self.expected_cps(tip_pose_world) * self.dt).astype(np.int64)
