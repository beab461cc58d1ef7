"""The closed-loop harness in process: the expert executes faithfully and stops by its done
label, the zero policy does not move, the safety layer holds against bad policies, and the
DAgger hooks (seed streams, beta, the recorder) do what they say."""

import dataclasses

import numpy as np
import pytest

from gammapilot.client.metrics import episode_metrics
from gammapilot.client.scan_policy import Guess, ScanPolicy, ScanPolicyConfig
from gammapilot.contract.pose import quat_rotate
from gammapilot.contract.spec import PolicySpec
from gammapilot.contract.telemetry import STEP_KEYS
from gammapilot.sim_harness.collect import GeneratorConfig
from gammapilot.sim_harness.rollout import (
    HELD_OUT,
    STREAMS,
    TRAIN_STREAM,
    VALID_STREAM,
    ExpertPolicy,
    Harness,
    PolicyLostError,
    RolloutConfig,
    TickRecord,
    ZeroPolicy,
)
from gammapilot.sim_harness.safety import SafetyConfig

GEN = GeneratorConfig(image_height=32, image_width=32)
pytestmark = pytest.mark.usefixtures("in_sim_cache_dir")  # caches under tmp, not runs/


QUIET = RolloutConfig(telemetry_images=False)


def run(policy, episode=0, cfg=QUIET, **kw):
    steps = []
    h = Harness(GEN, cfg, lambda kind, p, e: steps.append(p) if kind == "step" else None)
    try:
        s = h.run_episode(policy, episode, run="test", **kw)
    finally:
        h.close()
    return s, steps


@pytest.mark.parametrize("episode", [0, 1])
def test_expert_in_the_loop_covers_what_its_plan_covers(episode):
    s, steps = run(ExpertPolicy(GEN.action_horizon), episode)
    m = episode_metrics(steps, s)
    assert s["end_reason"] == "done"  # its learned-stop label, two ticks in a row
    assert m["coverage_vs_expert"] >= 0.98, m
    assert m["contacts"] == 0 and m["holds"] == 0 and m["success"]
    assert m["mean_standoff_error_m"] < 0.002
    assert m["distance_error_m"] < 1e-6  # its prediction is the expert's dp


def test_the_expert_runs_without_rendering_and_scans_as_with_the_frames():
    blind, blind_steps = run(ExpertPolicy(GEN.action_horizon), 1)
    seen, seen_steps = run(ExpertPolicy(GEN.action_horizon), 1,
                           cfg=RolloutConfig(telemetry_images=True))
    assert blind["timing_ms_per_tick"]["render"] == 0.0 < seen["timing_ms_per_tick"]["render"]
    assert "rgb" not in blind_steps[0] and "rgb" in seen_steps[0]
    assert blind["ticks"] == seen["ticks"] > 20
    for a, b in zip(blind_steps, seen_steps, strict=True):
        for key in ("tip_pose_world", "tip_pose_cam", "expert_delta", "flags", "counts"):
            assert np.array_equal(a[key], b[key]), key
    # a learned policy reads the camera: rendered with the telemetry's images off
    learned, _ = run(NaNs(), cfg=RolloutConfig(telemetry_images=False, time_limit_factor=0.1))
    assert learned["timing_ms_per_tick"]["render"] > 0.0
    assert not ZeroPolicy().reads_images()


def test_zero_policy_stops_at_once_and_covers_much_less():
    s, steps = run(ZeroPolicy())
    m = episode_metrics(steps, s)
    assert s["end_reason"] == "stopped" and s["ticks"] == 5
    assert m["path_length_m"] < 1e-6
    assert m["coverage"] < 0.6 * m["expert_coverage"] and not m["success"]


def test_held_out_episodes_differ_from_demonstrations():
    from gammapilot.sim_harness.collect import sample_episode, world_for

    h = Harness(GEN, RolloutConfig())
    _, ep = h.draw(0)
    rng = np.random.default_rng([GEN.seed, 0])  # demonstration 0 of the same seed
    demo = sample_episode(world_for(GEN.scenes[0], {}), rng, GEN)
    assert not np.allclose(ep.polygon.centroid.coords, demo.polygon.centroid.coords)
    h.close()


class Diving(ScanPolicy):
    """Pushes the probe 5 cm straight along its axis every call: into the tissue."""

    name = "diving"

    def predict(self, obs):
        return Guess(np.array(
            [*(0.05 * quat_rotate(obs["pose"][3:].astype(float), [0, 0, 1.0])), 0, 0, 0, 0]
        ))


