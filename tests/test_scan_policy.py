"""The client-side scan policy: its scan memory (online == offline), the step rule, the learned
and the motion stop, holds, and ServicePolicy over a stand-in client."""

import dataclasses

import numpy as np
import pytest

from gammapilot.client.scan_policy import (
    Action,
    Guess,
    PolicyLostError,
    ScanPolicy,
    ScanPolicyConfig,
    ServicePolicy,
)
from gammapilot.contract.spec import HISTORY_KEY, PolicySpec, history_indices

L, STRIDE = 3, 2


def poses(n):
    """A scripted scan: tick t at x = t mm, identity orientation."""
    p = np.zeros((n, 7), np.float32)
    p[:, 0] = 0.001 * np.arange(n)
    p[:, 3] = 1.0
    return p


def obs_of(pose):
    return {"rgb": np.zeros((4, 4, 3), np.uint8), "depth": np.zeros((4, 4), np.float32),
            "mask": np.zeros((4, 4), np.uint8), "pose": pose}


class Scripted(ScanPolicy):
    """Answers from a script of (delta, done) and keeps what it was asked."""

    name = "scripted"

    def __init__(self, spec=None, config=None, deltas=None, dones=None):
        super().__init__(spec, config)
        self.deltas, self.dones, self.seen = deltas, dones, []

    def predict(self, obs):
        t = len(self.seen)
        self.seen.append(dict(obs))
        delta = np.zeros(7) if self.deltas is None else self.deltas[t]
        return Guess(delta, None, None if self.dones is None else self.dones[t])


def run(policy, n, start=0):
    policy.reset()
    return [policy.select_action(obs_of(p)) for p in poses(n + start)[start:]]


def test_history_at_tick_0_repeats_the_first_pose_and_is_float32():
    pol = Scripted(PolicySpec(history_length=L, history_stride=STRIDE))
    run(pol, 1)
    h = pol.seen[0][HISTORY_KEY]
    assert h.shape == (L, 7) and h.dtype == np.float32
    assert np.array_equal(h, np.repeat(poses(1), L, axis=0))


def test_history_at_tick_1_still_holds_the_start():
    pol = Scripted(PolicySpec(history_length=L, history_stride=STRIDE))
    run(pol, 2)
    assert np.allclose(pol.seen[1][HISTORY_KEY][:, 0], 0.0)  # max(1 - 2k, 0) = 0 for every k


def test_history_at_tick_stride_times_l_plus_3_is_the_strided_past():
    t = STRIDE * L + 3  # 9: entries at ticks 3, 5, 7
    pol = Scripted(PolicySpec(history_length=L, history_stride=STRIDE))
    run(pol, t + 1)
    assert np.allclose(pol.seen[t][HISTORY_KEY][:, 0], [0.003, 0.005, 0.007])
    assert pol.seen[t]["pose"][0] == pytest.approx(0.009)  # the current pose is not in it


def test_online_history_equals_history_indices_over_the_recorded_scan():
    rng = np.random.default_rng(0)
    recorded = poses(40) + rng.normal(0, 1e-3, (40, 7)).astype(np.float32)
    spec = PolicySpec(history_length=4, history_stride=3)
    pol = Scripted(spec)
    pol.reset()
    for p in recorded:
        pol.select_action(obs_of(p))
    online = np.stack([s[HISTORY_KEY] for s in pol.seen])
    offline = recorded[history_indices(np.arange(40), 4, 3)]
    assert online.shape == (40, 4, 7) and np.array_equal(online, offline)


def test_reset_starts_a_new_memory_and_no_history_without_memory():
    pol = Scripted(PolicySpec(history_length=2))
    run(pol, 5, start=10)
    run(pol, 1)  # a new scan: its first pose only
    assert np.allclose(pol.seen[-1][HISTORY_KEY][:, 0], 0.0) and pol.tick == 0
    plain = Scripted()
    run(plain, 2)
    assert HISTORY_KEY not in plain.seen[0]


