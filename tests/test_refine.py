"""The count-aware refine moves: a node one raster line leaves open gets a crossing pass over
its estimate, planned on the tissue after the raster, and the second line of sight decides it."""

import numpy as np
import pytest

from gammapilot.client.gamma import ProbeModel
from gammapilot.client.localise import LocaliseConfig, Scan, localise, position_bound
from gammapilot.sim_harness.expert import ExpertConfig, ScanPlane, plan_path
from gammapilot.sim_harness.refine import (
    RefineConfig,
    extension,
    joined,
    open_candidates,
    refine,
)

PROBE = ProbeModel()
EXPERT = ExpertConfig()
PLANE = ScanPlane(np.zeros(2), np.array([1.0, 0.0]), np.array([0.0, 1.0]))  # u = x, v = y
HEADING = np.array([1.0, 0.0, 0.0])


class Flat:
    """Flat tissue at z = 0, `half_m` wide around the origin in x and y."""

    def __init__(self, half_m: float = 0.1):
        self.half_m = half_m

    def project_down(self, xy):
        xy = np.asarray(xy, float)
        hit = np.all(np.abs(xy) <= self.half_m, axis=1)
        return (np.column_stack([xy, np.zeros(len(xy))]), np.tile([0, 0, 1.0], (len(xy), 1)),
                hit)


def raster(surface=None):
    """One raster line along x at y = 0, 6 cm: what a thin target area gets."""
    return plan_path(np.array([[-0.03, 0.0], [0.03, 0.0]]), PLANE, surface or Flat(), EXPERT,
                     HEADING)


def counted(planned, node, activity=2.0, seed=0) -> Scan:
    """The scan of a probe following `planned` over a node at `node`, counts drawn from the
    model (background 2 cps) with the exact tissue path."""
    face = planned.pose_world[:, :3]
    axis = np.tile([0, 0, -1.0], (len(face), 1))
    node = np.asarray(node, float)
    r = np.linalg.norm(face - node, axis=1)
    path = -node[2] * r / (face[:, 2] - node[2])
    rate = 2.0 + activity * PROBE.unit_rate_cps(face, axis, node[None], path[:, None])[:, 0]
    counts = np.random.default_rng(seed).poisson(rate * 0.1)
    return Scan(face, axis, planned.surface_world, counts, 0.1)


def test_a_crossing_pass_runs_across_the_raster_through_the_target_after_it():
    planned = raster()
    target = np.array([0.01, 0.008])
    ext = extension(planned, PLANE, Flat(), [target], RefineConfig(cross_half_m=0.02), EXPERT,
                    HEADING)
    dt = 1 / EXPERT.control_rate_hz
    assert ext.time_s[0] == pytest.approx(planned.time_s[-1] + dt)
    assert np.all(np.diff(ext.time_s) > 0)
    surf = ext.surface_world[:, :2]
    # the pass spans 2 cm to each side of the target, across the raster (along y)
    on_pass = np.abs(surf[:, 0] - target[0]) < 1e-6
    assert np.ptp(surf[on_pass, 1]) == pytest.approx(0.04, abs=1e-3)
    assert np.min(np.linalg.norm(surf - target, axis=1)) < 0.001
    # at the standoff, pointing down, sign-continuous with the raster
    assert np.allclose(ext.pose_world[:, 2], EXPERT.standoff_m, atol=1e-9)
    q = np.concatenate([planned.pose_world[-1:, 3:], ext.pose_world[:, 3:]])
    assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0)
    whole = joined(planned, ext)
    assert len(whole.time_s) == len(planned.time_s) + len(ext.time_s)


def test_a_dwell_holds_over_the_target_and_a_pass_off_the_tissue_is_shortened_or_dropped():
    planned = raster()
    target = np.array([0.0, 0.005])
    dwell = extension(planned, PLANE, Flat(), [target], RefineConfig(move="dwell", dwell_s=2.0),
                      EXPERT, HEADING)
    tail = dwell.surface_world[-21:, :2]
    assert np.allclose(tail, target, atol=1e-9)  # 2 s at 10 Hz, and the tick that arrived
    narrow = Flat(0.04)  # the tissue ends 4 cm out: a 2 cm pass at y = 0.025 leaves it
    two = RefineConfig(cross_half_m=0.02)
    shortened = extension(planned, PLANE, narrow, [np.array([0.0, 0.025])], two, EXPERT,
                          HEADING)
    surf = shortened.surface_world[:, :2]
    assert np.ptp(surf[np.abs(surf[:, 0]) < 1e-6, 1]) == pytest.approx(0.02, abs=1e-3)
    assert extension(planned, PLANE, narrow, [np.array([0.0, 0.039])], two, EXPERT,
                     HEADING) is None
    assert extension(planned, PLANE, Flat(), [], RefineConfig(), EXPERT, HEADING) is None