def test_safety_never_commands_closer_than_1cm_and_clamps_steps():
    s, steps = run(Diving(config=ScanPolicyConfig(step_fraction=1.0)))
    standoff = np.array([float(x["standoff_m"][0]) for x in steps])
    assert np.nanmin(standoff) >= 0.0099
    assert s["clamped_standoff"] > 0 and s["clamped_step"] > 0 and s["contacts"] == 0
    tips = np.stack([x["tip_pose_world"][:3] for x in steps])
    assert np.linalg.norm(np.diff(tips, axis=0), axis=1).max() <= SafetyConfig().max_step_m + 5e-4


class NaNs(ScanPolicy):
    name = "nans"

    def predict(self, obs):
        return Guess(np.full(7, np.nan))


def test_nan_predictions_hold_position_and_are_counted_but_do_not_stop_the_scan():
    s, steps = run(NaNs(), cfg=RolloutConfig(telemetry_images=False, time_limit_factor=0.2))
    assert s["holds_nan"] == s["ticks"] and s["end_reason"] == "time_limit"
    tips = np.stack([x["tip_pose_world"][:3] for x in steps])
    assert np.ptp(tips, axis=0).max() < 1e-6


class Recorder(ScanPolicy):
    """Records the poses it is shown and never moves."""

    name = "recorder"

    def reset(self, episode=None):
        super().reset(episode)
        self.poses = []

    def predict(self, obs):
        self.poses.append(obs["pose"].astype(float))
        return Guess(np.zeros(7))


def test_observed_pose_follows_the_demonstrations_sign_convention():
    # The dataset writes the first qw >= 0 and then a sign-continuous sequence; the policy
    # must see the same convention in the loop, or its dq is added to -q.
    rec = Recorder()
    run(rec, episode=1)
    assert rec.poses[0][3] >= 0
    assert all(np.dot(a[3:], b[3:]) > 0 for a, b in zip(rec.poses, rec.poses[1:], strict=False))


class Vanishing(ScanPolicy):
    """Answers twice, then its service is gone."""

    name = "service"

    def reset(self, episode=None):
        super().reset(episode)
        self.calls = 0

    def predict(self, obs):
        self.calls += 1
        if self.calls > 2:
            raise PolicyLostError("no reply in 2.0 s")
        return Guess(np.zeros(7))


def test_a_lost_service_aborts_the_episode_cleanly():
    s, steps = run(Vanishing())
    assert s["end_reason"].startswith("service_lost") and s["ticks"] == 2 and len(steps) == 2


def test_config_refuses_unsafe_standoff():
    with pytest.raises(ValueError, match="1 cm"):
        dataclasses.replace(RolloutConfig().safety, min_standoff_m=0.005)


class Forgetful(ScanPolicy):
    """Sits still and says it is done from its first answer on (a learned stop)."""

    name = "forgetful"

    def predict(self, obs):
        return Guess(np.zeros(7), done=0.9)


def test_a_learned_stop_ends_the_scan_as_done_after_done_ticks():
    s, _ = run(Forgetful(PolicySpec(stop_output=True)))
    assert s["end_reason"] == "done" and s["ticks"] == 2
    s, _ = run(Forgetful(config=ScanPolicyConfig(stop_rule="motion")))
    assert s["end_reason"] == "stopped" and s["ticks"] == 5


def first_episode():
    """Held-out episode 0 as the harness draws it."""
    h = Harness(GEN, QUIET)
    try:
        return h.draw(0)[1]
    finally:
        h.close()


def test_the_expert_done_label_is_true_only_at_the_end_of_the_plan():
    from gammapilot.sim_harness.rollout import ExpertTracker

    ep = first_episode()

    planned = ep.planned.pose_world
    tracker = ExpertTracker(ep, GEN.action_horizon)
    assert not tracker.done_label(planned[0])
    length = np.linalg.norm(np.diff(planned[:, :3], axis=0), axis=1).sum()
    assert tracker.remaining_m() == pytest.approx(length) and length > 0.01
    labels = [tracker.done_label(p) for p in planned]
    first = labels.index(True)
    assert all(labels[first:]) and not any(labels[:first])
    # at the expert's 1 cm/s and 10 Hz, the last three ticks' worth of path (3 mm)
    assert 2 <= len(planned) - first <= 4