def test_the_step_is_one_nth_of_delta_or_the_configured_fraction():
    d = np.array([0.01, -0.02, 0.005, 0.001, 0, 0, 0])
    (a,) = run(Scripted(PolicySpec(action_horizon=10), deltas=[d]), 1)
    assert isinstance(a, Action) and np.allclose(a.step, d / 10) and np.allclose(a.delta, d)
    (b,) = run(Scripted(config=ScanPolicyConfig(step_fraction=0.5), deltas=[d]), 1)
    assert np.allclose(b.step, d / 2) and not b.stop and b.stop_reason == ""


def test_the_learned_stop_needs_done_ticks_in_a_row():
    dones = [0.9, 0.2, 0.6, 0.7, 0.1]
    acts = run(Scripted(PolicySpec(stop_output=True), dones=dones), 5)
    assert [a.stop for a in acts] == [False, False, False, True, False]
    assert acts[3].stop_reason == "done" and acts[3].done == pytest.approx(0.7)
    three = Scripted(config=ScanPolicyConfig(done_ticks=3, done_threshold=0.65), dones=dones)
    assert not any(a.stop for a in run(three, 5))


def test_the_motion_rule_needs_stop_ticks_small_deltas_in_a_row():
    big = np.array([0.01, 0, 0, 0, 0, 0, 0])
    deltas = [np.zeros(7)] * 4 + [big] + [np.full(7, 1e-4)] * 5
    acts = run(Scripted(deltas=deltas), 10)
    assert [a.stop for a in acts].index(True) == 9 and acts[9].stop_reason == "stopped"


def test_auto_uses_done_when_the_model_gives_it_and_both_uses_either():
    dones = [0.9] * 6
    # auto, with done: stops by done at tick 1 although it never moves
    assert run(Scripted(dones=dones), 6)[1].stop_reason == "done"
    motion = Scripted(config=ScanPolicyConfig(stop_rule="motion"), dones=dones)
    assert [a.stop_reason for a in run(motion, 6)].index("stopped") == 4
    only_done = Scripted(config=ScanPolicyConfig(stop_rule="done"))  # no done: never stops
    assert not any(a.stop for a in run(only_done, 8))
    both = Scripted(config=ScanPolicyConfig(stop_rule="both"))
    assert run(both, 5)[4].stop_reason == "stopped"


def test_a_held_answer_moves_nothing_and_is_no_decision_to_stop():
    nan = np.full(7, np.nan)
    deltas = [np.zeros(7)] * 4 + [nan] + [np.zeros(7)] * 5
    acts = run(Scripted(deltas=deltas), 10)
    assert acts[4].held and acts[4].hold == "nan" and np.array_equal(acts[4].step, np.zeros(7))
    assert [a.stop for a in acts].index(True) == 9  # the count restarts after the hold
    gap = [np.zeros(7), nan, np.zeros(7), np.zeros(7)]
    held_done = run(Scripted(PolicySpec(stop_output=True), deltas=gap, dones=[0.9] * 4), 4)
    assert [a.stop for a in held_done] == [False, False, False, True]


def test_config_refuses_unknown_rules_and_bad_fractions():
    with pytest.raises(ValueError, match="stop_rule"):
        ScanPolicyConfig(stop_rule="sometimes")
    with pytest.raises(ValueError, match="step_fraction"):
        ScanPolicyConfig(step_fraction=1.5)
    with pytest.raises(ValueError, match="done_ticks"):
        ScanPolicyConfig(done_ticks=0)


@dataclasses.dataclass
class Pred:
    delta: np.ndarray
    std: np.ndarray


class StandIn:
    """A PolicyClient stand-in: an info card, and predict from a script."""

    def __init__(self, spec, answers):
        self.spec, self.answers, self.asked = spec, list(answers), []

    def info(self):
        return {"spec": self.spec.to_dict()}

    def predict(self, obs):
        self.asked.append(obs)
        a = self.answers.pop(0)
        if isinstance(a, Exception):
            raise a
        return a


