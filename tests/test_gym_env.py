"""The Gymnasium environment: it passes Gymnasium's own checker, its ticks are the harness's
(the expert through the env scans exactly as through the harness), its rewards add up to the
coverage, and the docs example (the shipped ONNX policy through it) runs as written."""

import re
from pathlib import Path

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from gammapilot.client.metrics import episode_metrics  # noqa: E402
from gammapilot.sim_harness import gym_env  # noqa: E402
from gammapilot.sim_harness.collect import GeneratorConfig  # noqa: E402
from gammapilot.sim_harness.rollout import ExpertPolicy, Harness, RolloutConfig  # noqa: E402

pytestmark = pytest.mark.usefixtures("in_sim_cache_dir")
ROOT = Path(__file__).resolve().parents[1]


def small(**kw):
    return gym.make(gym_env.ENV_ID, image_size=32, **kw)


def expert_episode(env, seed):
    env.reset(seed=seed)
    inner = env.unwrapped
    poses, rewards = [], []
    while True:
        action = inner.expert_action()
        poses.append(inner._seen.tip.copy())
        _, reward, terminated, truncated, info = env.step(action)
        rewards.append(reward)
        if terminated or truncated:
            return poses, rewards, info


def test_it_passes_gymnasiums_checker_with_history_and_counts():
    env = small(history_length=4, history_stride=2, counts=True, render_mode="rgb_array")
    try:
        check_env(env.unwrapped, skip_render_check=False)
        obs, _ = env.reset(seed=2)
        assert env.observation_space.contains(obs)
        assert env.render().shape == (32, 32, 3)
    finally:
        env.close()


def test_the_expert_through_the_env_scans_as_through_the_harness():
    env = small(metrics=True)
    try:
        poses, rewards, info = expert_episode(env, seed=1)
    finally:
        env.close()
    steps: list = []
    gen = GeneratorConfig(image_height=32, image_width=32)
    h = Harness(gen, RolloutConfig(telemetry_images=False),
                lambda kind, p, e: steps.append(p) if kind == "step" else None)
    records: list = []
    try:
        summary = h.run_episode(ExpertPolicy(gen.action_horizon), 1, recorder=records.append)
    finally:
        h.close()
    assert info["end_reason"] == summary["end_reason"] == "done"
    assert len(poses) == summary["ticks"] == info["summary"]["ticks"]
    # the same poses but for the action space's float32 (the harness's expert is float64)
    diff = np.abs(np.array(poses) - np.array([r.tip_pose_world for r in records])).max()
    assert diff < 1e-6, diff
    # the rewards add up to the coverage, which is the report's within its polygon rounding
    assert sum(rewards) == pytest.approx(info["coverage"], abs=1e-9)
    scored = episode_metrics(steps, summary)
    assert info["coverage"] == pytest.approx(scored["coverage"], abs=0.01)
    # the env's own score of the episode is the metrics client's of the harness's telemetry
    for key in ("coverage", "coverage_vs_expert", "success", "mean_tilt_rad", "end_reason",
                "nodes_detectable", "detectable_found", "false_positives"):
        assert info["metrics"][key] == pytest.approx(scored[key]), key
    assert info["metrics"]["success"] is True
    assert min(rewards) >= 0 and info["contacts"] == 0


def test_a_per_tick_step_action_gives_the_same_scan():
    by_delta, by_step = small(), small(action="step")
    try:
        a, _, _ = expert_episode(by_delta, seed=0)
        b, _, _ = expert_episode(by_step, seed=0)
    finally:
        by_delta.close()
        by_step.close()
    assert np.allclose(np.array(a), np.array(b), atol=1e-9)


def test_history_is_what_the_policy_sends_and_the_perturbation_applies():
    env = small(history_length=3, history_stride=2, perturb="pose_lag:mid")
    try:
        obs, _ = env.reset(seed=0)
        for _ in range(5):
            shown = obs["history"]
            obs, *_, info = env.step(env.unwrapped.expert_action())
            assert np.array_equal(shown, env.unwrapped.policy.history())
        while not info["end_reason"]:
            *_, info = env.step(env.unwrapped.expert_action())
        assert info["summary"]["perturbation"] == {"pose_lag_ticks": 2}
    finally:
        env.close()


def test_reset_with_the_same_seed_gives_the_same_observation_after_other_episodes():
    env = small()
    try:
        first, _ = env.reset(seed=3)
        env.reset(seed=4)
        env.step(env.unwrapped.expert_action())
        again, _ = env.reset(seed=3)
    finally:
        env.close()
    for k in first:
        assert np.array_equal(first[k], again[k]), k


