"""The closed-loop harness in process: the expert executes faithfully, the zero policy does
not move, and the safety layer holds against bad policies."""

import dataclasses

import numpy as np
import pytest

from client.metrics import episode_metrics
from contract.pose import quat_rotate
from sim_harness.collect import GeneratorConfig
from sim_harness.rollout import (
    ExpertPolicy,
    Harness,
    PolicyLostError,
    RolloutConfig,
    ZeroPolicy,
)

GEN = GeneratorConfig(image_height=32, image_width=32)


QUIET = RolloutConfig(telemetry_images=False)


def run(policy, episode=0, cfg=QUIET):
    steps = []
    h = Harness(GEN, cfg, lambda kind, p, e: steps.append(p) if kind == "step" else None)
    try:
        s = h.run_episode(policy, episode, run="test")
    finally:
        h.close()
    return s, steps


@pytest.mark.parametrize("episode", [0, 1])
def test_expert_in_the_loop_covers_what_its_plan_covers(episode):
    s, steps = run(ExpertPolicy(GEN.action_horizon), episode)
    m = episode_metrics(steps, s)
    assert s["end_reason"] == "stopped"
    assert m["coverage_vs_expert"] >= 0.98, m
    assert m["contacts"] == 0 and m["holds"] == 0 and m["success"]
    assert m["mean_standoff_error_m"] < 0.002
    assert m["distance_error_m"] < 1e-6  # its prediction is the expert's dp


def test_zero_policy_stops_at_once_and_covers_much_less():
    s, steps = run(ZeroPolicy())
    m = episode_metrics(steps, s)
    assert s["end_reason"] == "stopped" and s["ticks"] == 5
    assert m["path_length_m"] < 1e-6
    assert m["coverage"] < 0.6 * m["expert_coverage"] and not m["success"]


def test_held_out_episodes_differ_from_demonstrations():
    from sim_harness.collect import sample_episode, world_for

    h = Harness(GEN, RolloutConfig())
    _, ep = h.draw(0)
    rng = np.random.default_rng([GEN.seed, 0])  # demonstration 0 of the same seed
    demo = sample_episode(world_for(GEN.scenes[0], {}), rng, GEN)
    assert not np.allclose(ep.polygon.centroid.coords, demo.polygon.centroid.coords)
    h.close()


class Diving:
    """Pushes the probe 5 cm straight along its axis every call: into the tissue."""

    name = "diving"

    def reset(self, episode):
        self.ep = episode

    def act(self, obs, tip):
        return np.array(
            [*(0.05 * quat_rotate(obs["pose"][3:].astype(float), [0, 0, 1.0])), 0, 0, 0, 0]
        )


def test_safety_never_commands_closer_than_1cm_and_clamps_steps():
    cfg = RolloutConfig(telemetry_images=False, step_fraction=1.0)
    s, steps = run(Diving(), cfg=cfg)
    standoff = np.array([float(x["standoff_m"][0]) for x in steps])
    assert np.nanmin(standoff) >= 0.0099
    assert s["clamped_standoff"] > 0 and s["clamped_step"] > 0 and s["contacts"] == 0
    tips = np.stack([x["tip_pose_world"][:3] for x in steps])
    assert np.linalg.norm(np.diff(tips, axis=0), axis=1).max() <= cfg.max_step_m + 5e-4


class NaNs:
    name = "nans"

    def reset(self, episode):
        pass

    def act(self, obs, tip):
        return np.full(7, np.nan)


def test_nan_predictions_hold_position_and_are_counted_but_do_not_stop_the_scan():
    s, steps = run(NaNs(), cfg=RolloutConfig(telemetry_images=False, time_limit_factor=0.2))
    assert s["holds_nan"] == s["ticks"] and s["end_reason"] == "time_limit"
    tips = np.stack([x["tip_pose_world"][:3] for x in steps])
    assert np.ptp(tips, axis=0).max() < 1e-6


class Recorder:
    """Records the poses it is shown and never moves."""

    name = "recorder"

    def reset(self, episode):
        self.poses = []

    def act(self, obs, tip):
        self.poses.append(obs["pose"].astype(float))
        return np.zeros(7)


def test_observed_pose_follows_the_demonstrations_sign_convention():
    # The dataset writes the first qw >= 0 and then a sign-continuous sequence; the policy
    # must see the same convention in the loop, or its dq is added to -q.
    rec = Recorder()
    run(rec, episode=1)
    assert rec.poses[0][3] >= 0
    assert all(np.dot(a[3:], b[3:]) > 0 for a, b in zip(rec.poses, rec.poses[1:], strict=False))


class Vanishing:
    """Answers twice, then its service is gone."""

    name = "service"

    def reset(self, episode):
        self.calls = 0

    def act(self, obs, tip):
        self.calls += 1
        if self.calls > 2:
            raise PolicyLostError("no reply in 2.0 s")
        return np.zeros(7)


def test_a_lost_service_aborts_the_episode_cleanly():
    s, steps = run(Vanishing())
    assert s["end_reason"].startswith("service_lost") and s["ticks"] == 2 and len(steps) == 2


def test_config_refuses_unsafe_standoff():
    with pytest.raises(ValueError, match="1 cm"):
        dataclasses.replace(RolloutConfig(), min_standoff_m=0.005)
