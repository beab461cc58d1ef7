"""Count-aware refinement of the expert's scan: a second look where the counts leave a node open.

The raster covers the target area (the paper's task); a single line of it cannot tell a node's
offset to the side from its depth, nor a faint node from the injection site's tail
(docs/radiotracer.md). After the raster, the planner localises from the counts so far with the
metrics' own fit (`client.localise`), at a lower evidence level than the report's, and every
candidate the counts leave open gets one more measurement over its estimate:

- undecided: its 2 ln likelihood ratio between `RefineConfig.open_lr` and the report's
  threshold (a node may be there), or
- found but ambiguous: a position about as likely lies more than `ambiguity_m` away (where
  along the ridge of one raster line it lies is still open).

The measurement (`RefineConfig.move`) is a crossing pass (a line across the raster through the
estimate, `cross_half_m` to each side: the second line of sight), or a dwell over the estimate
(`dwell_s` at one point: more counts, the same geometry). The moves are visited nearest first
from where the raster ended; a move whose path leaves the tissue is shortened, then dropped.
The extension is planned like the raster (steps 3-4: the standoff along the surface normal,
the expert's speed and angular-rate bounds) and joined to it in time.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gammapilot.contract.pose import make_continuous
from gammapilot.sim_harness.expert import ExpertConfig, PathOffTissueError, PlannedPath, plan_path

MOVES = ("none", "cross", "dwell")


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """Which candidates get a second look, and what it is. Units: m, s."""

    move: str = "cross"
    open_lr: float = 9.0  # 2 ln LR from which a candidate is "may be there" (chance ~1e-2 each)
    ambiguity_m: float = 0.004  # a found node this ambiguous is looked at again
    # a crossing pass reaches this far to each side of the estimate (3 cm: chosen on the
    # validation stream against 2 and 4, docs/results/2026-12-count-aware-refine.md)
    cross_half_m: float = 0.03
    dwell_s: float = 3.0
    max_moves: int = 3  # per round
    rounds: int = 1  # localise, look again, localise ...: at most this many times

    def __post_init__(self) -> None:
        if self.move not in MOVES:
            raise ValueError(f"move: one of {', '.join(MOVES)}, got {self.move!r}")
        if not (self.open_lr > 0 and self.ambiguity_m >= 0 and self.cross_half_m > 0
                and self.dwell_s > 0 and self.max_moves >= 0 and self.rounds >= 1):
            raise ValueError("open_lr, cross_half_m and dwell_s must be > 0, ambiguity_m and "
                             "max_moves >= 0, rounds >= 1")


def open_candidates(scan, probe, injection, region_xy, threshold: float,
                    cfg: RefineConfig) -> list[np.ndarray]:
    """Return the x-y [2] (world, m) of the candidates the counts leave open, strongest first.

    Localised at `cfg.open_lr` instead of `threshold` (the report's): those below `threshold`
    are undecided, those above it open when their ambiguity exceeds `cfg.ambiguity_m`.
    """
    from gammapilot.client.localise import LocaliseConfig, localise

    found, _ = localise(scan, probe, injection, LocaliseConfig(threshold=cfg.open_lr),
                        region_xy=region_xy)
    return [np.asarray(f.position[:2], float) for f in found
            if f.lr < threshold or f.ambiguity_m > cfg.ambiguity_m][: cfg.max_moves]


def _order_nearest_first(start: np.ndarray, targets: list[np.ndarray]) -> list[np.ndarray]:
    left, out, at = list(targets), [], start
    while left:
        k = min(range(len(left)), key=lambda i: float(np.linalg.norm(left[i] - at)))
        at = left.pop(k)
        out.append(at)
    return out


def extension(planned: PlannedPath, plane, surface, targets_xy: list[np.ndarray],
              cfg: RefineConfig, expert: ExpertConfig, heading_world: np.ndarray,
              raster_angle_deg: float = 0.0) -> PlannedPath | None:
    """Plan the refine moves over `targets_xy` from the end of `planned`; None when there are none.

    Returns the extension alone (its first tick one tick after the raster's last, its poses
    sign-continuous with the raster's). A move whose path leaves the tissue is tried at half
    its reach, then dropped.
    """
    if cfg.move == "none" or not targets_xy:
        return None
    end_uv = plane.to_uv(planned.surface_world[-1, :2])
    angle = math.radians(raster_angle_deg)
    across = np.array([-math.sin(angle), math.cos(angle)])  # the raster lines run along u
    dt = 1.0 / expert.control_rate_hz
    at, pieces, t0 = end_uv, [], planned.duration_s
    # a pass that leaves the tissue is tried at half its reach; a dwell has no reach
    reaches = (cfg.cross_half_m, cfg.cross_half_m / 2) if cfg.move == "cross" else (0.0,)
    for xy in _order_nearest_first(end_uv, [plane.to_uv(t) for t in targets_xy]):
        leg = None
        for reach in reaches:
            if cfg.move == "cross":
                a, b = xy - reach * across, xy + reach * across
                if np.linalg.norm(b - at) < np.linalg.norm(a - at):
                    a, b = b, a
                uv = np.stack([at, a, b])
            else:
                uv = np.stack([at, xy])
            try:
                leg = plan_path(uv, plane, surface, expert, heading_world=heading_world)
            except PathOffTissueError:
                continue
            break
        if leg is None or len(leg.time_s) < 2:
            continue
        keep = slice(1, None)  # its first pose is where the previous piece ended
        times = leg.time_s[keep]
        parts = [leg.pose_world[keep], leg.surface_world[keep], leg.normal_world[keep]]
        if cfg.move == "dwell":
            n = max(1, round(cfg.dwell_s * expert.control_rate_hz))
            times = np.concatenate([times, times[-1] + dt * np.arange(1, n + 1)])
            parts = [np.concatenate([p, np.repeat(p[-1:], n, axis=0)]) for p in parts]
        pieces.append((t0 + dt + times - times[0], *parts))
        t0 = float(pieces[-1][0][-1])
        at = plane.to_uv(parts[1][-1, :2])
    if not pieces:
        return None
    time_s, pose, surf, nrm = (np.concatenate([p[i] for p in pieces]) for i in range(4))
    quats = make_continuous(np.concatenate([planned.pose_world[-1:, 3:], pose[:, 3:]]))[1:]
    return PlannedPath(time_s, np.concatenate([pose[:, :3], quats], axis=1), surf, nrm)


def joined(planned: PlannedPath, ext: PlannedPath | None) -> PlannedPath:
    """Return the raster followed by its extension (the raster alone when there is none)."""
    if ext is None:
        return planned
    return PlannedPath(*(np.concatenate([getattr(planned, f.name), getattr(ext, f.name)])
                         for f in dataclasses.fields(PlannedPath)))


def planned_scan(planned: PlannedPath, counter, dt: float):
    """Return the scan (client.localise.Scan) of the probe following `planned`, counts drawn.

    `counter` a sim_harness.radiotracer.ProbeCounter (its stream goes on), dt the tick [s].
    """
    from gammapilot.client.gamma import probe_axis
    from gammapilot.client.localise import Scan

    poses = planned.pose_world
    return Scan(poses[:, :3], probe_axis(poses), planned.surface_world, counter.counts(poses), dt)


def concat_scans(a, b):
    """Return scan `a` followed by scan `b` (client.localise.Scan, the same tick dt)."""
    from gammapilot.client.localise import Scan

    return Scan(*(np.concatenate([getattr(a, k), getattr(b, k)])
                  for k in ("face", "axis", "surface", "counts")), a.dt)


def refine(planned: PlannedPath, scan, measure, plane, surface, probe, injection, region_xy,
           threshold: float, cfg: RefineConfig, expert: ExpertConfig, heading_world: np.ndarray,
           raster_angle_deg: float = 0.0) -> tuple[PlannedPath, object, list[int]]:
    """Look again where the counts leave a node open, up to `cfg.rounds` times.

    `scan` is what the probe measured along `planned`; `measure(path)` returns the scan of a
    planned extension (the probe following it, its counts drawn). Each round localises the
    whole scan so far (`open_candidates`), plans the moves over what is open (`extension`)
    and measures them; it stops when nothing is open or no move fits on the tissue.
    Returns the whole path, the whole scan and the moves made in each round.
    """
    moves: list[int] = []
    for _ in range(cfg.rounds if cfg.move != "none" else 0):
        targets = open_candidates(scan, probe, injection, region_xy, threshold, cfg)
        ext = extension(planned, plane, surface, targets, cfg, expert, heading_world,
                        raster_angle_deg)
        if ext is None:
            break
        planned, scan = joined(planned, ext), concat_scans(scan, measure(ext))
        moves.append(len(targets))
    return planned, scan, moves


def plan_refinement(world, episode, gen, counts_rng: np.random.Generator
                    ) -> tuple[PlannedPath | None, int]:
    """Plan an episode's refine moves after its raster: (the whole plan, moves) or (None, 0).

    The probe's counts along the planned raster are drawn from `counts_rng` (the episode's count
    stream, so the decision sees what the probe will count there), localised with the
    injection site known (as the metrics client does) and the moves planned over what is
    left open (`gen.refine`, one round: the plan is made before the arm moves).
    """
    from gammapilot.client.localise import LocaliseConfig
    from gammapilot.sim_harness.radiotracer import ProbeCounter

    cfg: RefineConfig = gen.refine
    src, planned = episode.sources, episode.planned
    if cfg.move == "none" or src is None:
        return None, 0
    rate = gen.expert.control_rate_hz
    scan = planned_scan(planned, ProbeCounter(world, src, gen.radiation.probe, rate, counts_rng),
                        1.0 / rate)
    region = np.asarray(episode.polygon.exterior.coords)
    targets = open_candidates(scan, gen.radiation.probe, injection_of(src), region,
                              LocaliseConfig().threshold, cfg)
    ext = extension(planned, episode.plane, world, targets, cfg, gen.expert,
                    expert_heading(world, episode.polygon), gen.coverage.angle_deg)
    return (None, 0) if ext is None else (joined(planned, ext), len(targets))


def expert_heading(world, polygon) -> np.ndarray:
    """Return the direction [3] the tip's x axis keeps: from the area's centre to the robot."""
    base = np.asarray(world.config.robot.base_position_m, float)
    c = np.asarray(polygon.centroid.coords[0])
    return np.array([*(base[:2] - c) / np.linalg.norm(base[:2] - c), 0.0])


def injection_of(sources) -> dict[str, np.ndarray] | None:
    """Return the injection site as `client.localise.localise` takes it (the surgeon knows it)."""
    from gammapilot.sim_harness.radiotracer import INJECTION

    inj = [i for i, k in enumerate(sources.kind) if k == INJECTION]
    if not inj:
        return None
    i = inj[0]
    return {"position": sources.position_world[i], "surface": sources.surface_world[i],
            "normal": sources.normal_world[i]}
