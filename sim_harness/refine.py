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

Move "gain" chooses instead of following one rule: every candidate at `open_lr`, every
crossing pass of `reaches_m` (and, where `gain_options` has them, the dwell, the same pass at
`near_standoff_m` and a pass along the raster's lines there), valued by the
expected information its ticks would give on the candidate (the Fisher information of the
localiser's model, client.localise.fisher_information, with a prior and a resolution floor)
per second of probe time; the best is taken while it gains `min_gain_nats` (a D-optimal
design, after the information-driven search of Ristic, Morelande and Gunatilaka, 2010).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gammapilot.contract.pose import make_continuous
from gammapilot.sim_harness.expert import ExpertConfig, PathOffTissueError, PlannedPath, plan_path

MOVES = ("none", "cross", "dwell", "gain")
# RefineConfig's settings of move "gain" alone (GeneratorConfig.to_json leaves them out else)
GAIN_KEYS = ("reaches_m", "min_gain_nats", "gain_options", "resolution_m", "near_standoff_m",
             "search_passes", "search_lr", "transit_speed_m_s", "tilt_deg", "decide_lr",
             "decide_ambiguity_m", "budget_x")
# the moves move "gain" weighs: a crossing pass at the scan's standoff, a dwell, a crossing
# pass nearer the tissue, a pass along the raster's lines nearer the tissue, a crossing pass
# there and back at the scan's standoff with the probe tilted to either side
GAIN_OPTIONS = ("cross", "dwell", "near", "along", "tilt")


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
    # move "gain": per candidate the option of most expected information per second (passes
    # of each reach: GAIN_OPTIONS), taken when it gains at least min_gain_nats. The crossing
    # pass nearer the tissue is what pays: on the validation stream two nodes 1-2 cm apart
    # 61 -> 80 % found; the scan's own standoff or a pass along the lines beside it found no
    # more (along: quicker, fewer found on single lines), the dwell none
    # (docs/results/2026-12-near-passes-and-search.md)
    reaches_m: tuple[float, ...] = (0.01, 0.02, 0.03)
    min_gain_nats: float = 0.5
    gain_options: tuple[str, ...] = ("near",)
    # the standoff of a "near" pass (across the raster) or a "along" one (along its lines)
    # over the estimate: half the scan's 3 cm, twice the counts' spatial resolution; the
    # probe goes down to it along the normal before the pass and back up after it, and
    # stays beyond the safety filter's 1 cm (sim_harness.safety.SafetyConfig.min_standoff_m)
    near_standoff_m: float = 0.015
    # the "tilt" option's tilt about the pass's direction, each way (within the safety
    # filter's reach of orientation: the probe turns at the expert's angular rate)
    tilt_deg: float = 30.0
    # move "gain": after the candidates' moves, where the scan so far would not see a node at
    # the detection limit (client.localise.DetectionRule: its least activity at its greatest
    # depth, under the target area), a pass along the raster's lines over those points at
    # near_standoff_m (a search: beside the injection site's tail one raster line cannot
    # tell a faint node from it). "Would not see": the expected 2 ln likelihood ratio of
    # such a node below search_lr, with the background's and the injection site's
    # amplitudes unknown too (the localiser fits them). At most search_passes of them.
    # (validation stream, one node per trial: 94.4 -> 100 % found, single lines 90.7 -> 100 %,
    # the median scan of two or more lines 13.8 -> 16.1 s)
    search_passes: int = 1
    search_lr: float = 25.0
    # move "gain": a search pass only where at least this share of the target area's points
    # is blind (0: wherever any is). A raster of two or more lines leaves strips at the
    # area's edge (3-20 % of it); one line leaves most of it. 0.25 on the validation stream:
    # wider areas' median scan 16.1 -> 13.8 s, 72 of the draw's 78 nodes against 73
    search_min_share: float = 0.0
    # the speed of the moves between passes (to a pass's start, down to and up from its
    # standoff; the passes themselves at pass_speeds_m_s's); 0, or slower than the pass: the
    # pass's. The safety filter's step clamp (5 mm a tick at 10 Hz) bounds it. 3 cm/s on
    # the validation stream: single nodes as often found in 10.8 s against 13.0 (one line),
    # the closed-loop draw's added time 122 -> 96 %, but 71 of its 78 nodes against 73: not
    # the default (docs/results/2026-12-near-passes-and-search.md)
    transit_speed_m_s: float = 0.0
    # move "gain": the speeds a pass (a candidate's, and the search's) is weighed at, each
    # option at each; 0: the expert's (ExpertConfig.speed_m_s). Nearer the tissue a pass
    # counts about four times as much, so a quicker one may tell as much per second. The
    # moves to and from a pass go at least as fast as it. 1-4 cm/s with the transit at 4 on
    # the validation stream: single nodes as often found in 9.0 s against 13.0 (one line),
    # but 69 of the closed-loop draw's 78 nodes against 73: two nodes 1-2 cm apart are told
    # apart less (docs/results/2026-12-quicker-second-looks.md)
    pass_speeds_m_s: tuple[float, ...] = (0.0,)
    # what is worth knowing of a node's position (information beyond it is not worth the
    # probe's time: its variance is added to the posterior's before the gain is taken)
    resolution_m: float = 0.001
    # move "gain": a candidate is decided, and given no move, when its 2 ln LR is at least
    # decide_lr and its ambiguity (client.localise.Found.ambiguity_m, on the localiser's 2 mm
    # grid) at most decide_ambiguity_m: a node clearly there, its place known; decide_lr 0:
    # none is, every candidate is weighed
    decide_lr: float = 0.0
    decide_ambiguity_m: float = 0.004
    # move "gain": the whole scan (raster and moves) takes at most budget_x times the
    # raster's duration: a move (or search pass) that would end later is not taken; 0: no
    # budget (the moves end when nothing is worth its time)
    budget_x: float = 0.0

    def __post_init__(self) -> None:
        if self.move not in MOVES:
            raise ValueError(f"move: one of {', '.join(MOVES)}, got {self.move!r}")
        if not (self.open_lr > 0 and self.ambiguity_m >= 0 and self.cross_half_m > 0
                and self.dwell_s > 0 and self.max_moves >= 0 and self.rounds >= 1
                and self.reaches_m and all(r > 0 for r in self.reaches_m)
                and self.min_gain_nats >= 0 and self.resolution_m > 0
                and self.search_passes >= 0 and self.search_lr > 0
                and 0 <= self.search_min_share < 1
                and self.transit_speed_m_s >= 0 and 0 < self.tilt_deg <= 45
                and self.pass_speeds_m_s and all(v >= 0 for v in self.pass_speeds_m_s)
                and self.decide_lr >= 0 and self.decide_ambiguity_m >= 0
                and (self.budget_x == 0 or self.budget_x >= 1)):
            raise ValueError("open_lr, cross_half_m, dwell_s, reaches_m, resolution_m, "
                             "search_lr must be > 0, ambiguity_m, max_moves, min_gain_nats, "
                             "decide_lr, decide_ambiguity_m, "
                             "search_passes and transit_speed_m_s >= 0, rounds >= 1, "
                             "0 <= search_min_share < 1, pass_speeds_m_s (at least one) >= 0, "
                             "0 < tilt_deg <= 45, budget_x 0 (none) or >= 1")
        if not self.gain_options or not set(self.gain_options) <= set(GAIN_OPTIONS):
            raise ValueError(f"gain_options: some of {', '.join(GAIN_OPTIONS)}, got "
                             f"{self.gain_options!r}")
        from gammapilot.sim_harness.safety import SafetyConfig

        floor = SafetyConfig().min_standoff_m
        if not floor <= self.near_standoff_m:
            raise ValueError(f"near_standoff_m: at least the safety filter's {floor:g} m, got "
                             f"{self.near_standoff_m!r}")


# The hand-off's own settings over the refine moves' (RolloutConfig.handoff; `--handoff-set`
# changes them): a candidate from 2 ln LR 4 gets a look. The learned raster's counts show
# fewer candidates at 9 than the planned raster's do (the count-aware expert's threshold): on
# 150 validation-stream episodes the hand-off found 53 of 58 detectable nodes at 9, the
# expert 57 (docs/results/2026-12-learned-raster-handoff.md)
HANDOFF_SETTINGS: tuple[tuple[str, object], ...] = (("open_lr", 4.0),)


def with_settings(cfg: RefineConfig, items, flag: str = "--refine-set") -> RefineConfig:
    """Return `cfg` with each (field, value) of `items` set (`--refine-set KEY=VALUE`).

    Values as common.settings.parse_set gives them (JSON: numbers, lists for the tuples,
    strings). An unknown field, `move` (the --refine flag's), a value of another kind or
    settings RefineConfig refuses are a ValueError naming `flag` and the field.
    """
    from gammapilot.common.settings import same_kind

    fields = {f.name for f in dataclasses.fields(RefineConfig)} - {"move"}
    changes = {}
    for key, value in items:
        if key == "move":
            raise ValueError(f"{flag} move: the move is --refine's")
        if key not in fields:
            raise ValueError(f"{flag} {key}: no such refine setting; one of "
                             f"{', '.join(sorted(fields))}")
        old = getattr(cfg, key)
        new = same_kind(f"{flag} {key}", old, value)
        if isinstance(old, tuple):  # each element of the kind of the default's
            new = tuple(same_kind(f"{flag} {key}[{i}]", old[0], v) for i, v in enumerate(new))
        changes[key] = new
    try:
        return dataclasses.replace(cfg, **changes)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{flag}: {e}") from None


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


def _then(first: PlannedPath, second: PlannedPath) -> PlannedPath:
    """Return `first` followed by `second` (which starts where `first` ends) in time."""
    t = np.concatenate([first.time_s, first.time_s[-1] + second.time_s[1:]])
    pose = np.concatenate([first.pose_world, second.pose_world[1:]])
    pose[:, 3:] = make_continuous(pose[:, 3:])
    return PlannedPath(t, pose, np.concatenate([first.surface_world, second.surface_world[1:]]),
                       np.concatenate([first.normal_world, second.normal_world[1:]]))


def _tilted_poses(points: np.ndarray, normals: np.ndarray, tangents: np.ndarray,
                  angles: np.ndarray, standoff_m: float, heading_world) -> np.ndarray:
    """Return the poses [K, 7] pointing at surface points [K, 3] from `standoff_m`.

    Along their normals turned by `angles` [K] (rad) about the tangents [K, 3] (Rodrigues; the
    tangent made perpendicular to the normal).
    """
    from gammapilot.sim_harness.surface import tip_pose_over_surface

    t = tangents - np.sum(tangents * normals, axis=1, keepdims=True) * normals
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    a = np.asarray(angles, float)[:, None]
    turned = np.cos(a) * normals + np.sin(a) * np.cross(t, normals)
    return tip_pose_over_surface(points, turned, standoff_m, x_hint=heading_world)


def _tilted(uv: np.ndarray, plane, surface, cfg: ExpertConfig, fast: ExpertConfig,
            heading_world, tilt_deg: float) -> PlannedPath:
    """Plan the "tilt" move over uv = (at, a, b) [3, 2].

    To a (at `fast`'s speed), the probe turned `tilt_deg` about the pass's direction, a to b,
    turned to the other side, b to a, upright again; the passes at cfg's speed, the turns about
    the surface point pointed at, at cfg's angular rate. Ticks dt apart, the first at `at`.
    """
    dt = 1.0 / cfg.control_rate_hz
    tilt = math.radians(tilt_deg)
    step = cfg.max_angular_rate_rad_s * dt

    def ramp(a0: float, a1: float) -> np.ndarray:
        n = max(1, math.ceil(abs(a1 - a0) / step))
        return a0 + (a1 - a0) * np.arange(1, n + 1) / n

    def plan(path_uv, c):
        return plan_path(path_uv, plane, surface, c, heading_world=heading_world)

    def tilted(path: PlannedPath, ticks, angles) -> tuple:
        """Return the ticks of `path` (points, normals, tangents along it), their angles."""
        tangents = np.gradient(path.surface_world, axis=0)
        k = np.atleast_1d(np.arange(len(path.time_s))[ticks])
        return path.surface_world[k], path.normal_world[k], tangents[k], np.broadcast_to(
            angles, k.shape)

    def turn(path: PlannedPath, k: int, angles: np.ndarray) -> tuple:
        """Turn through `angles` at tick k of `path`, about the point it points at."""
        return tilted(path, np.full(len(angles), k), angles)

    out, back = plan(uv[1:], cfg), plan(uv[[2, 1]], cfg)
    # upright at a, turned one way, a to b, turned to the other side (+tilt about the way
    # back's own direction), b to a, upright again
    pieces = [turn(out, 0, ramp(0.0, tilt)), tilted(out, slice(1, None), tilt),
              turn(out, -1, ramp(tilt, -tilt)), tilted(back, slice(1, None), tilt),
              turn(back, -1, ramp(tilt, 0.0))]
    pts, nrm, tan, ang = (np.concatenate([q[i] for q in pieces]) for i in range(4))
    pose = _tilted_poses(pts, nrm, tan, ang, cfg.standoff_m, heading_world)
    # before them: the transit to a (its first tick at `at`), or a itself upright
    start = plan(uv[:2], fast) if np.linalg.norm(uv[1] - uv[0]) >= 1e-6 else PlannedPath(
        out.time_s[:1], out.pose_world[:1], out.surface_world[:1], out.normal_world[:1])
    pose = np.concatenate([start.pose_world, pose])
    pts = np.concatenate([start.surface_world, pts])
    nrm = np.concatenate([start.normal_world, nrm])
    pose[:, 3:] = make_continuous(pose[:, 3:])
    return PlannedPath(dt * np.arange(len(pose)), pose, pts, nrm)


def _leg(at: np.ndarray, xy: np.ndarray, kind: str, reach: float, plane, surface,
         expert: ExpertConfig, heading_world: np.ndarray, across: np.ndarray,
         from_standoff_m: float | None = None, near_standoff_m: float | None = None,
         transit_speed_m_s: float = 0.0, tilt_deg: float = 30.0, pass_speed_m_s: float = 0.0):
    """Plan one move from `at` (uv) over the estimate `xy` (uv); None where it leaves the tissue.

    Returns (time_s, pose, surface, normal) of its ticks after `at`'s, time_s in the leg's own
    clock (which starts at `at`). Kind "cross": to the nearer end of a line `reach` to each
    side of `xy` along `across`, then along it to the other end; "near": the same at
    `near_standoff_m`; "along": that, the line along the raster's lines (perpendicular to
    `across`); "dwell": to `xy`, then `reach` seconds of ticks there; "tilt": the crossing
    pass there and back, the probe tilted `tilt_deg` about the pass's direction one way, then
    the other, turning at the expert's angular rate about the surface point it points at.
    Where the probe is at another standoff (`from_standoff_m`, the previous leg's; None: the
    expert's), the leg begins with the move to its own along the normal at `at`. That move
    and the transit to the pass's start (or the dwell's point) at `transit_speed_m_s` (0: the
    pass's speed, if faster); the pass itself at `pass_speed_m_s` (0: the expert's).
    """
    standoff = near_standoff_m if kind in ("near", "along") else expert.standoff_m
    if kind != "dwell":
        d = np.array([across[1], -across[0]]) if kind == "along" else across
        a, b = xy - reach * d, xy + reach * d
        if np.linalg.norm(b - at) < np.linalg.norm(a - at):
            a, b = b, a
        uv = np.stack([at, a, b])
    else:
        uv = np.stack([at, xy])
    cfg = expert if standoff == expert.standoff_m else dataclasses.replace(expert,
                                                                          standoff_m=standoff)
    if pass_speed_m_s:
        cfg = dataclasses.replace(cfg, speed_m_s=pass_speed_m_s)
    fast = cfg if transit_speed_m_s <= cfg.speed_m_s else dataclasses.replace(
        cfg, speed_m_s=transit_speed_m_s)
    try:
        if kind == "tilt":
            leg = _tilted(uv, plane, surface, cfg, fast, heading_world, tilt_deg)
        elif fast is cfg or kind == "dwell" or np.linalg.norm(uv[1] - uv[0]) < 1e-6:
            leg = plan_path(uv, plane, surface, fast if kind == "dwell" else cfg,
                            heading_world=heading_world)
        else:  # to the pass's start at the transit speed, the pass at the expert's
            leg = _then(plan_path(uv[:2], plane, surface, fast, heading_world=heading_world),
                        plan_path(uv[1:], plane, surface, cfg, heading_world=heading_world))
    except PathOffTissueError:
        return None
    if len(leg.time_s) < 2:
        return None
    keep = slice(1, None)  # its first pose is where the previous piece ended
    times = leg.time_s[keep]
    parts = [leg.pose_world[keep], leg.surface_world[keep], leg.normal_world[keep]]
    dt = 1.0 / expert.control_rate_hz
    start = expert.standoff_m if from_standoff_m is None else from_standoff_m
    if not math.isclose(start, standoff, abs_tol=1e-6):
        # to the leg's standoff along the normal at `at`, at the transit speed, its first
        # pose's orientation kept (both standoffs lie on the same normal)
        n = max(1, math.ceil(abs(standoff - start) / (fast.speed_m_s * dt)))
        s_k = start + (standoff - start) * np.arange(1, n + 1) / n
        p0, n0 = leg.surface_world[0], leg.normal_world[0]
        pose = np.column_stack([p0 + s_k[:, None] * n0, np.repeat(leg.pose_world[:1, 3:], n, 0)])
        times = np.concatenate([dt * np.arange(1, n + 1), times + n * dt])
        parts = [np.concatenate([pose, parts[0]]),
                 np.concatenate([np.repeat(p0[None], n, 0), parts[1]]),
                 np.concatenate([np.repeat(n0[None], n, 0), parts[2]])]
    if kind == "dwell":
        n = max(1, round(reach * expert.control_rate_hz))
        times = np.concatenate([times, times[-1] + dt * np.arange(1, n + 1)])
        parts = [np.concatenate([q, np.repeat(q[-1:], n, axis=0)]) for q in parts]
    return (times, *parts)


def _across(raster_angle_deg: float) -> np.ndarray:
    """Return the uv direction across the raster's lines (they run along u, turned by the angle)."""
    angle = math.radians(raster_angle_deg)
    return np.array([-math.sin(angle), math.cos(angle)])


def _assemble(planned: PlannedPath, legs: list, dt: float) -> PlannedPath | None:
    """Join the legs (each in its own clock) after `planned` in time: the extension alone."""
    if not legs:
        return None
    t0, pieces = planned.duration_s, []
    for times, *parts in legs:
        pieces.append((t0 + dt + times - times[0], *parts))
        t0 = float(pieces[-1][0][-1])
    time_s, pose, surf, nrm = (np.concatenate([p[i] for p in pieces]) for i in range(4))
    quats = make_continuous(np.concatenate([planned.pose_world[-1:, 3:], pose[:, 3:]]))[1:]
    return PlannedPath(time_s, np.concatenate([pose[:, :3], quats], axis=1), surf, nrm)


def extension(planned: PlannedPath, plane, surface, targets_xy: list[np.ndarray],
              cfg: RefineConfig, expert: ExpertConfig, heading_world: np.ndarray,
              raster_angle_deg: float = 0.0) -> PlannedPath | None:
    """Plan the refine moves over `targets_xy` from the end of `planned`; None when there are none.

    Returns the extension alone (its first tick one tick after the raster's last, its poses
    sign-continuous with the raster's). A move whose path leaves the tissue is tried at half
    its reach, then dropped.
    """
    if cfg.move in ("none", "gain") or not targets_xy:
        return None
    at = plane.to_uv(planned.surface_world[-1, :2])
    across = _across(raster_angle_deg)
    # a pass that leaves the tissue is tried at half its reach; a dwell has no reach
    reaches = (cfg.cross_half_m, cfg.cross_half_m / 2) if cfg.move == "cross" else (cfg.dwell_s,)
    legs = []
    for xy in _order_nearest_first(at, [plane.to_uv(t) for t in targets_xy]):
        for reach in reaches:
            leg = _leg(at, xy, cfg.move, reach, plane, surface, expert, heading_world, across)
            if leg is not None:
                legs.append(leg)
                at = plane.to_uv(leg[2][-1, :2])
                break
    return _assemble(planned, legs, 1.0 / expert.control_rate_hz)


# What is known of a node before it is measured, as information on the parameters
# fisher_information gives per node (log activity, x, y, z [mm]): the standard deviations of
# SourceConfig's draws (log-uniform 0.2-4 MBq: 0.86; the depth uniform over 0.5-3 cm: 7.2 mm)
# and, in x-y, of a uniform spread over the localiser's 2 cm ambiguity reach (11.5 mm). It
# keeps a direction one raster line leaves open finite, so a second look's gain is too.
PRIOR_SD = (0.86, 11.5, 11.5, 7.2)
# What is worth knowing of a node's activity: to 10 % (its position's: RefineConfig).
ACTIVITY_RESOLUTION = 0.1


def _node_block(info: np.ndarray, k: int, n_nodes: int) -> np.ndarray:
    """Return the information [4, 4] on node k's parameters, every other one unknown (Schur)."""
    i = len(info) - 4 * n_nodes + 4 * k
    own = np.arange(i, i + 4)
    rest = np.setdiff1d(np.arange(len(info)), own)
    b = info[np.ix_(own, rest)]
    return info[np.ix_(own, own)] - b @ np.linalg.pinv(info[np.ix_(rest, rest)]) @ b.T


def _gain_nats(before: np.ndarray, after: np.ndarray, resolution_m: float) -> float:
    """Return the expected useful information gain [nats] on a node from `before` to `after`.

    Its information blocks, each with the prior's added (PRIOR_SD), inverted, and the
    resolution's variance added (ACTIVITY_RESOLUTION, `resolution_m` in position): half the
    log-volume ratio of the two (Gaussian) posteriors so floored.
    """
    prior = np.diag(1.0 / np.square(PRIOR_SD))
    floor = np.diag(np.square([ACTIVITY_RESOLUTION] + [1000 * resolution_m] * 3))
    vol = [np.linalg.slogdet(np.linalg.inv(b + prior) + floor)[1] for b in (before, after)]
    return 0.5 * float(vol[0] - vol[1])


def _probe_scan(pose: np.ndarray, surface_pts: np.ndarray, dt: float):
    """Return the scan (no counts) of a planned stretch: the ticks whose information it holds."""
    from gammapilot.client.gamma import probe_axis
    from gammapilot.client.localise import Scan

    return Scan(pose[:, :3], probe_axis(pose), surface_pts, np.zeros(len(pose)), dt)


def gain_extension(planned: PlannedPath, scan, plane, surface, probe, injection, region_xy,
                   cfg: RefineConfig, expert: ExpertConfig, heading_world: np.ndarray,
                   raster_angle_deg: float = 0.0) -> tuple[PlannedPath | None, int]:
    """Plan the moves of most expected information per second after `planned` (move "gain").

    The candidates: every node the counts so far show at `cfg.open_lr` (client.localise),
    at their fitted positions and amplitudes. The options per candidate (`cfg.gain_options`):
    a crossing pass of each reach of `cfg.reaches_m` at least as wide as the candidate's
    ambiguity, across the raster through its estimate, a dwell over it (`cfg.dwell_s`), the
    crossing pass nearer the tissue ("near") and one along the raster's lines there
    ("along", both at `cfg.near_standoff_m`: the probe goes down to it along the normal
    before, and back up for a move at the scan's standoff after), each with its transit from
    where the probe is. An option's value: the expected useful
    information gain on the candidate's parameters (log activity, position; every other
    amplitude and node unknown too) from the Fisher information of its ticks under the fitted
    model, with the prior (PRIOR_SD) and floored at `cfg.resolution_m` (`_gain_nats`),
    averaged over where the candidate may be (its fitted position and, when ambiguous, as far
    to either side across the raster); its cost: its duration. Greedily, the option of most
    gain per second over all candidates is taken (when it gains at least
    `cfg.min_gain_nats`), its information added, and so on while any is worth it, each
    candidate looked at once, at most `cfg.max_moves`, and each move (and search pass) only
    while it ends within the time budget (`cfg.budget_x`); a decided candidate
    (`cfg.decide_lr`, `cfg.decide_ambiguity_m`) is not looked at, its counts still in the
    model. Returns the extension (or None) and the moves.
    """
    from gammapilot.client.localise import (
        LocaliseConfig,
        below_surface,
        fisher_information,
        localise,
    )

    found, fit = localise(scan, probe, injection, LocaliseConfig(threshold=cfg.open_lr),
                          region_xy=region_xy)
    amps = [fit["background_cps"]] + ([fit["injection_mbq"]] if injection is not None else [])
    if not found:
        if not cfg.search_passes:
            return None, 0
        legs = _search_legs(scan, [], plane.to_uv(planned.surface_world[-1, :2]),
                            expert.standoff_m, plane, surface, probe, injection, amps,
                            region_xy, cfg, expert, heading_world, _across(raster_angle_deg),
                            _budget_s(planned, cfg, expert))
        return _assemble(planned, legs, 1.0 / expert.control_rate_hz), len(legs)
    nodes = np.stack([f.mle for f in found])
    act = np.array([max(f.activity_mbq, 1e-3) for f in found])

    def information(sc, at_nodes) -> np.ndarray:
        return fisher_information(sc, probe, at_nodes, act, _fixed_templates(sc, probe, injection),
                                  np.array(amps))

    across = _across(raster_angle_deg)
    # where each candidate may be: its fitted position and, where the counts leave it
    # ambiguous, as far to either side across the raster (the ridge one line leaves), at its
    # depth; a move's gain is the mean over these (the posterior's spread, coarsely)
    hyps = []
    for k, f in enumerate(found):
        depth = float(np.linalg.norm(below_surface(scan, f.mle[None, :2], np.zeros(1))[0]
                                     - f.mle))
        uv = plane.to_uv(f.mle[:2])
        sides = [uv + s * f.ambiguity_m * across for s in (-1, 1)] if f.ambiguity_m > 0.002 \
            else []
        pts = [f.mle] + [below_surface(scan, plane.to_world_xy(q[None]), np.array([depth]))[0]
                         for q in sides]
        hyps.append([np.vstack([nodes[:k], p[None], nodes[k + 1:]]) for p in pts])
    dt = 1.0 / expert.control_rate_hz
    bases = [[information(scan, h) for h in hk] for hk in hyps]
    at = plane.to_uv(planned.surface_world[-1, :2])
    options = [(kind, r, v) for kind in ("cross", "near", "along", "tilt")
               if kind in cfg.gain_options for r in cfg.reaches_m for v in cfg.pass_speeds_m_s] \
        + ([("dwell", cfg.dwell_s, 0.0)] if "dwell" in cfg.gain_options else [])
    left = [k for k, f in enumerate(found)
            if not (cfg.decide_lr and f.lr >= cfg.decide_lr
                    and f.ambiguity_m <= cfg.decide_ambiguity_m)]
    legs, standoff, budget_s = [], expert.standoff_m, _budget_s(planned, cfg, expert)
    while left and len(legs) < cfg.max_moves:
        best = None  # (gain per second, candidate, leg)
        for k in left:
            xy = plane.to_uv(found[k].position[:2])  # the estimate reported: the map's mean
            # a pass shorter than where the node may be leaves part of it unseen (the
            # localiser searches within LocaliseConfig.margin_m of the scanned surface)
            wide = [r for r in cfg.reaches_m if r >= found[k].ambiguity_m] or [max(cfg.reaches_m)]
            for kind, reach, speed in [o for o in options if o[0] == "dwell" or o[1] in wide]:
                leg = _leg(at, xy, kind, reach, plane, surface, expert, heading_world, across,
                           standoff, cfg.near_standoff_m, cfg.transit_speed_m_s,
                           cfg.tilt_deg, speed)
                if leg is None or len(leg[0]) * dt > budget_s:
                    continue
                sc = _probe_scan(leg[1], leg[2], dt)
                gain = float(np.mean([
                    _gain_nats(_node_block(b, k, len(found)),
                               _node_block(b + information(sc, h), k, len(found)),
                               cfg.resolution_m)
                    for h, b in zip(hyps[k], bases[k], strict=True)]))
                rate = gain / float(leg[0][-1])  # its clock starts where the probe is
                if gain >= cfg.min_gain_nats and (best is None or rate > best[0]):
                    best = (rate, k, leg, kind)
        if best is None:
            break
        _, k, leg, kind = best
        standoff = cfg.near_standoff_m if kind in ("near", "along") else expert.standoff_m
        legs.append(leg)
        budget_s -= len(leg[0]) * dt
        sc = _probe_scan(leg[1], leg[2], dt)
        bases = [[b + information(sc, h) for h, b in zip(hk, bk, strict=True)]
                 for hk, bk in zip(hyps, bases, strict=True)]
        at = plane.to_uv(leg[2][-1, :2])
        left.remove(k)
    if cfg.search_passes:
        legs += _search_legs(scan, [_probe_scan(q[1], q[2], dt) for q in legs], at, standoff,
                             plane, surface, probe, injection, amps, region_xy, cfg, expert,
                             heading_world, across, budget_s)
    return _assemble(planned, legs, dt), len(legs)


def _budget_s(planned: PlannedPath, cfg: RefineConfig, expert: ExpertConfig) -> float:
    """Return the seconds the moves may take after `planned` (RefineConfig.budget_x; inf: none)."""
    if not cfg.budget_x:
        return math.inf
    return (cfg.budget_x - 1.0) * len(planned.time_s) / expert.control_rate_hz


def _fixed_templates(sc, probe, injection) -> np.ndarray:
    """Return the background's and (where known) the injection site's templates [J, T].

    Of scan sc: the localiser's model without its nodes.
    """
    from gammapilot.client.localise import injection_template

    fixed = [np.full(len(sc.counts), sc.dt)]
    if injection is not None:
        fixed.append(injection_template(sc, probe, injection))
    return np.stack(fixed)


def _amplitude_information(sc, probe, injection, amps, pts: np.ndarray, activity_mbq: float):
    """Return the Fisher information of scan sc's ticks on the amplitudes.

    Of the background and injection site (J = 1 or 2) and, one at a time, of a node at each
    of pts [M, 3]: (I_fixed [J, J], I_cross [M, J], I_node [M]), the node's in units of
    `activity_mbq`, at the mean counts of the fitted background and injection site (`amps`)
    alone: a node near the detection limit barely changes them. Information adds over scans.
    """
    from gammapilot.client.localise import templates

    fixed = _fixed_templates(sc, probe, injection)
    lam0 = np.maximum(np.array(amps) @ fixed, 1e-12)
    f = activity_mbq * templates(sc, probe, pts)
    return (fixed / lam0) @ fixed.T, (f / lam0) @ fixed.T, ((f * f) / lam0).sum(-1)


def _expected_lr(info) -> np.ndarray:
    """Return the expected 2 ln LR [M] of the nodes of `_amplitude_information`.

    Its information summed over scans: the node's information with the background's and the
    injection site's amplitudes unknown too (Schur complement), a node's amplitude of 1 in its
    units squared.
    """
    fixed, cross, node = info
    return node - np.einsum("mj,jk,mk->m", cross, np.linalg.pinv(fixed), cross)


def _search_legs(scan, taken, at, standoff, plane, surface, probe, injection, amps, region_xy,
                 cfg: RefineConfig, expert: ExpertConfig, heading_world, across,
                 budget_s: float = math.inf) -> list:
    """Plan the search passes of move "gain" (RefineConfig.search_passes) from `at` (uv).

    The points under the target area at the detection limit's depth whose expected 2 ln LR
    from the scan (and the moves `taken`; `_expected_lr`) stays below cfg.search_lr: a pass
    along the raster's lines at cfg.near_standoff_m through their middle, reaching over
    them (or half as far, where that leaves the tissue or takes more than `budget_s`
    seconds), then the points it leaves blind, and so on while the passes fit in `budget_s`.
    Each pass at the speed of cfg.pass_speeds_m_s that lets the most of those points be seen
    per second; none where fewer than cfg.search_min_share of the points are blind.
    """
    from gammapilot.client.localise import DetectionRule, LocaliseConfig, _candidates, _region

    rule = DetectionRule()
    depth = rule.max_depth_m
    pts = _candidates(scan, LocaliseConfig(depths_m=(depth,)),
                      _region(region_xy, LocaliseConfig()))
    if not len(pts):
        return []
    def information(sc):
        return _amplitude_information(sc, probe, injection, amps, pts, rule.min_activity_mbq)

    info = information(scan)
    for sc in taken:
        info = tuple(a + b for a, b in zip(info, information(sc), strict=True))
    along = np.array([across[1], -across[0]])
    dt = 1.0 / expert.control_rate_hz
    legs = []
    while len(legs) < cfg.search_passes:
        blind = _expected_lr(info) < cfg.search_lr
        if not blind.any() or (not legs and blind.mean() < cfg.search_min_share):
            break
        uv = plane.to_uv(pts[blind, :2])
        s = uv @ along
        centre = uv.mean(0) - (s.mean() - 0.5 * (s.min() + s.max())) * along
        reach = max(0.5 * float(np.ptp(s)), min(cfg.reaches_m))
        best = None  # (points it lets see per second, leg, the information after it)
        for speed in cfg.pass_speeds_m_s:
            leg = None
            for r in (reach, reach / 2):
                leg = _leg(at, centre, "along", r, plane, surface, expert, heading_world,
                           across, standoff, cfg.near_standoff_m, cfg.transit_speed_m_s,
                           pass_speed_m_s=speed)
                if leg is not None and len(leg[0]) * dt > budget_s:
                    leg = None
                if leg is not None:
                    break
            if leg is None:
                continue
            after = tuple(a + b for a, b in zip(
                info, information(_probe_scan(leg[1], leg[2], dt)), strict=True))
            rate = float((blind & (_expected_lr(after) >= cfg.search_lr)).sum()) / float(
                leg[0][-1])
            if best is None or rate > best[0]:
                best = (rate, leg, after)
        if best is None:
            break
        _, leg, info = best
        legs.append(leg)
        budget_s -= len(leg[0]) * dt
        at, standoff = plane.to_uv(leg[2][-1, :2]), cfg.near_standoff_m
    return legs


def plan_moves(planned: PlannedPath, scan, plane, surface, probe, injection, region_xy,
               threshold: float, cfg: RefineConfig, expert: ExpertConfig,
               heading_world: np.ndarray, raster_angle_deg: float = 0.0
               ) -> tuple[PlannedPath | None, int]:
    """Plan one round of refine moves after `planned`: (the extension or None, the moves).

    From `scan`, what the probe measured along `planned`. By rule (`cross`, `dwell`: every open
    candidate) or by expected information gain (`gain`).
    """
    if cfg.move == "gain":
        return gain_extension(planned, scan, plane, surface, probe, injection, region_xy, cfg,
                              expert, heading_world, raster_angle_deg)
    if cfg.move == "none":
        return None, 0
    targets = open_candidates(scan, probe, injection, region_xy, threshold, cfg)
    ext = extension(planned, plane, surface, targets, cfg, expert, heading_world,
                    raster_angle_deg)
    return ext, len(targets)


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
    return executed_scan(planned, counter.counts(planned.pose_world), dt)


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
        ext, n = plan_moves(planned, scan, plane, surface, probe, injection, region_xy,
                            threshold, cfg, expert, heading_world, raster_angle_deg)
        if ext is None:
            break
        planned, scan = joined(planned, ext), concat_scans(scan, measure(ext))
        moves.append(n)
    return planned, scan, moves


def plan_refinement(world, episode, gen, counts_rng: np.random.Generator
                    ) -> tuple[PlannedPath | None, int]:
    """Plan an episode's refine moves after its raster: (the whole plan, moves) or (None, 0).

    The probe's counts along the planned raster are drawn from `counts_rng` (the episode's count
    stream, so the decision sees what the probe will count there), localised with the
    injection site known (as the metrics client does) and the moves planned over what is
    left open (`gen.refine`, one round: the plan is made before the arm moves).
    """
    from gammapilot.sim_harness.radiotracer import ProbeCounter

    cfg: RefineConfig = gen.refine
    src, planned = episode.sources, episode.planned
    if cfg.move == "none" or src is None:
        return None, 0
    rate = gen.expert.control_rate_hz
    scan = planned_scan(planned, ProbeCounter(world, src, gen.radiation.probe, rate, counts_rng),
                        1.0 / rate)
    ext, moves = moves_after(planned, scan, world, episode, gen)
    return (None, 0) if ext is None else (joined(planned, ext), moves)


def moves_after(path: PlannedPath, scan, world, episode, gen) -> tuple[PlannedPath | None, int]:
    """Plan the refine moves (`gen.refine`, one round) after `path`, from what `scan` counted.

    `path` is where the probe went (the planned raster, or a learned policy's executed ticks:
    the moves start at its last surface point), `scan` its counts; the injection site known,
    as the metrics client has it. Returns the extension alone (or None) and the moves.
    """
    from gammapilot.client.localise import LocaliseConfig

    region = np.asarray(episode.polygon.exterior.coords)
    return plan_moves(path, scan, episode.plane, world, gen.radiation.probe,
                      injection_of(episode.sources), region, LocaliseConfig().threshold,
                      gen.refine, gen.expert, expert_heading(world, episode.polygon),
                      gen.coverage.angle_deg)


def handoff_settings(cfg: RefineConfig, items=()) -> RefineConfig:
    """Return the settings a hand-off plans with: `cfg`, HANDOFF_SETTINGS, then `items`.

    `items` (field, value) pairs (`--handoff-set`); bad ones are a ValueError naming the flag.
    """
    return with_settings(cfg, HANDOFF_SETTINGS + tuple(items), "--handoff-set")


def executed_path(tips: np.ndarray, surfaces: np.ndarray, normals: np.ndarray, dt: float
                  ) -> PlannedPath:
    """Return the ticks a probe went through as a PlannedPath (what `moves_after` plans after).

    tips [T, 7] the tip poses (world), surfaces and normals [T, 3] where the probe axis met the
    tissue at each; tick k at k * dt.
    """
    pose = np.array(tips, np.float64)
    pose[:, 3:] = make_continuous(pose[:, 3:])
    return PlannedPath(np.arange(len(pose)) * dt, pose, np.asarray(surfaces, np.float64),
                       np.asarray(normals, np.float64))


def executed_scan(path: PlannedPath, counts: np.ndarray, dt: float):
    """Return the scan (client.localise.Scan) of an executed path and its counts per tick."""
    from gammapilot.client.gamma import probe_axis
    from gammapilot.client.localise import Scan

    poses = path.pose_world
    return Scan(poses[:, :3], probe_axis(poses), path.surface_world, np.asarray(counts), dt)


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


def episode_posterior(gen, world, ep, grid_step_m: float | None = None):
    """Return the episode's client.posterior.NodePosterior over its target area.

    Of a sim_harness.collect.GeneratorConfig `gen` (its radiation's sources and probe), the
    world and the episode (its polygon and sources).

    Its grid (PosteriorConfig's step, or `grid_step_m`) projected onto the tissue (the points
    off it left out), the node's depths and
    activities, the background's and the injection site's values spanning the ranges the
    episodes draw (gen.radiation.sources), the injection site known (as the localiser has it).
    """
    from gammapilot.client.posterior import NodePosterior, PosteriorConfig, grid_xy

    src = gen.radiation.sources
    probe = gen.radiation.probe
    base = PosteriorConfig() if grid_step_m is None else PosteriorConfig(grid_step_m=grid_step_m)
    cfg = dataclasses.replace(
        base,
        depths_m=tuple(float(d) for d in np.linspace(*src.depth_m, len(base.depths_m))),
        activities_mbq=tuple(float(a) for a in np.geomspace(*src.node_activity_mbq,
                                                            len(base.activities_mbq))),
        background_cps=tuple(probe.background_cps(c) for c in
                             np.linspace(*src.background_mbq_per_m3, len(base.background_cps))),
        injection_mbq=tuple(float(a) for a in np.linspace(*src.injection_activity_mbq,
                                                          len(base.injection_mbq))))
    xy = grid_xy(np.asarray(ep.polygon.exterior.coords), cfg.grid_step_m)
    pts, nrm, hit = world.project_down(xy)
    if not hit.any():
        raise ValueError("posterior: the target area's grid misses the tissue")
    return NodePosterior(pts[hit], nrm[hit], probe, cfg, injection_of(ep.sources))
