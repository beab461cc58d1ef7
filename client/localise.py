"""Hot-spot localisation from one episode's counts and probe poses.

A maximum-likelihood fit of the probe's response model (client/gamma.py) to the Poisson
counts, one node at a time, each kept when the likelihood-ratio test against the model without
it says so; then the found nodes are matched to the true ones. numpy, scipy's Nelder-Mead and
two fits compiled by numba; the metrics client calls it.

The fitted model: rate_t = b + a_inj f_inj(t) + sum_k a_k f(x_k, t); b the background [cps],
a the activities [MBq], f the response per MBq. The injection site's position is known (it is
where the surgeon injected), its activity is fitted like the rest. The tissue a line crosses is
estimated from the scan itself: below the surface point the probe axis hit nearest (in x-y) to
the source, a plane normal to that tick's probe axis.

What is known before the scan constrains the fit: a node lies 0.5-3 cm below the surface and,
where the episode names its target area, under it. Each candidate is scored with every
amplitude fitted again, and each found node reports its ambiguity: how far away (x-y) a
position about as likely lies (one raster line leaves how far to the side, against the depth,
open).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from gammapilot.client.gamma import ProbeModel, probe_axis


@dataclasses.dataclass(frozen=True)
class LocaliseConfig:
    """Settings of the localisation: the candidates searched, the threshold, the node limits.

    grid_step_m / margin_m / depths_m: the candidate positions searched (x-y grid over the
    scanned surface and this far beyond it; depths below it). threshold: 2 ln(likelihood
    ratio) a node must add to be found (25: chance only ~1e-6 per candidate, and the scan has
    some hundreds of them). max_nodes: at most this many are sought. min_separation_m: a new
    node this close to a found one is the same node (model mismatch of a strong source).
    """

    grid_step_m: float = 0.004
    margin_m: float = 0.01
    depths_m: tuple[float, ...] = (0.005, 0.01, 0.015, 0.02, 0.025, 0.03)
    threshold: float = 25.0
    max_nodes: int = 4
    min_separation_m: float = 0.012
    # min_separation_m measured in x-y only: a node found under or over another one, at
    # another depth, is that node (the residual a strong node leaves near the probe), not a
    # second one (False: in 3-D, as before)
    separation_xy: bool = False
    em_iterations: int = 80
    # What is known of where a node can be: 0.5-3 cm below the surface along the inward
    # normal (the anatomy's range, sim_harness SourceConfig.depth_m), and, where the episode
    # names its target area, under it (region_margin_m beyond its edge, for the difference
    # between the tissue and the plane the scan sees).
    depth_range_m: tuple[float, float] = (0.005, 0.03)
    region_margin_m: float = 0.002
    # Nelder-Mead starts: the best grid candidates at least min_separation_m apart.
    starts: int = 3
    # A found node's ambiguity: the farthest (in x-y, up to ambiguity_reach_m) position whose
    # likelihood is within this 2 ln LR of the best (6: about a 95 % region); one raster line
    # leaves a long one (how far to the side and how deep trade against each other).
    ambiguity_2dll: float = 6.0
    ambiguity_reach_m: float = 0.02
    # The depths of that map, this far apart (the likelihood varies slowly with depth).
    ambiguity_depth_step_m: float = 0.002
    # The position reported: "mean", the likelihood-weighted mean over that map (x-y grid x
    # depths, a uniform prior over them): where the likelihood is flat along a ridge (one
    # raster line: the offset to the side against the depth, both sides of the line alike)
    # the maximum lies anywhere along it and the mean in its middle, nearer the truth on
    # average; where it is sharp the two agree. "mle": the maximum-likelihood position.
    position: str = "mean"
    # What is known before the scan bounds two amplitudes; left free, a short scan (a few cm)
    # cannot tell a node below it from a raised background or a brighter injection site (all
    # three change little along it). The body background stays below ~3 cps here (its highest
    # concentration, 150 MBq/m^3); the injection site holds at most the 240 MBq injected.
    max_background_cps: float = 10.0
    max_injection_mbq: float = 240.0
    # Every found node's position fitted again, together, each time one is added (False:
    # the earlier greedy search, each node fixed where found and the search stopped at a
    # candidate within min_separation_m of one): two nodes 1-2 cm apart first show as one
    # deeper node between them.
    joint_refit: bool = True
    # After the search, each found node split in two, split_m apart (x-y, in split_directions
    # directions; 0: off), every node's position fitted again together; the split kept when
    # its fit passes the test against the nodes without it and each node its own (a pair 1-2
    # cm apart that shows as one node between them leaves the search's residual below the
    # threshold where the pair's own fit is well above it). Needs joint_refit.
    split_m: float = 0.0
    split_directions: int = 4


@dataclasses.dataclass(frozen=True)
class DetectionRule:
    """Which true nodes a scan should find (the "detection limit").

    At least min_activity_mbq and at most max_depth_m deep; a found node within match_radius_m
    of a true one is it.
    """

    min_activity_mbq: float = 1.0
    max_depth_m: float = 0.02
    match_radius_m: float = 0.015

    def detectable(self, activity_mbq: Sequence[float], depth_m: Sequence[float]) -> list[bool]:
        """Per node: whether it is above the detection limit."""
        return [bool(a >= self.min_activity_mbq and d <= self.max_depth_m)
                for a, d in zip(activity_mbq, depth_m, strict=True)]


@dataclasses.dataclass
class Scan:
    """What the probe did over one episode.

    Face positions [T, 3], unit axes [T, 3], the surface points the axis hit [T, 3] (NaN: it
    missed), counts [T], the tick dt [s].
    """

    face: np.ndarray
    axis: np.ndarray
    surface: np.ndarray
    counts: np.ndarray
    dt: float

    def __post_init__(self) -> None:
        ok = np.all(np.isfinite(self.surface), axis=1)
        self._surf, self._normal = self.surface[ok], -self.axis[ok]

    @classmethod
    def from_steps(cls, steps: Sequence[Mapping[str, np.ndarray]],
                   control_rate_hz: float) -> Scan:
        """Build the scan of telemetry steps in tick order (tip_pose_world, standoff_m, counts).

        The probe face is at the tip, the surface point standoff_m along its axis.
        """
        poses = np.stack([np.asarray(s["tip_pose_world"], float) for s in steps])
        standoff = np.array([float(s["standoff_m"][0]) for s in steps])
        axis = probe_axis(poses)
        return cls(poses[:, :3], axis, poses[:, :3] + standoff[:, None] * axis,
                   np.array([int(s["counts"][0]) for s in steps], float),
                   1.0 / float(control_rate_hz))

    @property
    def rate_cps(self) -> np.ndarray:
        """The count rate [cps] of every tick [T]: the count-rate map at `surface`."""
        return np.asarray(self.counts, float) / self.dt


def tissue_path_estimate(scan: Scan, src: np.ndarray, plane_point: np.ndarray | None = None,
                         plane_normal: np.ndarray | None = None) -> np.ndarray:
    """Estimate the path through tissue [T, S] [m] from sources [S, 3] to every face.

    The line's stretch below a plane through the nearest scanned surface point (or the given
    plane, [S, 3] each), never longer than the line.
    """
    src = np.asarray(src, float).reshape(-1, 3)
    if plane_point is None:
        if not len(scan._surf):
            return np.zeros((len(scan.face), len(src)))
        d2 = ((scan._surf[None, :, :2] - src[:, None, :2]) ** 2).sum(-1)
        k = np.argmin(d2, axis=1)
        plane_point, plane_normal = scan._surf[k], scan._normal[k]
    h = np.einsum("sk,sk->s", plane_point - src, plane_normal)  # depth below the plane
    d = scan.face[:, None, :] - src[None]
    r = np.linalg.norm(d, axis=-1)
    cos = np.einsum("tsk,sk->ts", d, plane_normal) / np.maximum(r, 1e-12)
    return np.clip(np.maximum(h, 0.0)[None] / np.maximum(cos, 0.1), 0.0, r)


def templates(scan: Scan, probe: ProbeModel, src: np.ndarray, **plane) -> np.ndarray:
    """Return the expected counts per tick per MBq [S, T] of sources [S, 3]."""
    path = tissue_path_estimate(scan, src, **plane)
    return (probe.unit_rate_cps(scan.face, scan.axis, src, path) * scan.dt).T


def injection_template(scan: Scan, probe: ProbeModel, injection: Mapping[str, Any]) -> np.ndarray:
    """Return the injection site's expected counts per tick per MBq [T].

    `injection` as localise takes it (position, the surface point above it and its normal):
    its tissue is below that known plane, not the scan's nearest surface point.
    """
    return templates(scan, probe, np.asarray(injection["position"], float)[None],
                     plane_point=np.asarray(injection["surface"], float)[None],
                     plane_normal=np.asarray(injection["normal"], float)[None])[0]


def log_likelihood(counts: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Poisson log-likelihood over the last axis, without the log(n!) term."""
    lam = np.maximum(lam, 1e-12)
    return (counts * np.log(lam) - lam).sum(-1)