@pytest.mark.parametrize("kw, named", [({"action": "joint"}, "action: one of delta, step"),
                                       ({"stream": "test"}, "stream: one of"),
                                       ({"perturb": "latency:extreme"}, "the level must be")])
def test_bad_arguments_are_refused_by_name(kw, named):
    with pytest.raises(ValueError, match=named):
        gym_env.ProbeScanEnv(image_size=32, **kw)


def test_the_shipped_policy_runs_through_the_env_as_the_docs_show(capsys):
    pytest.importorskip("onnxruntime")
    text = (ROOT / "docs" / "rollout.md").read_text()
    example = re.search(r"## As a Gymnasium environment.*?```python\n(.*?)```", text, re.S)
    space: dict = {}
    exec(compile(example.group(1), "docs/rollout.md", "exec"), space)  # the docs example
    env, info = space["env"], space["info"]
    try:
        _, _, expert = expert_episode(env, seed=0)
    finally:
        env.close()
    assert capsys.readouterr().out.startswith("done ")
    assert info["end_reason"] == "done"  # it ends the scan itself ...
    assert info["coverage"] >= 0.9 * expert["coverage"]  # ... having covered what the expert does


def _make_small():
    return gym.make(gym_env.ENV_ID, image_size=32)


def test_an_async_vector_env_steps_two_episodes_in_two_processes():
    envs = gym.vector.AsyncVectorEnv([_make_small, _make_small])
    try:
        obs, _ = envs.reset(seed=[0, 1])
        assert obs["rgb"].shape == (2, 32, 32, 3) and obs["pose"].shape == (2, 7)
        assert not np.array_equal(obs["pose"][0], obs["pose"][1])  # two episodes
        still = {"delta": np.zeros((2, 7), np.float32), "done": np.zeros(2, np.float32)}
        for _ in range(3):
            obs, reward, terminated, truncated, _ = envs.step(still)
        assert reward.shape == (2,) and not terminated.any() and not truncated.any()
    finally:
        envs.close()


def test_the_clients_tilt_limit_holds_a_policy_that_leans_in_the_env():
    """The env's spec carries the camera K, so the client's orientation rules fit the normal."""
    from gammapilot.client.scan_policy import ScanPolicyConfig

    tilt = {}
    for rule in ("policy", "limit"):
        env = small(metrics=True, scan=ScanPolicyConfig(orientation=rule, tilt_limit_deg=5.0))
        try:
            env.reset(seed=0)
            while True:  # the expert's action leaning the probe about x every tick
                a = env.unwrapped.expert_action()
                delta = a["delta"].copy()
                delta[4] += 0.3
                *_, terminated, truncated, info = env.step({"delta": delta, "done": a["done"]})
                if terminated or truncated:
                    break
        finally:
            env.close()
        tilt[rule] = np.degrees(info["metrics"]["mean_tilt_rad"])
    assert tilt["policy"] > 10 and tilt["limit"] < 5.5, tilt


def test_the_posterior_in_the_observation_finds_the_node_the_expert_scans_over():
    env = small(posterior=True)
    try:
        check_env(env.unwrapped)
        obs, _ = env.reset(seed=1)  # held-out episode 1: a 1.5 MBq node 0.7 cm deep
        assert env.observation_space.contains(obs)
        assert obs["posterior"][0] == pytest.approx(0.5)  # before any count: the prior
        inner = env.unwrapped
        while True:
            obs, _, terminated, truncated, info = env.step(inner.expert_action())
            if terminated or truncated:
                break
        assert env.observation_space.contains(obs)
        p, spread, mean_cam = obs["posterior"][0], obs["posterior"][1], obs["posterior"][2:]
        post = info["summary"]["posterior"]
        assert p == pytest.approx(post["p_present"]) and p > 0.95
        # unperturbed, the camera the policy is told of is the episode's own
        T = np.asarray(inner.harness.draw(1)[1].camera.T_world_cam)
        world = T[:3, :3] @ mean_cam + T[:3, 3]
        np.testing.assert_allclose(world, post["mean_world_m"], atol=1e-5)
        src = info["summary"]["radiation"]["sources"]
        bright = [np.asarray(src["position_world"][i][:2]) for i, k in enumerate(src["kind"])
                  if k == "node" and src["activity_mbq"][i] >= 1 and src["depth_m"][i] <= 0.02]
        assert min(np.linalg.norm(b - world[:2]) for b in bright) < 0.01
        assert spread >= 0
    finally:
        env.close()
