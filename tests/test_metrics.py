"""Closed-loop metrics on hand-made telemetry with known answers."""

import math

import numpy as np
import pytest
from shapely.geometry import Polygon

from gammapilot.client.metrics import (
    CoverageRule,
    coverage,
    covered_area,
    episode_metrics,
    path_length_m,
    policy_rows,
)

SQUARE = [(0, 0), (0.04, 0), (0.04, 0.04), (0, 0.04), (0, 0)]


def steps_along(xs, y, standoff=0.03, tilt=0.0, pred=None, contact=False):
    out = []
    for i, x in enumerate(xs):
        pd = np.zeros(7, np.float32) if pred is None else pred
        out.append(
            {
                "tick": np.array([i]),
                "time_s": np.array([0.1 * i]),
                "tip_pose_world": np.array([x, y, standoff, 0, 1, 0, 0.0]),
                "tip_pose_cam": np.array([0, 0, 0.1, 1, 0, 0, 0.0]),
                "pred_delta": pd,
                "expert_delta": np.array([0.01, 0, 0, 0, 0, 0, 0.0]),
                "standoff_m": np.array([standoff]),
                "tilt_rad": np.array([tilt]),
                "hit_xy": np.array([x, y]),
                "flags": np.array([0, 0, 0, int(contact), 0, 0, 0], np.uint8),
            }
        )
    return out


def summary(policy="service", **kw):
    planned = [[x, 0.02] for x in np.linspace(0, 0.04, 41)]
    return {
        "run": "r",
        "episode": 0,
        "policy": policy,
        "scene": "s",
        "ticks": 41,
        "end_reason": "stopped",
        "polygon_xy": SQUARE,
        "planned_hits_xy": planned,
        "planned_tip_path_world": [[x, 0.02, 0.03] for x in np.linspace(0, 0.04, 41)],
        "expert_path_length_m": 0.04,
        "standoff_target_m": 0.03,
        "swath_spacing_m": 0.02,
        "duration_s": 4.1,
        "time_limit_s": 8.2,
        "control_rate_hz": 10.0,
        **kw,
    }


def test_covered_area_of_a_line_is_a_stadium():
    area = covered_area(np.array([[0, 0], [0.04, 0]]), np.array([True, True]), 0.01)
    assert area.area == pytest.approx(0.04 * 0.02 + math.pi * 0.01**2, rel=1e-3)


def test_a_pass_through_the_middle_covers_the_band_and_matches_the_expert():
    m = episode_metrics(steps_along(np.linspace(0, 0.04, 41), 0.02), summary())
    assert m["coverage"] == pytest.approx(0.5, abs=0.01)  # a 2 cm band of a 4 cm square
    assert m["expert_coverage"] == pytest.approx(0.5, abs=0.01)
    assert m["coverage_vs_expert"] == pytest.approx(1.0, abs=0.01)
    assert m["success"] and m["contacts"] == 0
    assert m["path_length_m"] == pytest.approx(0.04)
    assert m["distance_error_m"] == pytest.approx(0.01)


def test_ticks_out_of_standoff_or_tilted_do_not_count():
    far = episode_metrics(steps_along(np.linspace(0, 0.04, 41), 0.02, standoff=0.045), summary())
    assert far["coverage"] == 0.0 and not far["success"]
    tilted = episode_metrics(
        steps_along(np.linspace(0, 0.04, 41), 0.02, tilt=math.radians(20)), summary()
    )
    assert tilted["coverage"] == 0.0
    assert far["uncounted_share"] == tilted["uncounted_share"] == 1.0
    # half the ticks tilted: half uncounted, and the policy row says it in percent
    half = steps_along(np.linspace(0, 0.04, 40), 0.02)
    for s in half[20:]:
        s["tilt_rad"] = np.array([math.radians(20)])
    m = episode_metrics(half, summary())
    assert m["uncounted_share"] == pytest.approx(0.5)
    assert policy_rows([m])[0]["uncounted_pct"] == pytest.approx(50.0)


