"""Localisation from counts: the maximum-likelihood fit finds a node under a raster scan of a
flat tissue within millimetres, finds nothing in background alone, and the matching counts
found, missed and false nodes."""

import numpy as np
import pytest

from gammapilot.client.gamma import ProbeModel
from gammapilot.client.localise import DetectionRule, Found, LocaliseConfig, Scan, localise, match
from gammapilot.client.metrics import detection_row

PROBE = ProbeModel()


def raster_scan(node=None, activity=2.0, background_cps=2.0, seed=0, standoff=0.03):
    """A boustrophedon over 4 x 4 cm of a flat tissue (z = 0) at 1 cm/s and 10 Hz, the probe
    pointing down; counts drawn from the model with the exact path (depth / cos)."""
    xs = np.arange(-0.02, 0.0201, 0.001)
    lines = [np.column_stack([xs if k % 2 == 0 else xs[::-1], np.full(len(xs), y)])
             for k, y in enumerate(np.arange(-0.02, 0.0201, 0.01))]
    xy = np.concatenate(lines)
    face = np.column_stack([xy, np.full(len(xy), standoff)])
    axis = np.tile([0, 0, -1.0], (len(xy), 1))
    rate = np.full(len(xy), background_cps)
    if node is not None:
        node = np.asarray(node, float)
        r = np.linalg.norm(face - node, axis=1)
        path = -node[2] * r / (standoff - node[2])
        rate = rate + activity * PROBE.unit_rate_cps(face, axis, node[None], path[:, None])[:, 0]
    counts = np.random.default_rng(seed).poisson(rate * 0.1)
    return Scan(face, axis, np.column_stack([xy, np.zeros(len(xy))]), counts, 0.1)


@pytest.mark.parametrize("node", [(0.004, -0.006, -0.01), (-0.01, 0.008, -0.02)])
def test_a_node_under_the_scan_is_found_within_millimetres(node):
    found, _ = localise(raster_scan(node), PROBE)
    assert len(found) == 1 and found[0].lr > 100
    err = np.linalg.norm(found[0].position - node)
    assert err < 0.004, err
    assert found[0].activity_mbq == pytest.approx(2.0, rel=0.3)


def test_background_alone_finds_nothing():
    for seed in range(3):
        found, info = localise(raster_scan(None, seed=seed), PROBE)
        assert found == [] and info["last_lr"] < LocaliseConfig().threshold


def test_matching_counts_found_missed_and_false_nodes():
    nodes = np.array([[0, 0, -0.01], [0.03, 0, -0.01], [0.06, 0, -0.025]])
    found = [Found(np.array([0.002, 0, -0.011]), 1.0, 50.0),
             Found(np.array([-0.05, 0, -0.01]), 1.0, 30.0)]
    m = match(found, nodes, np.array([2.0, 0.5, 3.0]), np.array([0.01, 0.01, 0.025]),
              DetectionRule())
    assert m["nodes"] == 3 and m["nodes_detectable"] == 1  # 0.5 MBq, 2.5 cm: below the limit
    assert m["nodes_found"] == 1 and m["false_positives"] == 1 and m["all_detectable_found"]
    assert m["false_positive_index"] == [1]
    assert m["localisation_errors_mm"][0] == pytest.approx(np.hypot(2, 1), abs=1e-3)
    assert m["lateral_errors_mm"][0] == pytest.approx(2.0, abs=1e-3)
    assert m["localisation_errors_mm"][1:] == [None, None]
    row = detection_row([{**m, "detection_success": True},
                         {**m, "detectable_found": 0, "all_detectable_found": False,
                          "detection_success": False, "false_positives": 0}])
    assert row["detection_rate"] == 0.5 and row["false_positives_per_episode"] == 0.5
    assert row["detection_success_rate"] == 0.5