def fisher_information(scan: Scan, probe: ProbeModel, nodes: np.ndarray,
                       activity_mbq: np.ndarray, fixed: np.ndarray, fixed_amplitudes: np.ndarray,
                       step_m: float = 2e-4) -> np.ndarray:
    """Return the Fisher information [P, P] of the scan's counts about the model's parameters.

    The model (the localiser's own): counts Poisson with mean fixed_amplitudes @ fixed [J, T]
    (the background's and the injection site's templates) plus, per node, activity_mbq[n] *
    templates(nodes[n]). The parameters, in order: the J fixed amplitudes, then per node its
    log activity and its x, y, z [mm] (units that keep the matrix well conditioned). The
    information sum_t grad(lam_t) grad(lam_t)^T / lam_t; the templates' derivatives are central
    differences `step_m` apart. Information adds over ticks: two scans' sum is their union's.
    """
    nodes = np.asarray(nodes, float).reshape(-1, 3)
    act = np.asarray(activity_mbq, float).reshape(-1)
    fixed = np.asarray(fixed, float).reshape(-1, len(scan.counts))
    F = templates(scan, probe, nodes) if len(nodes) else np.zeros((0, len(scan.counts)))
    lam = np.maximum(np.asarray(fixed_amplitudes, float) @ fixed + act @ F, 1e-12)
    cols = list(fixed)
    for n in range(len(nodes)):
        cols.append(act[n] * F[n])  # d lam / d ln(activity)
        for k in range(3):
            d = np.zeros(3)
            d[k] = step_m
            up, dn = templates(scan, probe, np.stack([nodes[n] + d, nodes[n] - d]))
            cols.append(act[n] * (up - dn) / (2000 * step_m))  # per mm
    J = np.stack(cols)  # [P, T]: d lam_t / d parameter
    return (J / lam) @ J.T