def test_service_policy_sends_history_and_reads_done_where_the_reply_has_it():
    spec = PolicySpec(history_length=2, stop_output=True)
    with_done = Pred(np.zeros(7, np.float32), np.ones(7, np.float32))
    with_done.done = np.float32(0.8)  # protocol 2's field
    client = StandIn(spec, [with_done, Pred(np.zeros(7, np.float32), np.ones(7, np.float32))])
    pol = ServicePolicy(client)  # the spec from the info card
    assert pol.spec == spec
    acts = run(pol, 2)
    assert set(client.asked[0]) == {"rgb", "depth", "mask", "pose", HISTORY_KEY}
    assert acts[0].done == pytest.approx(0.8) and acts[1].done is None  # an old model's reply
    assert np.allclose(acts[0].std, 1.0)


def test_service_policy_holds_on_an_error_reply_and_is_lost_without_a_service():
    from gammapilot.client.policy_client import NoServiceError, ServerError
    from gammapilot.contract.wire import ErrorReply

    busy = ServerError(ErrorReply(code="busy", message="queue full", field="", request_id="x"))
    ok = Pred(np.zeros(7, np.float32), np.zeros(7, np.float32))
    client = StandIn(PolicySpec(), [busy, ok, NoServiceError("gone")])
    pol = ServicePolicy(client, PolicySpec())
    pol.reset()
    held = pol.select_action(obs_of(poses(1)[0]))
    assert held.hold == "error" and not held.stop and np.all(np.isnan(held.delta))
    assert not pol.select_action(obs_of(poses(1)[0])).held
    with pytest.raises(PolicyLostError, match="gone"):
        pol.select_action(obs_of(poses(1)[0]))


class Submitting(StandIn):
    """A stand-in with `submit`: the request is logged when sent, the answer when read."""

    def __init__(self, spec, answers):
        super().__init__(spec, answers)
        self.log = []

    def submit(self, obs):
        self.log.append("sent")
        client = self

        class Pending:
            def result(self):
                client.log.append("read")
                return StandIn.predict(client, obs)

        return Pending()


def test_request_action_sends_at_once_and_decides_as_select_action_does():
    from gammapilot.client.policy_client import NoServiceError, ServerError
    from gammapilot.contract.wire import ErrorReply

    busy = ServerError(ErrorReply(code="busy", message="queue full", field="", request_id="x"))
    answers = [Pred(np.full(7, 0.01 * i, np.float32), np.ones(7, np.float32)) for i in range(4)]
    script = [answers[0], busy, answers[1], answers[2], NoServiceError("gone")]
    plain, sending = StandIn(PolicySpec(history_length=3), script), Submitting(
        PolicySpec(history_length=3), script)
    a, b = ServicePolicy(plain), ServicePolicy(sending)
    a.reset(), b.reset()
    for i, p in enumerate(poses(4)):
        want = a.select_action(obs_of(p))
        pending = b.request_action(obs_of(p))
        assert sending.log[-1] == "sent"  # out before anything waits for it
        with pytest.raises(RuntimeError, match="previous"):
            b.request_action(obs_of(p))  # one tick at a time: the stop counts go in order
        got = pending.result()
        assert sending.log[-2:] == ["sent", "read"] and pending.result() is got
        assert got.hold == want.hold and np.array_equal(got.step, want.step, equal_nan=True)
        assert np.array_equal(plain.asked[i][HISTORY_KEY], sending.asked[i][HISTORY_KEY])
    with pytest.raises(PolicyLostError, match="gone"):
        a.select_action(obs_of(poses(1)[0]))
    lost = b.request_action(obs_of(poses(1)[0]))
    for _ in range(2):  # the same loss on every call, and the next tick may still be asked
        with pytest.raises(PolicyLostError, match="gone"):
            lost.result()
    assert lost.done