def line_scan(node, activity=2.0, seed=0):
    """One raster line along x (y = 0, 6 cm at 1 cm/s) 3 cm over a flat tissue: a node off
    to the side at +y and its mirror image at -y give the same counts."""
    xs = np.arange(-0.03, 0.0301, 0.001)
    face = np.column_stack([xs, np.zeros_like(xs), np.full(len(xs), 0.03)])
    axis = np.tile([0, 0, -1.0], (len(xs), 1))
    node = np.asarray(node, float)
    r = np.linalg.norm(face - node, axis=1)
    path = -node[2] * r / (0.03 - node[2])
    rate = 2.0 + activity * PROBE.unit_rate_cps(face, axis, node[None], path[:, None])[:, 0]
    counts = np.random.default_rng(seed).poisson(rate * 0.1)
    return Scan(face, axis, np.column_stack([xs, 0 * xs, 0 * xs]), counts, 0.1)


def test_a_single_line_reports_how_far_to_the_side_the_node_may_lie():
    node = np.array([0.004, 0.009, -0.01])
    (one,), _ = localise(line_scan(node), PROBE)
    # how far to the side is barely in the counts (it trades against the depth): positions
    # about as likely reach as far off the line as the node and across it
    assert one.ambiguity_m > 0.008, one.ambiguity_m
    # a full raster leaves little doubt
    (full,), _ = localise(raster_scan((0.004, -0.006, -0.01)), PROBE)
    assert full.ambiguity_m < 0.004, full.ambiguity_m



def test_on_one_line_the_reported_position_is_the_middle_of_the_ridge():
    """Along one line the likelihood is flat along a ridge (offset to the side against depth,
    both sides alike): its maximum may lie a centimetre off, the likelihood-weighted mean
    (LocaliseConfig.position "mean", the default) stays near the node under the line."""
    node = np.array([0.004, 0.0, -0.01])
    mean_err, mle_err = [], []
    for seed in range(3):
        (one,), _ = localise(line_scan(node, seed=seed), PROBE)
        mean_err.append(np.linalg.norm(one.position - node))
        mle_err.append(np.linalg.norm(one.mle - node))
    assert max(mean_err) < 0.005, mean_err
    assert max(mle_err) > 0.008, mle_err  # the ridge is there: the maximum strays along it
    (mle,), _ = localise(line_scan(node, seed=1), PROBE, cfg=LocaliseConfig(position="mle"))
    assert np.allclose(mle.position, mle.mle)
    with pytest.raises(ValueError, match="position"):
        localise(line_scan(node), PROBE, cfg=LocaliseConfig(position="median"))

def test_found_nodes_stay_within_the_known_depths_and_the_target_area():
    cfg = LocaliseConfig()
    area = [(-0.01, -0.01), (0.01, -0.01), (0.01, 0.01), (-0.01, 0.01)]
    for node in [(0.0, 0.0, -0.004), (0.005, 0.0, -0.035)]:  # outside the depth range
        found, _ = localise(raster_scan(node, activity=4.0), PROBE, region_xy=area)
        for f in found:
            assert cfg.depth_range_m[0] - 1e-6 <= -f.position[2] <= cfg.depth_range_m[1] + 1e-6
            assert np.all(np.abs(f.position[:2]) <= 0.01 + cfg.region_margin_m + 1e-6)
    with pytest.raises(ValueError, match="region_xy"):
        localise(raster_scan(None), PROBE, region_xy=[(0, 0), (1, 1), (2, 2)])


