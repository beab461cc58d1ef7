"""The hand-off (rollout --handoff): when a learned policy's stop fires, the planner plans the
count-aware expert's second looks from the counts of the ticks it ran, follows them, and ends
the scan; the references run as they are. (Its refusal without the refine moves:
test_bad_input.py, test_pipeline.py.)"""

import dataclasses

import numpy as np
import pytest

from gammapilot.client.metrics import episode_metrics
from gammapilot.client.scan_policy import Guess, ScanPolicy
from gammapilot.contract.spec import PolicySpec
from gammapilot.sim_harness.collect import GeneratorConfig
from gammapilot.sim_harness.expert import PlannedPath
from gammapilot.sim_harness.rollout import ExpertPolicy, ExpertTracker, Harness, RolloutConfig

BASE = GeneratorConfig(image_height=16, image_width=16)
GEN = dataclasses.replace(BASE, refine=dataclasses.replace(BASE.refine, move="gain"))
pytestmark = pytest.mark.usefixtures("in_sim_cache_dir")


class RasterOnly(ScanPolicy):
    """A learned raster's stand-in: it follows the episode's raster (the refine moves cut off)
    and its stop fires at the raster's end."""

    name = "raster"

    def __init__(self):
        super().__init__(PolicySpec(action_horizon=GEN.action_horizon, stop_output=True))

    def reads_images(self) -> bool:
        return False

    def reset(self, episode=None):
        super().reset(episode)
        n = int(episode.info["raster_ticks"])
        raster = PlannedPath(*(getattr(episode.planned, f.name)[:n]
                               for f in dataclasses.fields(PlannedPath)))
        self.tracker = ExpertTracker(dataclasses.replace(episode, planned=raster),
                                     self.spec.action_horizon)

    def predict(self, obs):
        pose = np.asarray(obs["pose"], np.float64)
        tip = self.tracker.camera.pose_in_world(pose)
        return Guess(self.tracker.delta(tip, pose), done=float(self.tracker.done_label()))


def run(policy, handoff, episode=0):
    steps, recs = [], []
    h = Harness(GEN, RolloutConfig(telemetry_images=False, handoff=handoff),
                lambda kind, p, e: steps.append(p) if kind == "step" else None)
    try:
        s = h.run_episode(policy, episode, run="test", recorder=recs.append)
    finally:
        h.close()
    return s, episode_metrics(steps, s), recs


def test_the_planner_looks_again_after_the_learned_stop_and_finds_what_the_raster_left():
    # held-out episode 3: two detectable nodes, the raster's counts localise one of them
    alone, m_alone, recs_alone = run(RasterOnly(), handoff=False, episode=3)
    handed, m, recs = run(RasterOnly(), handoff=True, episode=3)
    assert alone["end_reason"] == "done" and "handoff" not in alone
    assert m_alone["nodes_detectable"] == m["nodes_detectable"] == 2
    assert m_alone["detectable_found"] == 1
    # the stop fired where it fired alone; the planner took over from the next tick
    ho = handed["handoff"]
    assert ho["tick"] == alone["ticks"] - 1 and ho["moves"] >= 1
    assert [r.executed for r in recs[: ho["tick"] + 1]] == ["policy"] * (ho["tick"] + 1)
    assert {r.executed for r in recs[ho["tick"] + 1:]} == {"planner"}
    assert [r.tip_pose_world.tolist() for r in recs[: ho["tick"]]] == \
        [r.tip_pose_world.tolist() for r in recs_alone[: ho["tick"]]]
    # its second looks ended the scan by the policy's stop rule, found both nodes, held the
    # safety rules, and counted on every tick
    assert handed["end_reason"] == "done" and handed["ticks"] > alone["ticks"] + 20
    assert m["detectable_found"] == 2 and m["success"] and m["contacts"] == 0
    assert all(r.counts is not None for r in recs)
    assert handed["duration_s"] <= handed["time_limit_s"]
    assert handed["timing_ms_per_tick"]["handoff"] > 0
    assert "handoff" not in alone["timing_ms_per_tick"]