def test_the_second_line_of_sight_decides_a_node_one_raster_line_leaves_open():
    node = np.array([0.008, 0.009, -0.012])  # 9 mm beside the line, 1.2 cm deep
    planned = raster()
    line = counted(planned, node)
    cfg = RefineConfig()
    targets = open_candidates(line, PROBE, None, None, LocaliseConfig().threshold, cfg)
    assert len(targets) == 1  # found, but where beside the line is open
    (before,), _ = localise(line, PROBE)
    ext = extension(planned, PLANE, Flat(), targets, cfg, EXPERT, HEADING)
    both = counted(joined(planned, ext), node)
    (after,), _ = localise(both, PROBE)
    assert after.ambiguity_m < 0.5 * before.ambiguity_m, (before.ambiguity_m, after.ambiguity_m)
    assert np.linalg.norm(after.position - node) < 0.004
    assert np.linalg.norm(after.position - node) < np.linalg.norm(before.position - node)


def test_refine_looks_again_until_nothing_is_open():
    node = np.array([0.008, 0.009, -0.012])
    planned = raster()
    cfg = RefineConfig(rounds=3)
    path, scan, moves = refine(planned, counted(planned, node, seed=1),
                               lambda p: counted(p, node, seed=2), PLANE, Flat(), PROBE, None,
                               None, LocaliseConfig().threshold, cfg, EXPERT, HEADING)
    assert moves == [1]  # one crossing pass decides it: no second round
    assert len(scan.counts) == len(path.time_s) > len(planned.time_s)
    (found,), _ = localise(scan, PROBE)
    assert np.linalg.norm(found.position - node) < 0.004
    same, _, none = refine(planned, counted(planned, node), None, PLANE, Flat(), PROBE, None,
                           None, 25.0, RefineConfig(move="none"), EXPERT, HEADING)
    assert same is planned and none == []


def test_the_commands_offer_the_moves_the_planner_knows():
    from gammapilot.sim_harness.generate_cli import REFINE_MOVES
    from gammapilot.sim_harness.refine import MOVES

    assert REFINE_MOVES == MOVES


def test_bad_settings_are_refused_by_name():
    with pytest.raises(ValueError, match="move: one of none, cross, dwell"):
        RefineConfig(move="spiral")
    with pytest.raises(ValueError, match="cross_half_m"):
        RefineConfig(cross_half_m=0)


def three_lines():
    """Three raster lines 1 cm apart across the node: what a wide target area gets."""
    return plan_path(np.array([[-0.03, 0.0], [0.03, 0.0], [0.03, 0.01], [-0.03, 0.01],
                               [-0.03, 0.02], [0.03, 0.02]]), PLANE, Flat(), EXPERT, HEADING)


def test_the_gain_planner_looks_again_where_one_line_leaves_a_node_open_not_where_three_decide():
    from gammapilot.sim_harness.refine import gain_extension

    node = np.array([0.008, 0.009, -0.012])
    cfg = RefineConfig(move="gain", gain_options=("cross",))
    planned = raster()
    line = counted(planned, node)
    (before,), _ = localise(line, PROBE)
    ext, moves = gain_extension(planned, line, PLANE, Flat(), PROBE, None, None, cfg, EXPERT,
                                HEADING)
    assert moves == 1
    # a pass at least as wide as where the node may be (its ambiguity, ~2 cm to the side)
    surf = ext.surface_world[:, :2]
    across = surf[np.abs(surf[:, 0] - surf[-1, 0]) < 1e-6, 1]
    assert np.ptp(across) >= 2 * min(before.ambiguity_m, max(cfg.reaches_m)) - 1e-3
    (after,), _ = localise(counted(joined(planned, ext), node), PROBE)
    assert np.linalg.norm(after.position - node) < 0.004
    for activity in (1.0, 4.0):  # three lines: the node is decided, no move is worth its time
        wide = three_lines()
        assert gain_extension(wide, counted(wide, node, activity), PLANE, Flat(), PROBE, None,
                              None, cfg, EXPERT, HEADING) == (None, 0)


