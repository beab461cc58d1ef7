"""The node posterior updated tick by tick: it finds a node the counts show and rules one out
where they show none, a tick at a time is the whole scan at once, bad input changes nothing, and
the closed-loop harness keeps it from every tick's counts."""

import numpy as np
import pytest

from gammapilot.client.gamma import ProbeModel, probe_axis
from gammapilot.client.posterior import NodePosterior, PosteriorConfig, grid_xy
from gammapilot.sim_harness.expert import ExpertConfig, ScanPlane, plan_path

PROBE = ProbeModel()
AREA = np.array([[-0.03, -0.01], [0.03, -0.01], [0.03, 0.03], [-0.03, 0.03]])


class Flat:
    def project_down(self, xy):
        xy = np.asarray(xy, float)
        return (np.column_stack([xy, np.zeros(len(xy))]), np.tile([0, 0, 1.0], (len(xy), 1)),
                np.ones(len(xy), bool))


def three_lines():
    plane = ScanPlane(np.zeros(2), np.array([1.0, 0.0]), np.array([0.0, 1.0]))
    return plan_path(np.array([[-0.03, 0.0], [0.03, 0.0], [0.03, 0.01], [-0.03, 0.01],
                               [-0.03, 0.02], [0.03, 0.02]]), plane, Flat(), ExpertConfig(),
                     np.array([1.0, 0.0, 0.0]))


def scan_over(node, activity, background_cps=1.0, seed=0):
    """Face, axis and counts of a probe along three lines over a node (None: no node)."""
    poses = three_lines().pose_world
    face, axis = poses[:, :3], probe_axis(poses)
    rate = np.full(len(face), background_cps)
    if node is not None:
        node = np.asarray(node, float)
        r = np.linalg.norm(face - node, axis=1)
        path = -node[2] * r / (face[:, 2] - node[2])
        rate = rate + activity * PROBE.unit_rate_cps(face, axis, node[None], path[:, None])[:, 0]
    return face, axis, np.random.default_rng(seed).poisson(rate * 0.1).astype(float)


def posterior(cfg=None):
    xy = grid_xy(AREA, (cfg or PosteriorConfig()).grid_step_m)
    surface, normal, _ = Flat().project_down(xy)
    return NodePosterior(surface, normal, PROBE, cfg)


def numbers(summary: dict) -> np.ndarray:
    """The summary's figures in one flat array (pytest.approx compares no nested lists)."""
    return np.hstack([np.ravel(summary[k]) for k in sorted(summary)]).astype(float)


def tick_by_tick(post, face, axis, counts):
    for t in range(len(counts)):
        post.update(face[t], axis[t], counts[t : t + 1], 0.1)
    return post


@pytest.mark.parametrize("node, activity", [((0.008, 0.009, -0.012), 1.0),
                                            ((-0.01, 0.015, -0.02), 0.5)])
def test_the_posterior_finds_a_node_the_counts_show(node, activity):
    post = tick_by_tick(posterior(), *scan_over(node, activity))
    s = post.summary()
    assert s["ticks"] == len(three_lines().time_s) and s["p_present"] > 0.99
    # within a grid step (4 mm) of the node in x-y, its spread no wider
    assert np.linalg.norm(np.array(s["mean_world_m"][:2]) - node[:2]) < 0.004, s
    assert s["spread_xy_m"] < 0.004
    assert post.map_xy().sum() == pytest.approx(1.0)


def test_where_the_counts_show_no_node_the_posterior_rules_one_out():
    post = tick_by_tick(posterior(), *scan_over(None, 0.0))
    assert post.p_present < 0.05
    # and before any tick it is the prior
    assert posterior(PosteriorConfig(prior_present=0.3)).p_present == pytest.approx(0.3)


def test_a_tick_at_a_time_is_the_whole_scan_at_once():
    face, axis, counts = scan_over((0.008, 0.009, -0.012), 1.0)
    one = tick_by_tick(posterior(), face, axis, counts)
    whole = posterior()
    whole.update(face, axis, counts, 0.1)
    np.testing.assert_allclose(numbers(one.summary()), numbers(whole.summary()), atol=1e-6)
    np.testing.assert_allclose(one.position_weights(), whole.position_weights(), atol=1e-12)


def test_bad_ticks_are_refused_by_name_and_change_nothing():
    post = posterior()
    face, axis, _ = scan_over(None, 0.0)
    for args, message in [((face[:2], axis[:2], [1.0], 0.1), "one per tick"),
                          ((face[:1], axis[:1], [-1.0], 0.1), "counts: must be finite and >= 0"),
                          ((face[:1], axis[:1], [np.nan], 0.1), "counts"),
                          ((face[:1], axis[:1], [1.0], 0.0), "dt: must be > 0"),
                          ((face[:1] * np.nan, axis[:1], [1.0], 0.1), "face and axis")]:
        with pytest.raises(ValueError, match=message):
            post.update(*args)
    bad = np.array([1.0, 2.0, -1.0])  # the third tick's: none of the three is added
    with pytest.raises(ValueError, match="counts"):
        post.track(face[:3], axis[:3], bad, 0.1)
    assert post.ticks == 0 and post.p_present == pytest.approx(0.5)
    with pytest.raises(ValueError, match="prior_present"):
        PosteriorConfig(prior_present=1.0)
    with pytest.raises(ValueError, match="activities_mbq"):
        PosteriorConfig(activities_mbq=())
    with pytest.raises(ValueError, match="surface and normal"):
        NodePosterior(np.zeros((2, 3)), np.zeros((3, 3)), PROBE)


def test_the_grid_lies_inside_the_area_and_a_sliver_still_gets_a_point():
    xy = grid_xy(AREA, 0.004)
    assert len(xy) == 15 * 10  # 6 x 4 cm at 4 mm, the points at the cells' middles
    assert xy[:, 0].min() > -0.03 and xy[:, 1].max() < 0.03
    sliver = np.array([[0.0, 0.0], [0.05, 0.0], [0.05, 0.001], [0.0, 0.001]])
    assert len(grid_xy(sliver, 0.004)) >= 1
    with pytest.raises(ValueError, match="polygon_xy"):
        grid_xy(np.zeros((4, 2)), 0.004)


@pytest.mark.usefixtures("in_sim_cache_dir")
def test_the_harness_updates_the_posterior_from_every_ticks_counts():
    from gammapilot.client.localise import Scan
    from gammapilot.sim_harness.collect import GeneratorConfig
    from gammapilot.sim_harness.rollout import (
        ExpertPolicy,
        Harness,
        RolloutConfig,
        episode_posterior,
    )

    gen = GeneratorConfig(image_height=32, image_width=32)
    steps = []
    h = Harness(gen, RolloutConfig(telemetry_images=False, posterior=True),
                lambda kind, p, e: steps.append(p) if kind == "step" else None)
    try:
        s = h.run_episode(ExpertPolicy(gen.action_horizon), 0, run="test")
        post = episode_posterior(gen, *h.draw(0))  # a fresh one, fed the telemetry's ticks
    finally:
        h.close()
    assert s["posterior"]["ticks"] == s["ticks"] == len(steps)
    assert "posterior" in s["timing_ms_per_tick"]
    scan = Scan.from_steps(steps, gen.expert.control_rate_hz)
    post.update(scan.face, scan.axis, scan.counts, scan.dt)
    np.testing.assert_allclose(numbers(post.summary()), numbers(s["posterior"]), atol=1e-6)