def position_bound(scan: Scan, probe: ProbeModel, nodes: np.ndarray, activity_mbq: np.ndarray,
                   fixed: np.ndarray, fixed_amplitudes: np.ndarray, step_m: float = 2e-4
                   ) -> np.ndarray:
    """Return the Cramer-Rao bound on the nodes' positions [N, 3, 3] (covariance, m^2).

    What no unbiased estimator can beat from this scan's ticks under the localiser's model
    (`fisher_information`: every position and amplitude a parameter): the inverse
    information's position blocks. A position the scan does not constrain (no counts from
    it) has an infinite bound.
    """
    n_nodes = len(np.asarray(nodes).reshape(-1, 3))
    info = fisher_information(scan, probe, nodes, activity_mbq, fixed, fixed_amplitudes, step_m)
    out = np.full((n_nodes, 3, 3), np.inf)
    try:
        cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return out
    j = len(info) - 4 * n_nodes
    for n in range(n_nodes):
        block = cov[j + 4 * n + 1:j + 4 * n + 4, j + 4 * n + 1:j + 4 * n + 4]
        if np.all(np.isfinite(block)) and np.all(np.linalg.eigvalsh(block) > 0):
            out[n] = 1e-6 * block  # mm^2 -> m^2
    return out


def fit_amplitudes(counts: np.ndarray, F: np.ndarray, iterations: int = 80,
                   init: np.ndarray | None = None, upper: np.ndarray | None = None) -> np.ndarray:
    """Return non-negative amplitudes [..., J] maximising the Poisson likelihood of counts [T].

    Under lam = theta @ F, F [..., J, T] (EM: multiplicative updates keep them >= 0), each at
    most `upper` [J] (inf: unbounded; clipped after every update).
    """
    F, counts = np.asarray(F, float), np.asarray(counts, float)
    _same_ticks(counts, F)
    theta = np.ones(F.shape[:-1]) if init is None else np.array(init, float)
    theta = np.maximum(np.broadcast_to(theta, F.shape[:-1]), 1e-9)
    j = F.shape[-2]
    cap = np.full(j, np.inf) if upper is None else np.asarray(upper, float)[:j]
    from gammapilot.client._fits import em

    flat = np.ascontiguousarray(theta.reshape(-1, j))
    em(np.ascontiguousarray(counts), np.ascontiguousarray(F.reshape(-1, j, F.shape[-1])), flat,
       cap, int(iterations))
    return flat.reshape(theta.shape)


def _same_ticks(counts: np.ndarray, F: np.ndarray) -> None:
    """Refuse templates F [..., T] for another number of ticks than counts [T].

    The compiled fits do not check their indices.
    """
    if counts.ndim != 1 or F.shape[-1] != len(counts):
        raise ValueError(f"counts [T] and templates [..., T] must share T, got counts "
                         f"{counts.shape} and templates {F.shape}")