def test_refine_settings_from_the_command_line_are_set_by_kind_and_refused_by_name():
    from gammapilot.common.settings import parse_set
    from gammapilot.sim_harness.refine import with_settings

    cfg = with_settings(RefineConfig(move="gain"), parse_set([
        'gain_options=["near","along"]', "reaches_m=[1,2]", "search_passes=0",
        "transit_speed_m_s=0.03", "decide_lr=100"]))
    assert cfg.gain_options == ("near", "along") and cfg.reaches_m == (1.0, 2.0)
    assert cfg.search_passes == 0 and cfg.transit_speed_m_s == 0.03 and cfg.decide_lr == 100
    assert cfg.move == "gain"
    for item, message in [("searches=1", "searches: no such refine setting"),
                          ('move="cross"', "move: the move is --refine's"),
                          ("search_passes=1.5", "search_passes: expected a whole number"),
                          ('reaches_m=[0.01,"a"]', r"reaches_m\[1\]: expected a number"),
                          ("gain_options=3", "gain_options: expected a list"),
                          ("tilt_deg=60", "0 < tilt_deg <= 45")]:
        with pytest.raises(ValueError, match=message):
            with_settings(RefineConfig(move="gain"), parse_set([item]))


def test_a_decided_candidate_gets_no_move_an_undecided_one_does():
    from gammapilot.sim_harness.refine import gain_extension

    wide = three_lines()  # a node 2 cm deep under them: clearly there, its place known
    scan = counted(wide, np.array([0.01, 0.005, -0.02]), activity=2.0)
    (f,), _ = localise(scan, PROBE)
    assert f.lr > 100 and f.ambiguity_m <= RefineConfig().decide_ambiguity_m
    weigh = RefineConfig(move="gain", search_passes=0)
    decide = RefineConfig(move="gain", search_passes=0, decide_lr=100)
    args = (PLANE, Flat(), PROBE, None, None)
    # its place to a millimetre is worth a near pass's time to the weighing; not once decided
    assert gain_extension(wide, scan, *args, weigh, EXPERT, HEADING)[1] == 1
    assert gain_extension(wide, scan, *args, decide, EXPERT, HEADING) == (None, 0)
    # beside one line a node stays open (its ambiguity): it is looked at whatever decide_lr
    planned = raster()
    line = counted(planned, np.array([0.008, 0.009, -0.012]))
    (f,), _ = localise(line, PROBE)
    assert f.lr > 100 and f.ambiguity_m > decide.decide_ambiguity_m
    assert gain_extension(planned, line, *args, decide, EXPERT, HEADING)[1] == 1


def test_the_moves_end_within_the_time_budget():
    from gammapilot.sim_harness.refine import gain_extension

    planned = raster()  # 6 s of raster; a node beside it that one line leaves open
    line = counted(planned, np.array([0.008, 0.009, -0.012]))
    args = (PLANE, Flat(), PROBE, None, None)
    free, n_free = gain_extension(planned, line, *args, RefineConfig(move="gain"), EXPERT,
                                  HEADING)
    raster_s, free_s = len(planned.time_s) * 0.1, len(free.time_s) * 0.1
    assert n_free == 1 and raster_s < free_s < 2 * raster_s  # a near pass of 8.1 s
    for budget_x, moves in ((1.2, 0), (2.0, 0), (3.0, 1)):  # 1.2 and 6.1 s: it does not fit
        ext, n = gain_extension(planned, line, *args, RefineConfig(move="gain", budget_x=budget_x),
                                EXPERT, HEADING)
        took = 0.0 if ext is None else len(ext.time_s) * 0.1
        assert n == moves and took <= (budget_x - 1) * raster_s + 1e-9, (budget_x, took)
    with pytest.raises(ValueError, match="budget_x 0"):
        RefineConfig(move="gain", budget_x=0.5)