def test_detection_searches_under_the_summary_target_area_only():
    """The metrics client seeks nodes under the summary's polygon_xy: a node under a raster of
    the 4 x 4 cm area is found within millimetres; the same counts with the area elsewhere find
    no node, and whatever is found lies under that area. (A single raster line would not do
    for the first half: along one line the node's offset to the side trades against its depth,
    test_a_single_line_reports_how_far_to_the_side_the_node_may_lie.)"""
    from gammapilot.client.metrics import detection_metrics
    from tests.test_metrics import summary

    node = np.array([0.02, 0.02, -0.01])
    xs = np.arange(0.0, 0.0401, 0.001)
    xy = np.concatenate([np.column_stack([xs if k % 2 == 0 else xs[::-1], np.full(len(xs), y)])
                         for k, y in enumerate((0.01, 0.02, 0.03))])
    face = np.column_stack([xy, np.full(len(xy), 0.03)])
    axis = np.tile([0, 0, -1.0], (len(face), 1))
    path = 0.01 * np.linalg.norm(face - node, axis=1) / 0.04  # the line's quarter below z = 0
    rate = 2.0 + 2.0 * PROBE.unit_rate_cps(face, axis, node[None], path[:, None])[:, 0]
    steps = [{"tip_pose_world": np.array([*f, 0, 1, 0, 0.0]), "standoff_m": np.array([0.03]),
              "counts": np.array([c])}
             for f, c in zip(face, np.random.default_rng(0).poisson(rate * 0.1), strict=True)]
    radiation = {"counts": True, "probe": PROBE.to_dict(), "sources": {
        "position_world": [node.tolist()], "surface_world": [[0.02, 0.02, 0.0]],
        "normal_world": [[0, 0, 1.0]], "depth_m": [0.01], "activity_mbq": [2.0],
        "kind": ["node"]}}
    m = detection_metrics(steps, summary(radiation=radiation))
    assert m["detectable_found"] == 1 and m["false_positives"] == 0
    assert m["localisation_errors_mm"][0] < 4, m["localisation_errors_mm"]
    away = [(0.05, 0), (0.09, 0), (0.09, 0.04), (0.05, 0.04), (0.05, 0)]
    m = detection_metrics(steps, summary(radiation=radiation, polygon_xy=away))
    assert m["detectable_found"] == 0 and m["nodes_found"] == 0
    margin = LocaliseConfig().region_margin_m
    assert all(0.05 - margin - 1e-6 <= p[0] <= 0.09 + margin + 1e-6
               and -margin - 1e-6 <= p[1] <= 0.04 + margin + 1e-6 for p in m["found_world"])


def raster_scan_of(nodes, activity=2.0, background_cps=2.0, seed=0, standoff=0.03):
    """raster_scan with several nodes [N, 3] (each of the same activity) under it."""
    base = raster_scan(None, background_cps=0.0, standoff=standoff)
    rate = np.full(len(base.face), background_cps)
    for node in np.asarray(nodes, float):
        r = np.linalg.norm(base.face - node, axis=1)
        path = -node[2] * r / (standoff - node[2])
        rate = rate + activity * PROBE.unit_rate_cps(base.face, base.axis, node[None],
                                                     path[:, None])[:, 0]
    counts = np.random.default_rng(seed).poisson(rate * 0.1)
    return Scan(base.face, base.axis, base.surface, counts, 0.1)


TWO = np.array([(-0.01, -0.002, -0.01), (0.01, 0.002, -0.01)])  # 2 cm apart, 1 cm deep


def test_two_nodes_two_centimetres_apart_are_both_found_within_millimetres():
    for seed in range(3):
        found, _ = localise(raster_scan_of(TWO, seed=seed), PROBE)
        m = match(found, TWO, np.full(2, 2.0), np.full(2, 0.01))
        assert len(found) == 2 and m["nodes_found"] == 2, (seed, m["found_world"])
        assert max(m["localisation_errors_mm"]) < 5, (seed, m["localisation_errors_mm"])
        assert all(f.lr > 100 for f in found)


def test_the_greedy_search_merges_the_two_nodes_into_one_between_them():
    """Why the joint refit: fitted one at a time, the two nodes first show as one deeper node
    between them, and what is left beside it is not found at either node."""
    found, _ = localise(raster_scan_of(TWO), PROBE, cfg=LocaliseConfig(joint_refit=False))
    first = found[0].position
    assert np.linalg.norm(first[:2]) < 0.004 and -first[2] > 0.013, first
    m = match(found, TWO, np.full(2, 2.0), np.full(2, 0.01),
              DetectionRule(match_radius_m=0.005))
    assert m["nodes_found"] < 2, m["found_world"]