@dataclasses.dataclass
class Found:
    """One found node: its position, activity, likelihood ratio and ambiguity.

    position [3] (world, m: the estimate reported, LocaliseConfig.position), activity [MBq], its
    2 ln likelihood ratio, how far (x-y, m) a position about as likely lies
    (LocaliseConfig.ambiguity_2dll), and the maximum-likelihood position the fit uses
    (fit_position [3]; None: position).
    """

    position: np.ndarray
    activity_mbq: float
    lr: float
    ambiguity_m: float = 0.0
    fit_position: np.ndarray | None = None

    @property
    def mle(self) -> np.ndarray:
        """The maximum-likelihood position [3] (what the fit's templates use)."""
        return self.position if self.fit_position is None else self.fit_position


def localise(scan: Scan, probe: ProbeModel, injection: Mapping[str, Any] | None = None,
             cfg: LocaliseConfig = LocaliseConfig(),
             region_xy: Sequence[Sequence[float]] | None = None
             ) -> tuple[list[Found], dict[str, float]]:
    """Find the nodes the counts show, strongest first, and the fit's figures.

    The figures: background cps, injection activity, the last candidate's likelihood ratio.
    region_xy: the target area's outline (world x-y) when known: nodes are sought under it only.

    Every candidate is scored with all amplitudes (background, injection site, the nodes found
    so far and its own) fitted again: the node's counts are not left to the background or the
    injection site first.
    """
    if cfg.position not in ("mean", "mle"):
        raise ValueError(f"LocaliseConfig.position: mean or mle, got {cfg.position!r}")
    counts = np.asarray(scan.counts, float)
    fixed = [np.full(len(counts), scan.dt)]  # background: b [cps] * dt per tick
    if injection is not None:
        fixed.append(injection_template(scan, probe, injection))
    bounds = [cfg.max_background_cps] + ([cfg.max_injection_mbq] if injection else [])
    upper = np.array(bounds + [np.inf] * (cfg.max_nodes + 1))
    region = _region(region_xy, cfg)
    found: list[Found] = []
    grid = _candidates(scan, cfg, region)
    Fc = templates(scan, probe, grid) if len(grid) else np.zeros((0, len(counts)))
    last_lr = 0.0
    while len(found) < cfg.max_nodes and len(grid):
        F0 = np.stack(fixed + [templates(scan, probe, f.mle[None])[0] for f in found])
        theta0 = fit_amplitudes(counts, F0, cfg.em_iterations, upper=upper)
        ll0 = float(log_likelihood(counts, theta0 @ F0))
        ll, _ = joint_fit(counts, F0, theta0, Fc, upper, cfg.em_iterations // 2)
        best = None
        for c in _separated_best(grid, ll, cfg.starts, cfg.min_separation_m):
            r = _refine(scan, probe, counts, F0, theta0, grid[c], upper, cfg, region)
            if best is None or r[2] > best[2]:
                best = r
        x, a, ll1 = best
        last_lr = 2 * (ll1 - ll0)
        if last_lr < cfg.threshold and not (cfg.joint_refit and found):
            break
        if not cfg.joint_refit:
            if _too_close([f.mle for f in found] + [x], cfg):
                break  # the residual of a node already found, not another one
            reach, mean = _ambiguity(scan, probe, counts, F0, x, upper, cfg, region)
            found.append(Found(mean if cfg.position == "mean" else x, a, last_lr, reach, x))
            continue
        # every node's position fitted again with the new one (two close nodes first show
        # as one deeper node between them, then its residual beside it, itself below the
        # threshold while the first stays there); the new node kept when that fit passes
        # the test against the nodes found so far (ll0, fitted together the same way), every
        # node passes its own (against the rest without it) and none is within
        # min_separation_m of another
        if found:
            pos = _refit_jointly(scan, probe, counts, fixed, [f.mle for f in found] + [x],
                                 upper, cfg, region)
        else:
            pos = [x]
        ll1, lrs = _node_lrs(scan, probe, counts, fixed, pos, upper, cfg)
        if found:
            last_lr = 2 * (ll1 - ll0)
        close = _too_close(pos, cfg)
        if last_lr < cfg.threshold or close or min(lrs) < cfg.threshold:
            break  # the residual of a node already found (or noise), not another one
        found = [Found(p, 0.0, lr, 0.0, p) for p, lr in zip(pos, lrs, strict=True)]
    if cfg.joint_refit and cfg.split_m > 0 and found:
        found = _split(scan, probe, counts, fixed, found, upper, cfg, region)
    if cfg.joint_refit:  # each node's ambiguity and mean position beside the others
        for k, f in enumerate(found):
            Fk = np.stack(fixed + [templates(scan, probe, g.mle[None])[0]
                                   for j, g in enumerate(found) if j != k])
            f.ambiguity_m, mean = _ambiguity(scan, probe, counts, Fk, f.mle, upper, cfg,
                                             region)
            if cfg.position == "mean":
                f.position = mean
    # the final amplitudes of every found node, fitted together
    F = np.stack(fixed + [templates(scan, probe, f.mle[None])[0] for f in found])
    theta = fit_amplitudes(counts, F, cfg.em_iterations, upper=upper)
    for f, a in zip(found, theta[len(fixed):], strict=True):
        f.activity_mbq = float(a)
    info = {"background_cps": float(theta[0]), "last_lr": float(last_lr),
            "injection_mbq": float(theta[1]) if injection is not None else float("nan")}
    return found, info


def _node_lrs(scan: Scan, probe: ProbeModel, counts: np.ndarray, fixed: list[np.ndarray],
              pos: Sequence[np.ndarray], upper: np.ndarray, cfg: LocaliseConfig
              ) -> tuple[float, list[float]]:
    """Return the fit's log-likelihood with all nodes at pos [K][3], and each node's 2 ln LR.

    Each node's likelihood ratio: that fit against the fit without it (every other amplitude
    fitted again).
    """
    Fn = [templates(scan, probe, p[None])[0] for p in pos]

    def ll(F):
        F = np.stack(F)
        return float(log_likelihood(counts, fit_amplitudes(counts, F, 2 * cfg.em_iterations,
                                                           upper=upper) @ F))

    full = ll(fixed + Fn)
    return full, [2 * (full - ll(fixed + Fn[:k] + Fn[k + 1:])) for k in range(len(pos))]


def _too_close(pos: Sequence[np.ndarray], cfg: LocaliseConfig) -> bool:
    """Return whether any two of the positions lie within cfg.min_separation_m.

    In 3-D, or in x-y with cfg.separation_xy.
    """
    dims = slice(0, 2) if cfg.separation_xy else slice(0, 3)
    return any(np.linalg.norm(p[dims] - q[dims]) < cfg.min_separation_m
               for i, p in enumerate(pos) for q in pos[:i])


def _split(scan: Scan, probe: ProbeModel, counts: np.ndarray, fixed: list[np.ndarray],
           found: list[Found], upper: np.ndarray, cfg: LocaliseConfig, region=None
           ) -> list[Found]:
    """Return the found nodes with each split in two where the counts say it is two.

    Each node in turn (strongest first, while fewer than max_nodes): its two halves started
    cfg.split_m apart in x-y about it, in cfg.split_directions directions, at its depth, every
    node fitted again together (_refit_jointly); the best split kept when it adds
    cfg.threshold to the fit of the nodes as they were, each node passes its own test and none
    lies within min_separation_m of another.
    """
    pos = [f.mle for f in found]
    lrs = [f.lr for f in found]
    ll0, _ = _node_lrs(scan, probe, counts, fixed, pos, upper, cfg)
    k = 0
    while k < len(pos) and len(pos) < cfg.max_nodes:
        x = _parameters(scan, pos[k])
        best = None
        for phi in np.pi * np.arange(cfg.split_directions) / cfg.split_directions:
            d = 0.5 * cfg.split_m * np.array([np.cos(phi), np.sin(phi)])
            halves = [below_surface(scan, (x[:2] + s * d)[None], x[2:3])[0] for s in (-1, 1)]
            start = pos[:k] + halves + pos[k + 1:]
            new = _refit_jointly(scan, probe, counts, fixed, start, upper, cfg, region)
            ll1, new_lrs = _node_lrs(scan, probe, counts, fixed, new, upper, cfg)
            close = _too_close(new, cfg)
            if (2 * (ll1 - ll0) >= cfg.threshold and min(new_lrs) >= cfg.threshold
                    and not close and (best is None or ll1 > best[0])):
                best = (ll1, new, new_lrs)
        if best is None:
            k += 1
            continue
        ll0, pos, lrs = best  # the node split: its halves are tried again in their turn
    if len(pos) == len(found):
        return found
    return [Found(p, 0.0, lr, 0.0, p) for p, lr in zip(pos, lrs, strict=True)]


def _refit_jointly(scan: Scan, probe: ProbeModel, counts: np.ndarray, fixed: list[np.ndarray],
                   pos: Sequence[np.ndarray], upper: np.ndarray, cfg: LocaliseConfig,
                   region=None) -> list[np.ndarray]:
    """Fit the nodes' positions [K][3] together, from pos.

    Nelder-Mead over every node's x-y and depth below the scanned surface, within the same bounds
    as _refine; all amplitudes fitted again at every step.
    """
    from scipy.optimize import minimize

    where = _placement(scan, cfg, region)

    def neg_ll(p):
        F = np.concatenate([np.stack(fixed), templates(scan, probe, where(p.reshape(-1, 3)))])
        return -float(log_likelihood(counts, fit_amplitudes(counts, F, cfg.em_iterations,
                                                            upper=upper) @ F))

    p0 = np.concatenate([_parameters(scan, q) for q in pos])
    best, f_best = p0, neg_ll(p0)
    for _ in range(2):  # a restart from where the first ended: six or more dimensions
        res = minimize(neg_ll, best, method="Nelder-Mead",
                       options={"xatol": 2e-4, "fatol": 0.01, "maxfev": 150 * len(pos),
                                "initial_simplex": best + np.vstack([np.zeros(len(p0)),
                                                                     0.003 * np.eye(len(p0))])})
        if res.fun <= f_best:
            best, f_best = res.x, float(res.fun)
    return list(where(best.reshape(-1, 3)))


def _placement(scan: Scan, cfg: LocaliseConfig, region=None):
    """Return the map from parameters [K, 3] (x, y, depth) to node positions [K, 3].

    Depth is below the scanned surface. The positions are held within the bounds a fit searches:
    x-y inside the target area (or else the scanned box widened by cfg.margin_m: the scan says
    nothing of what lies beyond the searched region), the depth within cfg.depth_range_m (a
    node lies in the tissue).
    """
    lo = scan._surf[:, :2].min(0) - cfg.margin_m
    hi = scan._surf[:, :2].max(0) + cfg.margin_m
    dmin, dmax = cfg.depth_range_m

    def where(p: np.ndarray) -> np.ndarray:
        xy = np.clip(p[:, :2], lo, hi) if region is None else _inside_all(region, p[:, :2])
        return below_surface(scan, xy, np.clip(p[:, 2], dmin, dmax))

    return where


def _parameters(scan: Scan, x: np.ndarray) -> np.ndarray:
    """Return the parameters _placement takes for a position [3]: x, y, depth below the surface."""
    top = below_surface(scan, x[None, :2], np.zeros(1))[0]
    return np.array([x[0], x[1], float(np.linalg.norm(top - x))])


def joint_fit(counts: np.ndarray, F0: np.ndarray, theta0: np.ndarray, Fc: np.ndarray,
              upper: np.ndarray, iterations: int, chunk: int = 512
              ) -> tuple[np.ndarray, np.ndarray]:
    """Fit one more source per candidate: log-likelihood [C] and amplitudes [C, J + 1].

    The model is F0 [J, T] plus one more source of template Fc[c] [T] each, every amplitude
    fitted again (EM from the fit without it, theta0 [J], and the new amplitude's own best
    guess on top of it).
    """
    lam0 = np.maximum(theta0 @ F0, 1e-12)
    ll = np.empty(len(Fc))
    th = np.empty((len(Fc), len(F0) + 1))
    for lo in range(0, len(Fc), chunk):
        f = Fc[lo:lo + chunk]
        F = np.concatenate([np.broadcast_to(F0, (len(f), *F0.shape)), f[:, None]], axis=1)
        init = np.column_stack([np.broadcast_to(theta0, (len(f), len(theta0))),
                                _profile_amplitudes(counts, lam0, f)])
        t = fit_amplitudes(counts, F, iterations, init=init, upper=upper)
        th[lo:lo + chunk] = t
        ll[lo:lo + chunk] = log_likelihood(counts, np.einsum("cj,cjt->ct", t, F))
    return ll, th


def _ambiguity(scan: Scan, probe: ProbeModel, counts: np.ndarray, F0: np.ndarray,
               x: np.ndarray, upper: np.ndarray, cfg: LocaliseConfig, region=None
               ) -> tuple[float, np.ndarray]:
    """Return how far [m] in x-y a position about as likely as x lies, and the mean position.

    The mean is likelihood-weighted [3]. The map: a 2 mm x-y grid centred on x (within
    ambiguity_reach_m, under the target area where known) times the depths (every
    ambiguity_depth_step_m), each point's likelihood with its own amplitude fitted on top of
    the others' (F0 [J, T], fitted with x). The reach: the farthest x-y point whose likelihood,
    best over the depths, is within ambiguity_2dll of x's. The mean: over the whole map (a
    uniform prior), x-y and depth, placed below the scanned surface and kept under the area.
    """
    F = np.concatenate([F0, templates(scan, probe, x[None])])
    theta = fit_amplitudes(counts, F, 2 * cfg.em_iterations, upper=upper)
    lam0 = np.maximum(theta[:-1] @ F0, 1e-12)
    best = float(log_likelihood(counts, theta @ F))
    g = np.arange(-cfg.ambiguity_reach_m, cfg.ambiguity_reach_m + 1e-9, 0.002)
    xy = x[:2] + np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    if region is not None:
        import shapely

        xy = xy[shapely.contains_xy(region, xy[:, 0], xy[:, 1])]
    if not len(xy):
        return 0.0, x
    dmin, dmax = cfg.depth_range_m
    depths = np.arange(dmin, dmax + 1e-9, cfg.ambiguity_depth_step_m)
    pts = np.concatenate([below_surface(scan, xy, np.full(len(xy), d)) for d in depths])
    Fc = templates(scan, probe, pts)
    a = _profile_amplitudes(counts, lam0, Fc)
    ll = log_likelihood(counts, lam0 + a[:, None] * Fc).reshape(len(depths), len(xy))
    near = xy[2 * (best - ll.max(0)) <= cfg.ambiguity_2dll]
    reach = float(np.linalg.norm(near - x[:2], axis=1).max()) if len(near) else 0.0
    w = np.exp(ll - max(best, float(ll.max())))
    w_xy, w_d = w.sum(0), w.sum(1)
    mean_xy = _inside(region, (w_xy @ xy) / w_xy.sum())
    mean_d = float(w_d @ depths / w_d.sum())
    return reach, below_surface(scan, mean_xy[None], np.array([mean_d]))[0]


def _inside(region, xy: np.ndarray) -> np.ndarray:
    """Keep x-y [2] under the region.

    Its nearest boundary point when outside; as it is when there is no region.
    """
    if region is None:
        return xy
    import shapely
    from shapely.geometry import Point

    if shapely.contains_xy(region, xy[0], xy[1]):
        return xy
    b = region.exterior
    return np.array(b.interpolate(b.project(Point(xy))).coords[0])


def _inside_all(region, xy: np.ndarray) -> np.ndarray:
    """_inside for every x-y [N, 2]: one containment test for all, a projection for those out."""
    import shapely

    out = np.array(xy, float)
    for i in np.flatnonzero(~shapely.contains_xy(region, out[:, 0], out[:, 1])):
        out[i] = _inside(region, out[i])
    return out


def _separated_best(grid: np.ndarray, score: np.ndarray, k: int, sep: float) -> list[int]:
    """Return the indices of the k best candidates [C, 3] by score, each sep from those kept."""
    out: list[int] = []
    for c in np.argsort(-score):
        if all(np.linalg.norm(grid[c] - grid[o]) >= sep for o in out):
            out.append(int(c))
            if len(out) == k:
                break
    return out


def _region(region_xy, cfg: LocaliseConfig):
    """Return the searched outline as a shapely polygon, or None where the episode names none.

    The outline is the target area, region_margin_m wider.
    """
    if region_xy is None:
        return None
    from shapely.geometry import Polygon

    poly = Polygon(np.asarray(region_xy, float).reshape(-1, 2))
    if not poly.is_valid or poly.area <= 0:
        raise ValueError("region_xy: not a valid polygon with an area")
    return poly.buffer(cfg.region_margin_m)


def _candidates(scan: Scan, cfg: LocaliseConfig, region=None) -> np.ndarray:
    """Return candidate positions [C, 3].

    An x-y grid over the target area (region) or else over the scanned surface and margin_m
    beyond it, each depth below the plane of its nearest surface sample.
    """
    surf = scan._surf
    if not len(surf):
        return np.zeros((0, 3))
    if region is not None:
        x0, y0, x1, y1 = region.bounds
        lo, hi = np.array([x0, y0]), np.array([x1, y1])
    else:
        lo, hi = surf[:, :2].min(0) - cfg.margin_m, surf[:, :2].max(0) + cfg.margin_m
    gx = np.arange(lo[0], hi[0] + 1e-9, cfg.grid_step_m)
    gy = np.arange(lo[1], hi[1] + 1e-9, cfg.grid_step_m)
    xy = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
    if region is not None:
        import shapely

        inside = shapely.contains_xy(region, xy[:, 0], xy[:, 1])
        xy = xy[inside] if inside.any() else np.array(region.representative_point().coords)
    dmin, dmax = cfg.depth_range_m
    depths = [d for d in cfg.depths_m if dmin <= d <= dmax] or [(dmin + dmax) / 2]
    return np.concatenate([below_surface(scan, xy, np.full(len(xy), d)) for d in depths])


def below_surface(scan: Scan, xy: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """Return points [N, 3] depth_m [N] below the scanned surface at x-y [N, 2].

    On the plane of the nearest surface sample (normal to that tick's axis), then along its
    inward normal.
    """
    surf, normal = scan._surf, scan._normal
    k = np.argmin(((surf[None, :, :2] - xy[:, None]) ** 2).sum(-1), axis=1)
    q, n = surf[k], normal[k]
    z = q[:, 2] - ((xy - q[:, :2]) * n[:, :2]).sum(-1) / np.maximum(n[:, 2], 0.2)
    return np.column_stack([xy, z]) - depth_m[:, None] * n


def _profile_amplitudes(counts: np.ndarray, lam0: np.ndarray, F: np.ndarray,
                        iterations: int = 12) -> np.ndarray:
    """Return the amplitude a >= 0 [C] of F [C, T] on top of lam0 [T] maximising the likelihood.

    The Poisson likelihood; Newton from the least-squares guess.
    """
    from gammapilot.client._fits import newton

    F, counts = np.ascontiguousarray(F, float), np.ascontiguousarray(counts, float)
    _same_ticks(counts, F)
    lam0 = np.ascontiguousarray(np.broadcast_to(lam0, counts.shape), float)
    a = np.empty(len(F))
    newton(counts, lam0, F.reshape(-1, len(counts)), a, int(iterations))
    return a


def _refine(scan: Scan, probe: ProbeModel, counts: np.ndarray, F0: np.ndarray,
            theta0: np.ndarray, x0: np.ndarray, upper: np.ndarray, cfg: LocaliseConfig,
            region=None):
    """Refine the candidate's position by Nelder-Mead on the likelihood.

    Every amplitude is fitted again, over x-y (within the target area, or else the searched box)
    and the depth below the scanned surface (within cfg.depth_range_m: a node lies in the
    tissue). Returns (position [3], its activity, log-likelihood).
    """
    from scipy.optimize import minimize

    place = _placement(scan, cfg, region)

    def where(p):
        return place(p[None])[0]

    def neg_ll(p):
        ll, _ = joint_fit(counts, F0, theta0, templates(scan, probe, where(p)[None]), upper,
                          cfg.em_iterations // 2)
        return -float(ll[0])

    p0 = _parameters(scan, x0)
    res = minimize(neg_ll, p0, method="Nelder-Mead",
                   options={"xatol": 2e-4, "fatol": 0.01, "maxfev": 200,
                            "initial_simplex": p0 + np.vstack([np.zeros(3), 0.003 * np.eye(3)])})
    x = where(res.x if res.fun <= neg_ll(p0) else p0)
    F = np.concatenate([F0, templates(scan, probe, x[None])])
    theta = fit_amplitudes(counts, F, 2 * cfg.em_iterations, init=np.append(theta0, 1.0),
                           upper=upper)
    return x, float(theta[-1]), float(log_likelihood(counts, theta @ F))


def match(found: Sequence[Found], nodes: np.ndarray, activity: np.ndarray, depth: np.ndarray,
          rule: DetectionRule = DetectionRule()) -> dict[str, Any]:
    """Match found nodes against the true ones [N, 3] (greedy, nearest pairs first).

    Within the match radius: per true node whether it was found and the error [mm] (3-D and in
    x-y); found ones that match none are false positives (their indices in `found`:
    false_positive_index).
    """
    nodes = np.asarray(nodes, float).reshape(-1, 3)
    pairs = sorted((float(np.linalg.norm(f.position - p)), i, j)
                   for i, f in enumerate(found) for j, p in enumerate(nodes))
    used_f, used_n, err = set(), set(), {}
    for d, i, j in pairs:
        if d <= rule.match_radius_m and i not in used_f and j not in used_n:
            used_f.add(i), used_n.add(j)
            err[j] = (d, float(np.linalg.norm(found[i].position[:2] - nodes[j, :2])))
    detectable = rule.detectable(activity, depth)
    return {
        "nodes": len(nodes),
        "nodes_detectable": int(sum(detectable)),
        "nodes_found": len(used_n),
        "detectable_found": int(sum(1 for j in used_n if detectable[j])),
        "all_detectable_found": all(j in used_n for j in range(len(nodes)) if detectable[j]),
        "false_positives": len(found) - len(used_f),
        "false_positive_index": [i for i in range(len(found)) if i not in used_f],
        "localisation_errors_mm": [round(1000 * err[j][0], 3) if j in err else None
                                   for j in range(len(nodes))],
        "lateral_errors_mm": [round(1000 * err[j][1], 3) if j in err else None
                              for j in range(len(nodes))],
        "detectable": detectable,
        "found_world": [np.round(f.position, 6).tolist() for f in found],
        "found_activity_mbq": [round(f.activity_mbq, 4) for f in found],
        "found_lr": [round(f.lr, 2) for f in found],
        "found_ambiguity_mm": [round(1000 * f.ambiguity_m, 1) for f in found],
    }