def test_the_gain_planners_threshold_and_options_are_checked():
    with pytest.raises(ValueError, match="min_gain_nats"):
        RefineConfig(move="gain", min_gain_nats=-1)
    with pytest.raises(ValueError, match="reaches_m"):
        RefineConfig(move="gain", reaches_m=())
    with pytest.raises(ValueError, match="gain_options"):
        RefineConfig(move="gain", gain_options=("spiral",))


def test_a_near_pass_goes_down_along_the_normal_passes_nearer_and_comes_back_up():
    from gammapilot.sim_harness.refine import _across, _leg

    cfg = RefineConfig(move="gain")
    planned = raster()
    at = planned.surface_world[-1, :2]
    dt = 1 / EXPERT.control_rate_hz
    near = _leg(at, np.array([0.0, 0.005]), "near", 0.02, PLANE, Flat(), EXPERT, HEADING,
                _across(0.0), None, cfg.near_standoff_m)
    times, pose, surf, _ = near
    z = pose[:, 2]
    # straight down at the raster's end, never faster than the expert's speed, then the pass
    # across (along y) at the near standoff
    assert z[0] < EXPERT.standoff_m and np.allclose(pose[z > cfg.near_standoff_m + 1e-9, :2], at)
    step = np.linalg.norm(np.diff(np.vstack([planned.pose_world[-1:, :3], pose[:, :3]]), axis=0),
                          axis=1)
    assert step.max() <= EXPERT.speed_m_s * dt * (1 + 1e-6)
    assert np.all(np.diff(times) > 0)
    low = np.isclose(z, cfg.near_standoff_m)
    on_pass = low & (np.abs(surf[:, 0]) < 1e-6)
    assert np.ptp(surf[on_pass, 1]) == pytest.approx(0.04, abs=1e-3)
    assert z.min() == pytest.approx(cfg.near_standoff_m)
    # a pass along the raster's lines (along x) at the near standoff
    along = _leg(at, np.array([0.0, 0.005]), "along", 0.02, PLANE, Flat(), EXPERT, HEADING,
                 _across(0.0), cfg.near_standoff_m, cfg.near_standoff_m)
    assert np.allclose(along[1][:, 2], cfg.near_standoff_m)  # already down: no descent
    s = along[2][np.isclose(along[2][:, 1], 0.005), 0]
    assert np.ptp(s) == pytest.approx(0.04, abs=1e-3)
    # from the near standoff a move at the scan's goes back up first
    up = _leg(along[2][-1, :2], np.array([0.01, 0.0]), "cross", 0.01, PLANE, Flat(), EXPERT,
              HEADING, _across(0.0), cfg.near_standoff_m, cfg.near_standoff_m)
    assert up[1][0, 2] > cfg.near_standoff_m and np.isclose(up[1][-1, 2], EXPERT.standoff_m)
    assert np.all(np.diff(up[1][:, 2]) >= -1e-12)


def test_the_gain_planner_takes_near_passes_where_they_tell_more_and_they_decide_the_node():
    from gammapilot.sim_harness.refine import gain_extension

    node = np.array([0.008, 0.009, -0.012])
    planned = raster()
    line = counted(planned, node)
    far = RefineConfig(move="gain", gain_options=("cross",))
    near = RefineConfig(move="gain")  # the default weighs the near passes too
    ext_far, _ = gain_extension(planned, line, PLANE, Flat(), PROBE, None, None, far, EXPERT,
                                HEADING)
    ext, moves = gain_extension(planned, line, PLANE, Flat(), PROBE, None, None, near, EXPERT,
                                HEADING)
    assert moves == 1
    assert ext.pose_world[:, 2].min() == pytest.approx(near.near_standoff_m)
    bounds = []  # the Cramer-Rao bound's 3-D RMS on the node from the whole scan
    for e in (ext_far, ext):
        scan = counted(joined(planned, e), node, seed=3)
        cov = position_bound(scan, PROBE, node[None], np.array([2.0]),
                             np.full((1, len(scan.counts)), scan.dt), np.array([2.0]))
        bounds.append(float(np.sqrt(np.trace(cov[0]))))
    (after,), _ = localise(scan, PROBE)
    assert np.linalg.norm(after.position - node) < 0.004
    assert bounds[1] < 0.8 * bounds[0], bounds