def test_a_plan_that_ends_where_it_turned_back_is_done_at_its_end():
    # a refine pass on a steep slope can end 0.5 mm from a point a few ticks before its end:
    # the tracker takes the later of two about as near points, so the expert ends the scan
    import dataclasses

    from gammapilot.sim_harness.expert import PlannedPath
    from gammapilot.sim_harness.rollout import ExpertTracker

    ep = first_episode()
    plan = ep.planned
    back = plan.pose_world[-6:-1][::-1].copy()  # 5 ticks back along the way it came
    poses = np.concatenate([plan.pose_world, back])
    dt = plan.time_s[1] - plan.time_s[0]
    times = np.concatenate([plan.time_s, plan.time_s[-1] + dt * np.arange(1, 6)])
    looped = dataclasses.replace(ep, planned=PlannedPath(
        times, poses, np.concatenate([plan.surface_world, plan.surface_world[-6:-1][::-1]]),
        np.concatenate([plan.normal_world, plan.normal_world[-6:-1][::-1]])),
        info={**ep.info, "raster_ticks": len(plan.time_s)})  # the way back: a refine pass
    tracker = ExpertTracker(looped, GEN.action_horizon)
    for p in poses:  # the tip follows the plan to its end
        tracker.locate(p)
    assert tracker.k == len(poses) - 1 and tracker.done_label()


def test_the_revisit_expert_sends_the_probe_back_to_a_skipped_stretch():
    h = Harness(GEN, QUIET)
    try:  # the longest plan of a few draws (a short one has nothing to skip)
        ep = max((h.draw(e)[1] for e in range(8)), key=lambda e: len(e.planned.pose_world))
    finally:
        h.close()
    from gammapilot.sim_harness.rollout import ExpertTracker

    planned = ep.planned.pose_world
    n = len(planned)
    assert n > 60
    along = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(planned[:, :3], axis=0),
                                                          axis=1))])
    # the tip follows the plan to a, then jumps ahead to b, 2 cm or more from where it was
    hn = GEN.action_horizon
    a = n // 4
    near = planned[max(a - hn, 0): a + 3 * hn + 1, :3]
    b = next(i for i in range(a + 1, n - hn)
             if along[i] - along[a] > 0.02
             and np.linalg.norm(near - planned[i, :3], axis=1).min() > 0.02)
    plan, revisit = (ExpertTracker(ep, GEN.action_horizon, revisit=r) for r in (False, True))
    for p in planned[: a + 1]:
        for t in (plan, revisit):
            t.delta(p)
    assert revisit.gap() is None  # nothing skipped yet
    tip = planned[b]
    dp_plan, dp_back = plan.delta(tip), revisit.delta(tip)
    cam = ep.camera.pose_in_camera
    ahead = cam(planned[b + GEN.action_horizon])[:3] - cam(tip)[:3]
    np.testing.assert_allclose(dp_plan[:3], ahead, atol=1e-9)  # the plan: go on
    g = revisit.gap()
    assert g is not None and a < g < b  # the first point the tip never came near
    back = cam(planned[g])[:3] - cam(tip)[:3]
    cos = dp_back[:3] @ back / np.linalg.norm(dp_back[:3]) / np.linalg.norm(back)
    assert cos > 0.9  # the revisit expert: back towards the skipped stretch
    step = np.linalg.norm(ahead)
    assert np.linalg.norm(dp_back[:3]) == pytest.approx(revisit._step_m, rel=1e-6)
    assert 0.5 * step < revisit._step_m < 2 * step  # at the plan's pace
    for p in planned[b:]:
        for t in (plan, revisit):
            t.delta(p)
    assert plan.done_label() and not revisit.done_label()  # the end, but a stretch is missing
    for p in planned[a:b]:  # the skipped stretch, then back to the end
        revisit.delta(p)
    revisit.delta(planned[-1])
    assert revisit.gap() is None and revisit.done_label()


def test_the_rollout_command_offers_every_stream():
    from gammapilot.sim_harness.rollout_cli import STREAM_NAMES

    assert set(STREAM_NAMES) == set(STREAMS)


