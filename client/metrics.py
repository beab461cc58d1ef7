"""Closed-loop metrics from rollout telemetry: errors per tick, coverage and more per episode.

The paper's errors per tick, and per episode the coverage of the target area, standoff and
tilt, path length, duration, contacts, holds and success. Pure functions over the decoded
messages; client/metrics_client.py does the Zenoh and the report.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon

from gammapilot.contract.pose import angle_error, distance_error
from gammapilot.contract.telemetry import STEP_FLAGS

# report column -> the end reason it counts ("service_lost: <why>" counts as lost)
END_COUNTS = {"ends_done": "done", "ends_stopped": "stopped", "ends_time_limit": "time_limit",
              "ends_lost": "service_lost"}


def end_counts(end_reasons: Sequence[str]) -> dict[str, int]:
    """How many episodes ended each way: END_COUNTS' keys -> counts."""
    return {k: sum(str(r).split(":")[0] == v for r in end_reasons) for k, v in END_COUNTS.items()}


@dataclasses.dataclass(frozen=True)
class CoverageRule:
    """What counts as scanned: near the probe axis' hit point, at the right standoff and tilt.

    Within `footprint_radius_m` of the hit point, while the standoff is standoff_target ±
    standoff_tol_m and the tilt at most max_tilt_rad. footprint_radius_m None: half the swath
    spacing of the episode.
    """

    footprint_radius_m: float | None = None
    standoff_tol_m: float = 0.01
    max_tilt_rad: float = math.radians(15.0)

    def counts(self, standoff_m: np.ndarray, tilt_rad: np.ndarray,
               standoff_target_m: float) -> np.ndarray:
        """Which ticks count as scanned [T] (bool; a NaN standoff or tilt never does)."""
        standoff, tilt = np.asarray(standoff_m, float), np.asarray(tilt_rad, float)
        return (np.abs(standoff - standoff_target_m) <= self.standoff_tol_m) & (
            tilt <= self.max_tilt_rad)


def covered_area(hits_xy: np.ndarray, valid: np.ndarray, radius_m: float):
    """Return the area swept by a disc of radius_m [m] along the hit points, over valid runs."""
    pieces = []
    run: list[np.ndarray] = []
    for p, ok in zip(np.asarray(hits_xy, float), np.asarray(valid, bool), strict=True):
        if ok and np.all(np.isfinite(p)):
            run.append(p)
            continue
        if run:
            pieces.append(_swept(run, radius_m))
        run = []
    if run:
        pieces.append(_swept(run, radius_m))
    return shapely.union_all(pieces) if pieces else Polygon()


def _swept(points: list[np.ndarray], radius_m: float):
    if len(points) == 1:
        return Point(points[0]).buffer(radius_m, quad_segs=32)
    return LineString(points).buffer(radius_m, quad_segs=32)


def coverage(polygon_xy: Sequence[Sequence[float]], covered) -> float:
    """Share of the target polygon inside the covered area, in [0, 1]."""
    poly = Polygon(polygon_xy)
    return float(poly.intersection(covered).area / poly.area) if poly.area > 0 else 0.0


def path_length_m(points: np.ndarray) -> float:
    """Return the length [m] of a polyline [N, 3] [m], skipping non-finite points."""
    pts = np.asarray(points, float)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) if len(pts) > 1 else 0.0


def detection_metrics(
    steps: Sequence[Mapping[str, np.ndarray]],
    summary: Mapping[str, Any],
    rule: Any = None,
    cfg: Any = None,
) -> dict[str, Any]:
    """Localise the nodes of one episode (client.localise) and match them to the true ones.

    The nodes are found from the counts and the probe poses, matched to the summary's true
    nodes. {} when the episode has no counts (telemetry version 1, or counts turned off).
    """
    from gammapilot.client.gamma import ProbeModel
    from gammapilot.client.localise import DetectionRule, LocaliseConfig, Scan, localise, match

    rad = summary.get("radiation")
    if not rad or not rad.get("counts") or not steps or any("counts" not in s for s in steps):
        return {}
    rule = rule or DetectionRule()
    src = rad["sources"]
    kinds = src["kind"]
    pos = np.asarray(src["position_world"], float).reshape(-1, 3)
    nodes = [i for i, k in enumerate(kinds) if k == "node"]
    inj = next((i for i, k in enumerate(kinds) if k == "injection"), None)
    injection = None if inj is None else {
        "position": pos[inj], "surface": np.asarray(src["surface_world"][inj], float),
        "normal": np.asarray(src["normal_world"][inj], float)}
    scan = Scan.from_steps(steps, float(summary["control_rate_hz"]))
    found, info = localise(scan, ProbeModel.from_dict(rad["probe"]), injection,
                           cfg or LocaliseConfig(), region_xy=summary.get("polygon_xy"))
    m = match(found, pos[nodes], np.asarray(src["activity_mbq"], float)[nodes],
              np.asarray(src["depth_m"], float)[nodes], rule)
    m["nodes_world"] = pos[nodes].tolist()
    m["fit_background_cps"] = info["background_cps"]
    m["total_counts"] = int(scan.counts.sum())
    return m