def test_a_near_standoff_inside_the_safety_filters_is_refused():
    with pytest.raises(ValueError, match=r"near_standoff_m: at least the safety filter.s 0\.01 m"):
        RefineConfig(move="gain", near_standoff_m=0.005)


def test_the_search_passes_over_where_one_line_would_not_see_a_node_at_the_detection_limit():
    """Beside the injection site's tail a single line cannot tell a faint node from it: the
    search passes nearer the tissue over those points and leaves far fewer of them blind."""
    from gammapilot.client.localise import DetectionRule, LocaliseConfig, _candidates, _region
    from gammapilot.sim_harness.refine import _amplitude_information, _expected_lr, gain_extension

    site = np.array([0.04, 0.0, -0.01])  # 1 cm beyond the line's end, 50 MBq
    injection = {"position": site, "surface": np.array([0.04, 0.0, 0.0]),
                 "normal": np.array([0.0, 0.0, 1.0])}
    area = [(-0.03, -0.012), (0.03, -0.012), (0.03, 0.012), (-0.03, 0.012)]
    cfg = RefineConfig(move="gain")  # one search pass by default
    planned = raster()
    scan = counted(planned, site, activity=50.0)  # the site and background, no node
    args = (PLANE, Flat(), PROBE, injection, area)
    assert gain_extension(planned, scan, *args, RefineConfig(move="gain", search_passes=0),
                          EXPERT, HEADING) == (None, 0)  # nothing open, no search: nothing to do
    ext, moves = gain_extension(planned, scan, *args, cfg, EXPERT, HEADING)
    assert moves == 1
    low = np.isclose(ext.pose_world[:, 2], cfg.near_standoff_m)
    assert low.sum() > 15 and np.ptp(ext.surface_world[low, 0]) > 0.015  # along the line
    assert np.ptp(ext.surface_world[low, 1]) < 1e-6
    rule = DetectionRule()
    pts = _candidates(scan, LocaliseConfig(depths_m=(rule.max_depth_m,)),
                      _region(area, LocaliseConfig()))

    def blind(sc):
        info = _amplitude_information(sc, PROBE, injection, [2.0, 50.0], pts,
                                      rule.min_activity_mbq)
        return int((_expected_lr(info) < cfg.search_lr).sum())

    whole = counted(joined(planned, ext), site, activity=50.0)
    assert blind(scan) >= 10 and blind(whole) < 0.5 * blind(scan), (blind(scan), blind(whole))
    # search_min_share: no search where less of the area than that is blind
    share = blind(scan) / len(pts)
    assert 0.1 < share < 0.95, share
    for min_share, passes in ((share - 0.05, 1), (share + 0.05, 0)):
        got = gain_extension(planned, scan, *args, RefineConfig(move="gain",
                             search_min_share=min_share), EXPERT, HEADING)
        assert got[1] == passes, (min_share, got[1])
    with pytest.raises(ValueError, match="search_min_share"):
        RefineConfig(move="gain", search_min_share=1.0)
    # three lines see the whole area: no search
    wide = three_lines()
    area3 = [(-0.03, -0.002), (0.03, -0.002), (0.03, 0.022), (-0.03, 0.022)]
    assert gain_extension(wide, counted(wide, np.zeros(3), activity=0.0), PLANE, Flat(), PROBE,
                          None, area3, cfg, EXPERT, HEADING) == (None, 0)


def test_the_moves_between_passes_go_at_the_transit_speed_and_the_pass_at_the_experts():
    from gammapilot.sim_harness.refine import _across, _leg

    planned = raster()
    at = planned.surface_world[-1, :2]  # (0.03, 0): the pass across x = 0 starts 3 cm away
    dt = 1 / EXPERT.control_rate_hz
    args = (at, np.array([0.0, 0.005]), "near", 0.02, PLANE, Flat(), EXPERT, HEADING,
            _across(0.0), None, 0.015)
    slow, fast = _leg(*args), _leg(*args, 0.03)
    assert fast[0][-1] < slow[0][-1] - 2.0  # 3 cm of transit and 1.5 cm down, 3x as fast
    for times, pose, surf, _ in (slow, fast):
        assert np.all(np.diff(times) > 0)
        on_pass = np.isclose(pose[:, 2], 0.015) & (np.abs(surf[:, 0]) < 1e-6)
        step = np.linalg.norm(np.diff(pose[on_pass, :3], axis=0), axis=1)
        assert step.max() <= EXPERT.speed_m_s * dt * (1 + 1e-6)  # the pass at 1 cm/s
        assert np.ptp(surf[on_pass, 1]) == pytest.approx(0.04, abs=1e-3)
    steps = np.linalg.norm(np.diff(fast[1][:, :3], axis=0), axis=1)
    assert steps.max() <= 0.03 * dt * (1 + 1e-6) and steps.max() > 2 * EXPERT.speed_m_s * dt