def test_streams_draw_different_episodes_and_are_reproducible():
    assert len({HELD_OUT, TRAIN_STREAM, VALID_STREAM}) == 3 and set(STREAMS) == {
        "held_out", "train", "valid"}
    h, fresh = Harness(GEN, QUIET), Harness(GEN, QUIET)
    try:
        eps = {s: h.draw(0, stream=s)[1] for s in STREAMS}
        cents = {s: np.asarray(e.polygon.centroid.coords) for s, e in eps.items()}
        again = fresh.draw(0, stream="train")[1]  # drawn anew from the seed
        with pytest.raises(ValueError, match="stream"):
            h.draw(0, stream="test")
        # kept: the same draw again without drawing, the oldest forgotten past DRAWS_KEPT
        assert h.draw(0, stream="train")[1] is eps["train"]
        h.DRAWS_KEPT = 2
        h.draw(0, stream="valid")
        assert h.draw(0, stream="held_out")[1] is not eps["held_out"]
    finally:
        h.close()
        fresh.close()
    assert not np.allclose(cents["train"], cents["held_out"])
    assert not np.allclose(cents["valid"], cents["train"])
    assert np.asarray(again.polygon.centroid.coords).tobytes() == cents["train"].tobytes()
    assert again.planned.pose_world.tobytes() == eps["train"].planned.pose_world.tobytes()


def test_beta_mixes_expert_and_policy_reproducibly_and_the_recorder_gets_every_tick():
    cfg = RolloutConfig(telemetry_images=False, time_limit_factor=0.5)
    runs = []
    for _ in range(2):
        recs: list[TickRecord] = []
        rec = Recorder(config=ScanPolicyConfig(stop_rule="done"))  # it never stops itself
        s, steps = run(rec, cfg=cfg, beta=0.5, recorder=recs.append, stream="train")
        runs.append([r.executed for r in recs])
    assert runs[0] == runs[1] and {"expert", "policy"} == set(runs[0])
    assert s["stream"] == "train" and s["beta"] == 0.5
    assert s["expert_ticks"] == runs[0].count("expert") and len(recs) == s["ticks"]
    assert len(rec.poses) == s["ticks"]  # the policy was asked every tick
    r = recs[0]
    assert set(r.obs) == {"rgb", "depth", "mask", "pose"} and r.obs["rgb"].shape == (32, 32, 3)
    assert r.tick == 0 and r.tip_pose_world.shape == (7,) and r.expert_delta.shape == (7,)
    assert isinstance(r.expert_done, bool) and r.policy_done is None
    assert np.allclose(r.policy_delta, 0)
    # every step field, and the probe's counts (on by default: telemetry version 2)
    assert set(r.to_telemetry(images=False)) == set(STEP_KEYS) | {"counts"}
    for a, b in zip(recs, steps, strict=True):
        assert np.array_equal(a.to_telemetry(images=False)["expert_delta"], b["expert_delta"])
    # the policy never moves: only the expert's ticks move the tip
    tips = np.stack([x.tip_pose_world[:3] for x in recs])
    moved = np.linalg.norm(np.diff(tips, axis=0), axis=1) > 1e-6
    assert np.array_equal(moved, np.array(runs[0][:-1]) == "expert")


def test_beta_one_executes_the_expert_and_stops_by_its_label():
    s, steps = run(ZeroPolicy(), beta=1.0)
    assert s["end_reason"] == "done" and s["expert_ticks"] == s["ticks"]
    m = episode_metrics(steps, s)
    assert m["coverage_vs_expert"] >= 0.98


def test_episodes_on_two_worker_processes_give_the_serial_summaries():
    from gammapilot.common.zenoh_config import ZenohSettings
    from gammapilot.sim_harness.rollout import run_rollouts

    def strip(summary):  # all but how long it took
        return {k: v for k, v in summary.items() if k not in ("wall_s", "timing_ms_per_tick")}

    runs = {}
    for workers in (1, 2):
        seen: list = []
        summaries = run_rollouts(
            ("expert", "zero"), run="par", rollout=RolloutConfig(episodes=3,
                                                                 telemetry_images=False),
            image_size=32, workers=workers, on_episode=seen.append,
            zenoh_settings=ZenohSettings(listen=("tcp/127.0.0.1:0",), connect=()))
        assert [s["episode"] for s in seen] == [0, 1, 2, 0, 1, 2]  # in the serial order
        runs[workers] = [strip(s) for s in summaries]
    assert runs[1] == runs[2]
    assert [s["policy"] for s in runs[2]] == ["expert"] * 3 + ["zero"] * 3