def episode_metrics(
    steps: Sequence[Mapping[str, np.ndarray]],
    summary: Mapping[str, Any],
    rule: CoverageRule = CoverageRule(),
    detection: Any = None,
) -> dict[str, Any]:
    """Return the metrics of one episode from its step tensors (in tick order) and its summary.

    With counts, also what localisation found (detection_metrics, `detection` its
    DetectionRule).
    """
    radius = rule.footprint_radius_m or summary["swath_spacing_m"] / 2
    target = float(summary["standoff_target_m"])
    polygon = summary["polygon_xy"]
    planned = np.asarray(summary["planned_hits_xy"], float)
    # the reference: the expert's planned raster (the paper's task); refine passes after it
    # (planned_raster_ticks on) are second looks, some nearer the tissue than the coverage
    # rule's standoff band, and not part of what a scan must cover
    planned = planned[: int(summary.get("planned_raster_ticks", len(planned)))]
    expert_cov = coverage(polygon, covered_area(planned, np.ones(len(planned), bool), radius))
    out: dict[str, Any] = {
        "run": summary["run"],
        "episode": int(summary["episode"]),
        "policy": summary["policy"],
        "scene": summary["scene"],
        "ticks": int(summary["ticks"]),
        "end_reason": summary["end_reason"],
        "expert_coverage": expert_cov,
        "footprint_radius_m": radius,
    }
    for key in ("perturbation", "perturbation_stats", "handoff"):  # the harness's, when it had any
        if isinstance(summary.get(key), dict):
            out[key] = dict(summary[key])
    if not steps:
        out.update(
            coverage=0.0,
            coverage_vs_expert=0.0,
            success=False,
            contacts=0,
            holds=0,
            distance_error_m=float("nan"),
            angle_error_rad=float("nan"),
            mean_standoff_error_m=float("nan"),
            mean_tilt_rad=float("nan"),
            uncounted_share=float("nan"),
            path_length_m=0.0,
            expert_path_length_m=summary["expert_path_length_m"],
            duration_s=0.0,
            time_limit_s=summary["time_limit_s"],
        )
        return out
    hits = np.stack([s["hit_xy"] for s in steps])
    standoff = np.array([float(s["standoff_m"][0]) for s in steps])
    tilt = np.array([float(s["tilt_rad"][0]) for s in steps])
    flags = np.stack([s["flags"] for s in steps]).astype(bool)
    ok = rule.counts(standoff, tilt, target)
    cov = coverage(polygon, covered_area(hits, ok, radius))
    pred = np.stack([s["pred_delta"] for s in steps]).astype(np.float64)
    exp = np.stack([s["expert_delta"] for s in steps])
    pose = np.stack([s["tip_pose_cam"] for s in steps])
    good = np.all(np.isfinite(pred), axis=1)
    dist = distance_error(pred[good], exp[good])
    ang = angle_error(pose[good], pred[good], exp[good])
    tip = np.stack([s["tip_pose_world"][:3] for s in steps])
    contacts = int(flags[:, STEP_FLAGS.index("contact")].sum())
    holds = int(
        sum(flags[:, STEP_FLAGS.index(f)].sum() for f in ("hold_ik", "hold_nan", "hold_error"))
    )
    # Within the limit: the policy itself ended the scan (its learned stop, "done", or the
    # motion rule, "stopped"; not the time limit, not a lost service).
    within = summary["end_reason"] in ("done", "stopped")
    rel = cov / expert_cov if expert_cov > 0 else 0.0
    out.update(
        coverage=cov,
        coverage_vs_expert=rel,
        success=bool(rel >= 0.9 and contacts == 0 and within),
        contacts=contacts,
        holds=holds,
        distance_error_m=float(np.mean(dist)) if len(dist) else float("nan"),
        distance_error_sd_m=float(np.std(dist)) if len(dist) else float("nan"),
        angle_error_rad=float(np.mean(ang)) if len(ang) else float("nan"),
        angle_error_sd_rad=float(np.std(ang)) if len(ang) else float("nan"),
        mean_standoff_error_m=float(np.nanmean(np.abs(standoff - target)))
        if np.isfinite(standoff).any()
        else float("nan"),
        mean_tilt_rad=float(np.nanmean(tilt)) if np.isfinite(tilt).any() else float("nan"),
        # ticks whose look point the coverage does not count (tilted or off the standoff)
        uncounted_share=float(1.0 - ok.mean()),
        path_length_m=path_length_m(tip),
        expert_path_length_m=path_length_m(np.asarray(summary["planned_tip_path_world"])),
        duration_s=float(summary["duration_s"]),
        time_limit_s=float(summary["time_limit_s"]),
    )
    det = detection_metrics(steps, summary, detection)
    if det:
        out.update(det, detection_success=bool(det["all_detectable_found"] and contacts == 0))
    return out