def test_a_quicker_pass_is_taken_where_it_tells_as_much_per_second():
    """Weighed at 1 and 3 cm/s, the near pass over a node beside one line goes at 3 cm/s (and
    the moves to it): a shorter scan, the node still placed within 4 mm."""
    from gammapilot.sim_harness.refine import gain_extension

    node = np.array([0.008, 0.009, -0.012])
    planned = raster()
    line = counted(planned, node)
    dt = 1 / EXPERT.control_rate_hz
    took = {}
    for speeds in ((0.0,), (0.0, 0.03)):
        cfg = RefineConfig(move="gain", search_passes=0, pass_speeds_m_s=speeds)
        ext, moves = gain_extension(planned, line, PLANE, Flat(), PROBE, None, None, cfg,
                                    EXPERT, HEADING)
        assert moves == 1
        steps = np.linalg.norm(np.diff(ext.pose_world[:, :3], axis=0), axis=1)
        took[speeds] = (float(ext.time_s[-1] - planned.time_s[-1]), steps.max())
        (after,), _ = localise(counted(joined(planned, ext), node), PROBE)
        assert np.linalg.norm(after.position - node) < 0.004, speeds
    (slow_s, slow_step), (fast_s, fast_step) = took[(0.0,)], took[(0.0, 0.03)]
    assert slow_step <= EXPERT.speed_m_s * dt * (1 + 1e-6)
    assert fast_step > 2 * EXPERT.speed_m_s * dt
    assert fast_step <= 0.03 * dt * (1 + 1e-6)
    assert fast_s < 0.6 * slow_s, took
    for bad in ((0.01, -0.01), ()):
        with pytest.raises(ValueError, match=r"pass_speeds_m_s \(at least one\) >= 0"):
            RefineConfig(move="gain", pass_speeds_m_s=bad)


def test_a_tilted_pass_crosses_there_and_back_tilted_to_either_side_turning_at_the_rate():
    from gammapilot.client.gamma import probe_axis
    from gammapilot.sim_harness.refine import _across, _leg

    cfg = RefineConfig(move="gain", gain_options=("tilt",))
    planned = raster()
    times, pose, surf, _ = _leg(planned.surface_world[-1, :2], np.array([0.0, 0.005]), "tilt",
                                0.02, PLANE, Flat(), EXPERT, HEADING, _across(0.0), None,
                                cfg.near_standoff_m, 0.0, cfg.tilt_deg)
    axis = probe_axis(pose)
    tilt = np.degrees(np.arccos(np.clip(-axis[:, 2], -1.0, 1.0)))
    assert tilt.max() == pytest.approx(cfg.tilt_deg, abs=0.1)
    # the pass runs along y over x = 0; tilted about it, toward -x one way and +x the other
    full = tilt > cfg.tilt_deg - 0.1
    assert np.ptp(surf[full, 1]) == pytest.approx(0.04, abs=1e-3)
    assert axis[full, 0].min() < -0.49 and axis[full, 0].max() > 0.49
    assert tilt[-1] < 1e-6  # upright again at the end
    # always the scan's standoff from the point it points at; never turning faster than the
    # expert's angular rate
    assert np.allclose(np.linalg.norm(pose[:, :3] - surf, axis=1), EXPERT.standoff_m)
    dq = 2 * np.arccos(np.clip(np.abs(np.sum(pose[1:, 3:] * pose[:-1, 3:], axis=1)), 0, 1))
    dt = 1 / EXPERT.control_rate_hz
    assert dq.max() <= EXPERT.max_angular_rate_rad_s * dt * (1 + 1e-6)
    assert np.all(np.diff(times) > 0)
    with pytest.raises(ValueError, match="tilt_deg"):
        RefineConfig(move="gain", tilt_deg=60)