def test_the_references_run_as_they_are_and_nothing_changes_without_the_option():
    plain, _, recs = run(ExpertPolicy(GEN.action_horizon), handoff=False, episode=4)
    handed, _, recs_handed = run(ExpertPolicy(GEN.action_horizon), handoff=True, episode=4)
    assert "handoff" not in plain and "handoff" not in handed
    assert plain["ticks"] == handed["ticks"]
    assert [r.tip_pose_world.tolist() for r in recs] == \
        [r.tip_pose_world.tolist() for r in recs_handed]
    assert {r.executed for r in recs_handed} == {"policy"}


def test_a_second_round_is_planned_where_the_first_ends_from_every_count_so_far():
    one, _, recs_one = run(RasterOnly(), handoff=True, episode=0)
    two_rounds = dataclasses.replace(GEN, refine=dataclasses.replace(GEN.refine, rounds=2))
    steps, recs = [], []
    h = Harness(two_rounds, RolloutConfig(telemetry_images=False, handoff=True),
                lambda kind, p, e: steps.append(p) if kind == "step" else None)
    try:
        two = h.run_episode(RasterOnly(), 0, run="test", recorder=recs.append)
    finally:
        h.close()
    assert one["handoff"]["rounds"] == 1 and two["handoff"]["rounds"] == 2
    assert two["handoff"]["tick"] == one["handoff"]["tick"]
    assert two["handoff"]["moves"] > one["handoff"]["moves"]
    # the first round as before; where it ended (the scan's end with one round) the second
    # round's moves go on, to the scan's end by the stop rule
    end = one["ticks"] - 1
    assert [r.tip_pose_world.tolist() for r in recs[:end]] == \
        [r.tip_pose_world.tolist() for r in recs_one[:end]]
    assert two["end_reason"] == "done" and two["ticks"] > one["ticks"] + 20
    assert {r.executed for r in recs[end:]} == {"planner"}
    assert episode_metrics(steps, two)["contacts"] == 0


def test_the_hand_offs_own_settings_reach_its_planner():
    # no moves and no search pass allowed: nothing to hand over, the learned stop stands
    steps = []
    cfg = RolloutConfig(telemetry_images=False, handoff=True,
                        handoff_settings=(("max_moves", 0), ("search_passes", 0)))
    h = Harness(GEN, cfg, lambda kind, p, e: steps.append(p) if kind == "step" else None)
    try:
        none = h.run_episode(RasterOnly(), 3, run="test")
    finally:
        h.close()
    alone, _, _ = run(RasterOnly(), handoff=False, episode=3)
    assert none["handoff"]["moves"] == 0 and none["handoff"]["rounds"] == 0
    assert none["ticks"] == alone["ticks"] and none["end_reason"] == "done"
    with pytest.raises(ValueError, match="--handoff-set max_moves"):
        bad = RolloutConfig(handoff=True, handoff_settings=(("max_moves", "many"),))
        Harness(GEN, bad).run_episode(RasterOnly(), 3)


def test_moves_the_arm_gets_no_further_along_end_the_scan(monkeypatch):
    import gammapilot.sim_harness.rollout as rollout

    full, _, _ = run(RasterOnly(), handoff=True, episode=3)
    # a planner that must get further along its moves every tick (0.1 s at 10 Hz): the first
    # tick it does not ends the scan, as stopped, with the tick in the summary
    monkeypatch.setattr(rollout, "HANDOFF_STUCK_S", 0.1)
    short, m, recs = run(RasterOnly(), handoff=True, episode=3)
    assert "stuck" not in full["handoff"]
    assert short["end_reason"] == "stopped" and short["handoff"]["stuck"] == short["ticks"] - 1
    assert short["handoff"]["tick"] < short["ticks"] - 1 < full["ticks"] - 1
    assert recs[-1].executed == "planner" and m["contacts"] == 0