def detection_row(es: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Return a policy's detection figures over the episodes that had counts.

    Detection rate (of nodes above the detection limit), median localisation error of those
    found [mm], false positives per episode, and the share of episodes that found every
    detectable node.
    """
    es = [e for e in es if "nodes_detectable" in e]
    if not es:
        return {}
    detectable = sum(e["nodes_detectable"] for e in es)
    errors = [err for e in es for err, d in zip(e["localisation_errors_mm"], e["detectable"],
                                                strict=True) if d and err is not None]
    lateral = [err for e in es for err, d in zip(e["lateral_errors_mm"], e["detectable"],
                                                 strict=True) if d and err is not None]
    return {
        "detection_episodes": len(es),
        "nodes_detectable": int(detectable),
        "detection_rate": sum(e["detectable_found"] for e in es) / detectable
        if detectable else float("nan"),
        "localisation_error_mm": float(np.median(errors)) if errors else float("nan"),
        "lateral_error_mm": float(np.median(lateral)) if lateral else float("nan"),
        "false_positives_per_episode": float(np.mean([e["false_positives"] for e in es])),
        "detection_success_rate": float(np.mean([e["detection_success"] for e in es])),
    }


def policy_rows(episodes: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Return one row per policy: means over its episodes, and how many ended each way.

    Reports print cm and degrees; the end counts are END_COUNTS.
    """
    rows = []
    for policy in sorted({e["policy"] for e in episodes}, key=_policy_order):
        es = [e for e in episodes if e["policy"] == policy]

        def mean(key, es=es):
            v = np.array([e.get(key, np.nan) for e in es], float)
            return float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")

        rows.append(
            {
                "policy": policy,
                "episodes": len(es),
                "success_rate": float(np.mean([e["success"] for e in es])),
                "coverage_pct": 100 * mean("coverage"),
                "coverage_vs_expert_pct": 100 * mean("coverage_vs_expert"),
                "distance_error_cm": 100 * mean("distance_error_m"),
                "angle_error_deg": math.degrees(mean("angle_error_rad")),
                "standoff_error_mm": 1000 * mean("mean_standoff_error_m"),
                "tilt_deg": math.degrees(mean("mean_tilt_rad")),
                "uncounted_pct": 100 * mean("uncounted_share"),
                "path_length_cm": 100 * mean("path_length_m"),
                "expert_path_length_cm": 100 * mean("expert_path_length_m"),
                "duration_s": mean("duration_s"),
                "contacts": int(sum(e["contacts"] for e in es)),
                "holds": int(sum(e["holds"] for e in es)),
                **end_counts([e["end_reason"] for e in es]),
                **detection_row(es),
            }
        )
    return rows


def _policy_order(name: str) -> tuple[int, str]:
    return ({"service": 0, "expert": 1, "zero": 2}.get(name, 3), name)