def test_a_bright_single_node_is_not_split_in_two():
    for seed in range(3):
        found, _ = localise(raster_scan((0.004, -0.006, -0.01), activity=8.0, seed=seed), PROBE)
        assert len(found) == 1, [f.position for f in found]
        assert np.linalg.norm(found[0].position - (0.004, -0.006, -0.01)) < 0.004


def _em_numpy(counts, F, iterations, init, upper):
    """The EM update as numpy writes it (the reference the compiled fit follows)."""
    theta = np.maximum(np.array(init, float), 1e-9)
    denom = np.maximum(F.sum(-1), 1e-30)
    for _ in range(iterations):
        lam = np.maximum(np.einsum("...j,...jt->...t", theta, F), 1e-12)
        theta = np.minimum(theta * np.einsum("...jt,...t->...j", F, counts / lam) / denom,
                           upper[: theta.shape[-1]])
    return theta


def _newton_numpy(counts, lam0, F, iterations=12):
    a = np.maximum((counts - lam0).clip(0) @ F.T / np.maximum((F**2).sum(-1), 1e-30), 0.0)
    for _ in range(iterations):
        lam = lam0 + a[:, None] * F
        g = (counts * F / lam).sum(-1) - F.sum(-1)
        a = np.maximum(a - g / np.minimum(-(counts * F**2 / lam**2).sum(-1), -1e-30), 0.0)
    return a


def test_the_compiled_fits_are_the_numpy_updates_to_rounding():
    from gammapilot.client.localise import _profile_amplitudes, fit_amplitudes

    rng = np.random.default_rng(0)
    t = 240
    F = rng.random((5, t)) * np.array([0.1, 0.5, 2.0, 0.01, 3.0])[:, None]
    counts = rng.poisson(F.T @ np.array([3.0, 1.0, 2.0, 0.0, 5.0])).astype(float)
    upper = np.array([0.3, 240.0, np.inf, np.inf, np.inf, np.inf])  # a cap on the first
    got = fit_amplitudes(counts, F, 80, upper=upper)
    want = _em_numpy(counts, F, 80, np.ones(5), upper)
    assert np.all(got <= upper[:5]) and got[4] > 1.0
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-300)
    batch, init = rng.random((30, 4, t)), rng.random((30, 4))  # one fit per candidate
    np.testing.assert_allclose(fit_amplitudes(counts, batch, 40, init=init, upper=upper),
                               _em_numpy(counts, batch, 40, init, upper), rtol=1e-12)
    lam0 = 0.7 * F.T @ np.array([3.0, 1.0, 2.0, 0.0, 5.0]) + 1e-3
    cand = rng.random((50, t))
    np.testing.assert_allclose(_profile_amplitudes(counts, lam0, cand),
                               _newton_numpy(counts, lam0, cand), rtol=1e-12, atol=1e-15)


def test_the_fits_refuse_templates_of_another_length_than_the_counts():
    from gammapilot.client.localise import _profile_amplitudes, fit_amplitudes

    with pytest.raises(ValueError, match="must share T"):
        fit_amplitudes(np.ones(10), np.ones((2, 9)))
    with pytest.raises(ValueError, match="must share T"):
        _profile_amplitudes(np.ones(10), np.ones(10), np.ones((3, 11)))


def _bound(scan, node, activity=2.0, background_cps=2.0):
    from gammapilot.client.localise import position_bound

    fixed = np.full((1, len(scan.counts)), scan.dt)
    return position_bound(scan, PROBE, np.array([node]), np.array([activity]), fixed,
                          np.array([background_cps]))[0]