def test_contact_fails_the_episode_and_footprint_option_applies():
    m = episode_metrics(steps_along(np.linspace(0, 0.04, 41), 0.02, contact=True), summary())
    assert m["contacts"] == 41 and not m["success"]
    wide = episode_metrics(
        steps_along(np.linspace(0, 0.04, 41), 0.02),
        summary(),
        CoverageRule(footprint_radius_m=0.02),
    )
    assert wide["coverage"] == pytest.approx(1.0, abs=0.01)


def test_standing_still_covers_only_the_start_disc():
    m = episode_metrics(steps_along([0.0] * 5, 0.02), summary(policy="zero"))
    disc_in_square = math.pi * 0.01**2 / 2  # half the disc lies inside
    assert m["coverage"] == pytest.approx(disc_in_square / 0.04**2, rel=0.02)
    assert not m["success"]


def test_policy_rows_order_and_units():
    eps = [
        episode_metrics(steps_along(np.linspace(0, 0.04, 41), 0.02), summary(p))
        for p in ("zero", "expert", "service")
    ]
    rows = policy_rows(eps)
    assert [r["policy"] for r in rows] == ["service", "expert", "zero"]
    assert rows[0]["distance_error_cm"] == pytest.approx(1.0)
    assert rows[0]["coverage_pct"] == pytest.approx(50, abs=1)


def test_policy_rows_count_how_episodes_ended():
    steps = steps_along(np.linspace(0, 0.04, 41), 0.02)
    ends = ["done", "done", "stopped", "time_limit", "service_lost: no reply in 2.0 s"]
    rows = policy_rows([episode_metrics(steps, summary(end_reason=r)) for r in ends])
    (row,) = rows
    assert (row["ends_done"], row["ends_stopped"], row["ends_time_limit"], row["ends_lost"]) == (
        2, 1, 1, 1)
    assert row["success_rate"] == pytest.approx(3 / 5)  # done and stopped both end the scan


def test_coverage_and_path_helpers():
    assert coverage(SQUARE, Polygon(SQUARE)) == pytest.approx(1.0)
    assert path_length_m(np.array([[0, 0], [0.03, 0.04], [np.nan, 0]])) == pytest.approx(0.05)


def test_an_episode_that_runs_into_the_time_limit_is_not_a_success():
    m = episode_metrics(
        steps_along(np.linspace(0, 0.04, 41), 0.02),
        summary(end_reason="time_limit", duration_s=8.2),
    )
    assert m["coverage_vs_expert"] == pytest.approx(1.0, abs=0.01) and not m["success"]


def _collector(tmp_path, grace_s=2.0):
    from gammapilot.client.metrics_client import Collector, MetricsConfig

    return Collector(MetricsConfig(out_dir=str(tmp_path), video=False, grace_s=grace_s))


def _encoded_steps(n):
    from gammapilot.contract.telemetry import encode_step

    out = []
    for s in steps_along(np.linspace(0, 0.04, n), 0.02):
        s = {**s, "K": np.eye(3), "T_world_cam": np.eye(4)}
        s["tick"] = s["tick"].astype(np.int64)
        out.append(encode_step(s, "r", 0, "service"))
    return out


def test_a_summary_that_overtakes_its_last_steps_waits_for_them(tmp_path):
    from gammapilot.contract.telemetry import encode_summary

    c = _collector(tmp_path)
    steps = _encoded_steps(41)
    for p in steps[:39]:
        c.on_message("step", p)
    c.on_message("summary", encode_summary(summary()))  # overtook ticks 39 and 40
    assert c.flush(now=0.0) == [] and not c.episodes
    for p in steps[39:]:
        c.on_message("step", p)
    (m,) = c.flush()
    assert m["ticks_received"] == 41 and c.late_steps == 0
    assert (tmp_path / "r-service-ep0.png").stat().st_size > 1000


