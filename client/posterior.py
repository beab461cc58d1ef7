"""A posterior over where a node is, updated every tick from the probe's counts.

The localiser (client/localise.py) fits the whole scan at once; this keeps, during the scan,
the Bayesian posterior of the same forward model (client/gamma.py's response, the tissue
below the surface point above each candidate) over one node: whether there is one, where
(a fixed grid of positions under the target area, at several depths) and how active (a grid
of activities), beside the background's rate and the injection site's activity, which are
unknown too (each on a grid of its own: what the physiology allows). Every hypothesis'
Poisson log-likelihood is a sum over ticks, so a tick's counts add one term to each: the
update costs the same every tick whatever the scan's length, with no refit.

Why a grid and not a particle filter: the hypotheses are few enough (thousands of positions
times a handful of activities and amplitudes) to enumerate, and an enumerated posterior has
no sampling noise and no degeneracy to manage. Why not a library: the model is this
project's own; what is left is a log-sum-exp over an array (numpy's).

One node: with two, the posterior's mass goes to the one that explains the counts best
(the localiser, run on the scan after it, finds each).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from gammapilot.client.gamma import ProbeModel
from gammapilot.client.localise import Scan, injection_template, templates


@dataclasses.dataclass(frozen=True)
class PosteriorConfig:
    """The hypotheses and the prior. Units: m, MBq, cps.

    grid_step_m: the x-y grid over the target area; depths_m: the candidate depths below
    the surface; activities_mbq: the node's activities (a uniform prior over them: log-spaced
    is log-uniform, as the episodes draw them); background_cps and injection_mbq: the values
    the background's rate and the injection site's activity may take (uniform over them);
    prior_present: the prior probability that a node lies under the area at all.
    """

    grid_step_m: float = 0.004
    depths_m: tuple[float, ...] = (0.005, 0.01, 0.02, 0.03)
    activities_mbq: tuple[float, ...] = (0.2, 0.4, 0.8, 1.6, 3.2)
    background_cps: tuple[float, ...] = (0.4, 0.8, 1.6, 3.2)
    injection_mbq: tuple[float, ...] = (110.0, 140.0, 170.0)
    prior_present: float = 0.5

    def __post_init__(self) -> None:
        if not self.grid_step_m > 0:
            raise ValueError(f"grid_step_m: must be > 0, got {self.grid_step_m!r}")
        for name in ("depths_m", "activities_mbq", "background_cps", "injection_mbq"):
            v = getattr(self, name)
            if not v or not all(x > 0 for x in v):
                raise ValueError(f"{name}: one or more values > 0, got {v!r}")
        if not 0 < self.prior_present < 1:
            raise ValueError(f"prior_present: must be in (0, 1), got {self.prior_present!r}")


def grid_xy(polygon_xy: np.ndarray, step_m: float) -> np.ndarray:
    """Return the x-y points [N, 2] of a grid of step `step_m` inside the polygon [V, 2].

    The polygon's representative point where the grid has none inside (a sliver of an area).
    """
    import shapely
    from shapely.geometry import Polygon

    poly = Polygon(np.asarray(polygon_xy, float).reshape(-1, 2))
    if not poly.is_valid or poly.area <= 0:
        raise ValueError("polygon_xy: not a valid polygon with an area")
    x0, y0, x1, y1 = poly.bounds
    gx = np.arange(x0 + step_m / 2, x1, step_m)
    gy = np.arange(y0 + step_m / 2, y1, step_m)
    xy = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
    inside = shapely.contains_xy(poly, xy[:, 0], xy[:, 1]) if len(xy) else np.zeros(0, bool)
    return xy[inside] if inside.any() else np.array(poly.representative_point().coords)


class NodePosterior:
    """The posterior over one node under a target area, updated tick by tick.

    surface [N, 3] and normal [N, 3] (unit, out of the tissue): the tissue's surface points
    over the grid (`grid_xy` projected onto it) and their normals; the candidate positions are
    each depth of `cfg.depths_m` below each along the normal, its tissue the half-space below
    that point's tangent plane. injection: the injection site as client.localise.localise takes
    it (position, surface, normal), or None.
    """

    def __init__(self, surface: np.ndarray, normal: np.ndarray, probe: ProbeModel,
                 cfg: PosteriorConfig | None = None,
                 injection: Mapping[str, Any] | None = None) -> None:
        self.cfg = cfg = cfg or PosteriorConfig()
        surface = np.asarray(surface, float).reshape(-1, 3)
        normal = np.asarray(normal, float).reshape(-1, 3)
        if len(surface) == 0 or surface.shape != normal.shape:
            raise ValueError(f"surface and normal: the same [N, 3], N >= 1, got "
                             f"{surface.shape} and {normal.shape}")
        if not (np.all(np.isfinite(surface)) and np.all(np.isfinite(normal))):
            raise ValueError("surface and normal: must be finite (a grid point off the tissue?)")
        depths = np.asarray(cfg.depths_m, float)
        self.probe, self.injection = probe, injection
        self.xy = surface[:, :2]
        # [M = D * N] candidate points, depth-major; each with its own tissue plane
        self.points = np.concatenate([surface - d * normal for d in depths])
        self._plane = (np.tile(surface, (len(depths), 1)), np.tile(normal, (len(depths), 1)))
        self._act = np.asarray(cfg.activities_mbq, float)
        self._bg = np.asarray(cfg.background_cps, float)
        inj = np.asarray(cfg.injection_mbq, float) if injection is not None else np.zeros(1)
        self._inj = inj
        # log-likelihoods: without a node [B, S]; with one [B, S, M, K]
        self._ll0 = np.zeros((len(self._bg), len(inj)))
        self._ll1 = np.zeros((len(self._bg), len(inj), len(self.points), len(self._act)))
        self.ticks = 0

    @property
    def size(self) -> int:
        """Return the hypotheses with a node (positions x activities x amplitudes)."""
        return int(self._ll1.size)

    def update(self, face: np.ndarray, axis: np.ndarray, counts: Sequence[float] | np.ndarray,
               dt: float) -> None:
        """Add ticks [T] (probe face positions [T, 3], unit axes [T, 3], counts, tick dt [s]).

        Counts must be finite and >= 0, dt > 0; a ValueError names the problem and changes
        nothing.
        """
        self._add(*_checked_ticks(face, axis, counts, dt), dt)

    def track(self, face: np.ndarray, axis: np.ndarray, counts: Sequence[float] | np.ndarray,
              dt: float) -> dict[str, np.ndarray]:
        """Add the ticks one at a time; return the posterior after each ([T] arrays).

        p_present [T], mean_world_m [T, 3] (given a node), spread_xy_m [T]: what a learner
        sees of the counts so far at each tick. The same checks as `update`, on every tick
        before the first is added.
        """
        face, axis, counts = _checked_ticks(face, axis, counts, dt)
        out = {"p_present": np.zeros(len(counts)), "mean_world_m": np.zeros((len(counts), 3)),
               "spread_xy_m": np.zeros(len(counts))}
        for t in range(len(counts)):
            self._add(face[t : t + 1], axis[t : t + 1], counts[t : t + 1], dt)
            out["p_present"][t] = self.p_present
            out["mean_world_m"][t], out["spread_xy_m"][t] = self._moments(
                self.position_weights())
        return out

    def _add(self, face: np.ndarray, axis: np.ndarray, counts: np.ndarray, dt: float) -> None:
        """Add checked ticks (`_checked_ticks`): each hypothesis' log-likelihood terms."""
        scan = Scan(face, axis, np.full_like(face, np.nan), counts, dt)
        f = templates(scan, self.probe, self.points, plane_point=self._plane[0],
                      plane_normal=self._plane[1])  # [M, T] per MBq
        fixed = self._bg[:, None, None] * dt  # [B, 1, 1] -> [B, S, T]
        if self.injection is not None:
            fixed = fixed + self._inj[None, :, None] * injection_template(
                scan, self.probe, self.injection)[None, None, :]
        else:
            fixed = np.broadcast_to(fixed, (len(self._bg), 1, len(counts)))
        for t in range(len(counts)):  # one tick at a time: [B, S, M, K] stays the largest array
            c, lam0 = counts[t], fixed[:, :, t]
            self._ll0 += c * np.log(lam0) - lam0
            lam1 = lam0[:, :, None, None] + (f[:, t][:, None] * self._act[None, :])[None, None]
            self._ll1 += c * np.log(lam1) - lam1
        self.ticks += len(counts)

    def _moments(self, w: np.ndarray) -> tuple[np.ndarray, float]:
        """Return the mean position [3] under weights w [M] and its x-y spread (RMS, m)."""
        mean = w @ self.points
        return mean, float(np.sqrt(w @ ((self.points[:, :2] - mean[:2]) ** 2).sum(1)))

    def _log_evidence(self) -> tuple[float, float]:
        """Return log p(counts | no node) and log p(counts | a node), the priors uniform."""
        return (_logmeanexp(self._ll0.ravel()), _logmeanexp(self._ll1.ravel()))

    @property
    def p_present(self) -> float:
        """Return the probability that a node lies under the area, given the counts so far."""
        l0, l1 = self._log_evidence()
        prior = self.cfg.prior_present
        x = math.log(prior / (1 - prior)) + l1 - l0
        return 1.0 / (1.0 + math.exp(-x)) if x > -700 else 0.0

    def position_weights(self) -> np.ndarray:
        """Return the posterior over the candidate points [M] (given a node; sums to 1)."""
        ll = self._ll1 - self._ll1.max()
        w = np.exp(ll).sum(axis=(0, 1, 3))
        return w / w.sum()

    def map_xy(self) -> np.ndarray:
        """Return the posterior [N] over the grid points `xy` (given a node), depths summed."""
        return self._on_grid(self.position_weights())

    def _on_grid(self, w: np.ndarray) -> np.ndarray:
        """Return the point weights w [M] summed over the depths: [N] over the grid `xy`."""
        return w.reshape(len(self.cfg.depths_m), -1).sum(0)

    def summary(self) -> dict[str, Any]:
        """Return what the posterior says now (JSON-ready).

        ticks, p_present, and given a node: its mean position (world, m), its x-y spread (RMS
        of the x-y distance to the mean, m), the most likely grid point and its probability.
        """
        w = self.position_weights()
        mean, spread = self._moments(w)
        xy = self._on_grid(w)
        k = int(np.argmax(xy))
        return {"ticks": self.ticks, "p_present": round(self.p_present, 6),
                "mean_world_m": [round(float(v), 6) for v in mean],
                "spread_xy_m": round(spread, 6),
                "map_xy_m": [round(float(v), 6) for v in self.xy[k]],
                "map_p": round(float(xy[k]), 6), "hypotheses": self.size}


def _logmeanexp(x: np.ndarray) -> float:
    m = float(x.max())
    return m + math.log(float(np.mean(np.exp(x - m))))


def _checked_ticks(face, axis, counts, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the ticks as arrays [T, 3], [T, 3], [T]; a ValueError names what is wrong."""
    face = np.asarray(face, float).reshape(-1, 3)
    axis = np.asarray(axis, float).reshape(-1, 3)
    counts = np.asarray(counts, float).reshape(-1)
    if not (len(face) == len(axis) == len(counts)):
        raise ValueError(f"face, axis, counts: one per tick, got {len(face)}, {len(axis)}, "
                         f"{len(counts)}")
    if not (np.all(np.isfinite(counts)) and np.all(counts >= 0)):
        raise ValueError("counts: must be finite and >= 0")
    if not dt > 0:
        raise ValueError(f"dt: must be > 0, got {dt!r}")
    if not (np.all(np.isfinite(face)) and np.all(np.isfinite(axis))):
        raise ValueError("face and axis: must be finite")
    return face, axis, counts