def test_the_localiser_comes_near_the_cramer_rao_bound_and_cannot_beat_it():
    node = np.array([0.004, -0.006, -0.01])
    cov = _bound(raster_scan(node), node)
    bound = np.sqrt(np.trace(cov))
    assert 1e-4 < bound < 3e-3  # a few millimetres at most from a 5-line raster at 2 MBq
    errs = []
    for seed in range(12):
        (f,), _ = localise(raster_scan(node, seed=seed), PROBE, cfg=LocaliseConfig(position="mle"))
        errs.append(f.position - node)
    rms = float(np.sqrt(np.mean(np.sum(np.square(errs), axis=1))))
    assert 0.6 * bound < rms < 3.0 * bound, (rms, bound)
    # four times the activity: about half the bound (the background is small beside the node)
    assert np.sqrt(np.trace(_bound(raster_scan(node), node, activity=8.0))) < 0.6 * bound


def test_one_line_leaves_the_side_and_depth_to_the_bound_and_information_adds_over_ticks():
    from gammapilot.client.localise import fisher_information

    scan = raster_scan()
    node = np.array([0.0, 0.004, -0.01])
    line = np.abs(scan.face[:, 1]) < 1e-9  # the middle line alone (y = 0)
    one = Scan(*(a[line] for a in (scan.face, scan.axis, scan.surface, scan.counts)), 0.1)
    wide, narrow = _bound(scan, node), _bound(one, node)
    assert np.sqrt(narrow[1, 1]) > 10 * np.sqrt(wide[1, 1])  # the side: open on one line
    assert np.sqrt(narrow[0, 0]) < 2 * np.sqrt(wide[0, 0])  # along the line: about as known
    rest = Scan(*(a[~line] for a in (scan.face, scan.axis, scan.surface, scan.counts)), 0.1)

    def info(s):
        return fisher_information(s, PROBE, node[None], np.array([2.0]),
                                  np.full((1, len(s.counts)), s.dt), np.array([2.0]))

    assert np.allclose(info(one) + info(rest), info(scan), rtol=1e-9)


@pytest.mark.parametrize("depth, seed", [(0.008, 3), (0.012, 0)])
def test_a_pair_the_search_finds_as_one_node_is_split_in_two(depth, seed):
    """Two nodes 12 mm apart: the search's residual beside the first node found stays below
    the threshold, the split's fit of the two is well above it."""
    pair = np.array([(-0.006, 0.004, -depth), (0.006, 0.004, -depth)])
    scan = raster_scan_of(pair, seed=seed)
    one, _ = localise(scan, PROBE)
    two, _ = localise(scan, PROBE, cfg=LocaliseConfig(split_m=0.015))
    assert len(one) == 1
    m = match(two, pair, np.full(2, 2.0), np.full(2, depth))
    assert len(two) == 2 and m["nodes_found"] == 2, m["found_world"]
    assert max(m["localisation_errors_mm"]) < 6, m["localisation_errors_mm"]
    assert all(f.lr >= LocaliseConfig().threshold for f in two)


def test_the_split_leaves_a_bright_single_node_and_background_alone():
    cfg = LocaliseConfig(split_m=0.015)
    for seed in range(2):
        found, _ = localise(raster_scan((0.004, -0.006, -0.01), activity=8.0, seed=seed), PROBE,
                            cfg=cfg)
        assert len(found) == 1, [f.position for f in found]
    assert localise(raster_scan(None), PROBE, cfg=cfg)[0] == []


def test_in_x_y_separation_a_node_stacked_over_another_is_taken_for_it():
    # 1 cm apart in x-y, 0.5 and 2.5 cm deep: 2.2 cm apart in 3-D, both found there; with
    # separation_xy (min_separation_m 1.2 cm in x-y) the second is that node's residual
    stacked = np.array([(0.0, -0.01, -0.005), (0.0, 0.0, -0.025)])
    scan = raster_scan_of(stacked, activity=3.0)
    found_3d, _ = localise(scan, PROBE)
    found_xy, _ = localise(scan, PROBE, cfg=LocaliseConfig(separation_xy=True))
    assert len(found_3d) == 2 and match(found_3d, stacked, np.full(2, 3.0),
                                        np.array([0.005, 0.025]))["nodes_found"] == 2
    assert len(found_xy) == 1, [f.position for f in found_xy]