@pytest.mark.parametrize("pictures", ["failed", "none"])
def test_pictures_failed_draws_only_the_episodes_that_did_not_succeed(tmp_path, pictures):
    from gammapilot.client.metrics_client import Collector, MetricsConfig
    from gammapilot.contract.telemetry import encode_step, encode_summary

    c = Collector(MetricsConfig(out_dir=str(tmp_path), video=False, pictures=pictures))
    for ep, end in ((0, "stopped"), (1, "time_limit")):
        for s in steps_along(np.linspace(0, 0.04, 41), 0.02):
            s = {**s, "K": np.eye(3), "T_world_cam": np.eye(4), "tick": s["tick"].astype(
                np.int64)}
            c.on_message("step", encode_step(s, "r", ep, "service"))
        c.on_message("summary", encode_summary(summary(episode=ep, end_reason=end)))
    ok, failed = sorted(c.flush(), key=lambda m: m["episode"])
    assert ok["success"] and not failed["success"]
    assert ok["picture"] is None and not (tmp_path / "r-service-ep0.png").exists()
    if pictures == "failed":
        assert failed["picture"] == "r-service-ep1.png"
        assert (tmp_path / "r-service-ep1.png").stat().st_size > 1000
    else:
        assert failed["picture"] is None and not list(tmp_path.glob("*.png"))
    with pytest.raises(ValueError, match="pictures: one of all, failed, none"):
        MetricsConfig(pictures="some")


def test_a_lost_step_is_scored_after_the_grace_time_and_late_ones_are_counted(tmp_path):
    from gammapilot.contract.telemetry import encode_summary

    c = _collector(tmp_path, grace_s=1.0)
    steps = _encoded_steps(41)
    for p in steps[:40]:
        c.on_message("step", p)
    c.on_summary(encode_summary(summary()), now=100.0)
    assert c.flush(now=100.5) == []
    (m,) = c.flush(now=101.0)
    assert m["ticks_received"] == 40 and m["ticks"] == 41
    c.on_message("step", steps[40])
    assert c.late_steps == 1 and not c.steps and c.flush(force=True) == []


def test_invented_episodes_and_duplicate_summaries_are_bounded_and_counted(tmp_path):
    from gammapilot.client.metrics_client import Collector, MetricsConfig
    from gammapilot.contract.telemetry import encode_step, encode_summary

    c = Collector(MetricsConfig(out_dir=str(tmp_path), video=False, max_open_episodes=2,
                                max_steps_per_episode=3))
    step = _encoded_steps(1)[0]
    tensors = steps_along([0.0], 0.02)[0]
    tensors = {**tensors, "tick": tensors["tick"].astype(np.int64), "K": np.eye(3),
               "T_world_cam": np.eye(4)}
    for _ in range(4):  # episode 0: the fourth step is one too many
        c.on_message("step", step)
    for ep in (1, 2):  # the third open episode is one too many
        c.on_message("step", encode_step(tensors, "r", ep, "service"))
    assert c.dropped_steps == 2 and len(c.steps) == 2 and len(c.steps[("r", "service", 0)]) == 3
    c.on_message("summary", encode_summary(summary(ticks=3)))
    c.on_message("summary", encode_summary(summary(ticks=3)))  # the same episode again
    assert c.duplicate_summaries == 1
    assert len(c.flush()) == 1 and c.flush(force=True) == []


def test_the_expert_reference_is_its_planned_raster_not_its_refine_passes():
    """A refine pass after the raster (planned_raster_ticks on) nearer the tissue than the
    coverage rule's band covers nothing the executed scan can count; the reference is the
    raster's coverage, so the executed raster matches it."""
    raster = [[x, 0.02] for x in np.linspace(0, 0.04, 41)]
    passes = [[0.02, y] for y in np.linspace(0.0, 0.04, 41)]  # across: another band
    executed = steps_along(np.linspace(0, 0.04, 41), 0.02) + [
        {**s, "hit_xy": np.array([0.02, y])}
        for s, y in zip(steps_along(np.full(41, 0.02), 0.0, standoff=0.015),
                        np.linspace(0.0, 0.04, 41), strict=True)]
    both = summary(planned_hits_xy=raster + passes, ticks=82, planned_raster_ticks=41)
    whole = episode_metrics(executed, both)
    assert whole["expert_coverage"] == pytest.approx(0.5, abs=0.01)
    assert whole["coverage_vs_expert"] == pytest.approx(1.0, abs=0.01) and whole["success"]
    assert whole["uncounted_share"] == pytest.approx(0.5)
    # without the marker the whole plan is the reference (a plan with no refine passes)
    old = episode_metrics(executed, {**both, "planned_raster_ticks": 82})
    assert old["expert_coverage"] > 0.6 and not old["success"]
