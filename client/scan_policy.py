"""The client-side scan policy: what to execute each tick, in the sim harness or a robot's loop.

One object, the same in both, decides: `reset()` at the start of a scan, `select_action(obs)`
each tick. It keeps the scan memory, applies the step rule and the stop rule.

    policy = ServicePolicy(client, spec)
    policy.reset()
    while not (action := policy.select_action(obs)).stop:
        p_target = apply_delta(obs["pose"], action.step)   # then safety, IK, move, observe

`select_action(obs)` is `request_action(obs).result()`: a loop with work that does not depend
on this tick's action (the harness's contact check, the probe's counts, the expert's label)
can do it between the two, while the service computes (ServicePolicy sends the request in
`request_action` and waits in `result`); what is decided is the same either way.

Scan memory: each observed pose (camera frame) is kept; a spec with history_length L > 0 gets
`history` [L, 7] with entry j the pose of tick max(t - (L - j) * stride, 0) (contract.spec
`history_indices`), t the number of select_action calls since reset (the current pose is tick
t). The camera is assumed fixed during a scan (the poses are not re-expressed). The probe's
counts: `add_counts(n)` after a tick tells the policy what the probe counted there; a spec
that reads them (count_input) gets `count_rate` [L], their rates at the history's ticks
(contract.spec `count_rates`).
Step rule: the prediction spans N ticks; each tick executes frac * delta, frac = step_fraction
or 1 / N. Stop rules: "done" (the learned stop: done >= done_threshold for done_ticks ticks in
a row), "motion" (|delta_xyz| < stop_threshold_m for stop_ticks ticks in a row), "both" (either
ends the scan) or "auto" (done where the model gives it, else motion). A held tick (no usable
prediction) moves nothing and is no decision to stop: it restarts both counts.
Imports contract and numpy; client.policy_client only when ServicePolicy predicts.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from gammapilot.client.surface import surface_normal, turn_onto
from gammapilot.contract.pose import (
    POSE_DIM,
    align_sign,
    apply_delta,
    quat_normalize,
    quat_to_matrix,
)
from gammapilot.contract.spec import (
    COUNT_KEY,
    HISTORY_KEY,
    PolicySpec,
    count_rates,
    history_indices,
)

STOP_RULES = ("auto", "done", "motion", "both")
ORIENTATIONS = ("policy", "surface", "limit")  # ScanPolicyConfig.orientation
ANCHORS = ("pose", "command")  # ScanPolicyConfig.step_anchor


class PolicyLostError(RuntimeError):
    """The policy can no longer answer (service gone): the scan is aborted."""


class PolicyHoldError(RuntimeError):
    """No usable answer this tick (the service replied busy or with an error): hold."""


@dataclasses.dataclass(frozen=True)
class ScanPolicyConfig:
    """Step and stop rules. Units: m. stop_rule: one of STOP_RULES."""

    step_fraction: float | None = None  # of delta per tick; None: 1/N
    stop_rule: str = "auto"
    done_threshold: float = 0.5  # the learned stop: done >= this ...
    done_ticks: int = 2  # ... for this many ticks in a row
    stop_threshold_m: float = 0.0015  # the motion rule: |delta_xyz| below this ...
    stop_ticks: int = 5  # ... for this many ticks in a row
    # "policy": the model's rotation as it is; "surface": the model's target orientation turned
    # so the probe axis lies on the surface normal where the probe looks, fitted to the depth
    # image within surface_window_m (client.surface; needs the spec's camera K). Where no
    # normal can be fitted (no depth near the look point) the model's rotation stands.
    # "limit": the model's rotation as it is while its target axis lies within tilt_limit_deg
    # of that normal, turned back to the limit (no further) where it leans beyond it.
    orientation: str = "policy"
    surface_window_m: float = 0.003
    tilt_limit_deg: float = 10.0
    # where a tick's step starts (ScanPolicy.target_of): "command" (default), the target this
    # client commanded last while the reported pose is within anchor_tolerance_m of it (else
    # the pose); "pose", the tip pose the robot reports (the paper's p_target = p_t + step). A
    # robot that reports its pose late drags the probe back toward where it was under "pose";
    # "command" does not depend on how late the pose is, and on a pose that is not late it
    # scans as "pose" does (docs/results/2026-12-robustness.md)
    step_anchor: str = "command"
    anchor_tolerance_m: float = 0.01

    def __post_init__(self) -> None:
        if self.step_fraction is not None and not 0 < self.step_fraction <= 1:
            raise ValueError(f"step_fraction: must be in (0, 1], got {self.step_fraction!r}")
        if self.stop_rule not in STOP_RULES:
            raise ValueError(f"stop_rule: must be one of {STOP_RULES}, got {self.stop_rule!r}")
        if not 0 < self.done_threshold <= 1:
            raise ValueError(f"done_threshold: must be in (0, 1], got {self.done_threshold!r}")
        for name in ("done_ticks", "stop_ticks"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {getattr(self, name)!r}")
        if not self.stop_threshold_m >= 0:
            raise ValueError(f"stop_threshold_m: must be >= 0, got {self.stop_threshold_m!r}")
        if self.orientation not in ORIENTATIONS:
            raise ValueError(f"orientation: must be one of {ORIENTATIONS}, got "
                             f"{self.orientation!r}")
        if not self.surface_window_m > 0:
            raise ValueError(f"surface_window_m: must be > 0, got {self.surface_window_m!r}")
        if not 0 < self.tilt_limit_deg < 90:
            raise ValueError(f"tilt_limit_deg: must be in (0, 90), got {self.tilt_limit_deg!r}")
        if self.step_anchor not in ANCHORS:
            raise ValueError(f"step_anchor: must be one of {ANCHORS}, got {self.step_anchor!r}")
        if not self.anchor_tolerance_m > 0:
            raise ValueError(f"anchor_tolerance_m: must be > 0, got {self.anchor_tolerance_m!r}")


@dataclasses.dataclass(frozen=True)
class Guess:
    """What a policy's model answered for one observation.

    delta [7] (camera frame, p_{t+N} - p_t; translation [m]), its std [7] or None, and done in
    [0, 1] or None (no learned stop).
    """

    delta: np.ndarray
    std: np.ndarray | None = None
    done: float | None = None


@dataclasses.dataclass(frozen=True)
class Action:
    """One tick's decision.

    step [7]: what to execute now, p_target = apply_delta(pose, step) (zeros when held);
    delta [7]: the full N-step prediction, for telemetry (NaN where there was none); done: the
    model's stop probability (None: no learned stop, or held); std [7] or None; stop: end the
    scan after this tick; stop_reason: "done" (learned stop), "stopped" (motion rule) or "";
    hold: "" (an answer), "nan" (a non-finite one), "error" (the service could not answer) or
    "late" (no answer has arrived for this tick: the harness's reply perturbations).
    """

    step: np.ndarray
    delta: np.ndarray
    done: float | None = None
    stop: bool = False
    stop_reason: str = ""
    std: np.ndarray | None = None
    hold: str = ""

    @property
    def held(self) -> bool:
        """No usable prediction this tick: nothing moves."""
        return bool(self.hold)


Answer = Callable[[], Guess]  # the model's answer, when asked for (raises as predict does)


class PendingAction:
    """This tick's action while the model thinks.

    `result()` waits for the answer, applies the scan policy's rules and returns the Action (the
    same object on every call).
    """

    def __init__(self, policy: ScanPolicy, obs: Mapping[str, np.ndarray], answer: Answer):
        self._policy, self._obs, self._answer = policy, obs, answer
        self._action: Action | None = None
        self._lost: PolicyLostError | None = None

    @property
    def done(self) -> bool:
        """Whether result() has been called (the policy's counts have taken this answer)."""
        return self._action is not None or self._lost is not None

    def result(self) -> Action:
        """Return the Action (raises PolicyLostError when the policy can no longer answer)."""
        if self._lost is not None:
            raise self._lost
        if self._action is None:
            policy = self._policy
            try:
                guess = self._answer()
            except PolicyLostError as e:
                self._lost = e
                raise
            except PolicyHoldError:
                self._action = policy._held("error", np.full(POSE_DIM, np.nan))
                return self._action
            if policy.config.orientation != "policy":
                guess = policy.orient(self._obs, guess)
            self._action = policy.decide(guess)
        return self._action


class ScanPolicy:
    """Base of every scan policy: the scan memory and the step and stop rules.

    Subclasses give `predict(obs) -> Guess` (and may give `predict_async`, which asks now and
    answers later). `spec`: the model's contract (horizon N, history_length, history_stride,
    stop_output).
    """

    name = "policy"

    def __init__(self, spec: PolicySpec | None = None, config: ScanPolicyConfig | None = None):
        self.spec = spec or PolicySpec()
        self.config = config or ScanPolicyConfig()
        if self.config.orientation != "policy" and self.spec.camera_K is None:
            raise ValueError(f"orientation {self.config.orientation!r} needs the camera K to fit "
                             "the surface normal; this model's spec carries none")
        self._poses: list[np.ndarray] = []
        self._counts: list[float] = []  # per tick, NaN until add_counts gives it
        self._done_run = 0
        self._still_run = 0
        self._pending: PendingAction | None = None
        self._commanded: np.ndarray | None = None  # the last target_of, for step_anchor

    # --- the interface ----------------------------------------------------------------------

    def reset(self, episode: Any = None) -> None:
        """Start a scan: forget the poses seen and the stop counts.

        Args:
            episode: What a simulated scan knows beyond the observation (the harness's expert
                uses its plan); None on a robot.
        """
        self._poses = []
        self._counts = []
        self._done_run = 0
        self._still_run = 0
        self._pending = None
        self._commanded: np.ndarray | None = None

    def select_action(self, obs: Mapping[str, np.ndarray]) -> Action:
        """Return this tick's Action for an observation.

        Raises PolicyLostError when the policy can no longer answer.

        Args:
            obs: rgb uint8 [H, W, 3], depth float32 [H, W] [m], mask uint8 [H, W] and the tip
                pose float32 [7] (position [m]) in the camera frame.
        """
        return self.request_action(obs).result()

    def request_action(self, obs: Mapping[str, np.ndarray]) -> PendingAction:
        """Start this tick's decision and return it pending.

        The observation joins the scan memory and the model is asked (a ServicePolicy sends its
        request and returns at once); the PendingAction's `result()` gives the Action
        select_action would have. The previous tick's must have been taken first (the stop counts
        go tick by tick).

        Args:
            obs: The observation, as for `select_action`.
        """
        if self._pending is not None and not self._pending.done:
            raise RuntimeError("request_action: take the previous tick's result() first")
        self._poses.append(np.asarray(obs["pose"], np.float32).reshape(POSE_DIM).copy())
        self._counts.append(math.nan)
        query = dict(obs)
        if self.spec.history_length:
            query[HISTORY_KEY] = self.history()
        if self.spec.count_input:
            query[COUNT_KEY] = self.count_rate()
        self._pending = PendingAction(self, obs, self.predict_async(query))
        return self._pending

    def predict_async(self, obs: Mapping[str, np.ndarray]) -> Answer:
        """Ask the model now, hear it later.

        Returns a callable that returns predict(obs)'s Guess (or raises what predict raised). Here
        predict runs at once; ServicePolicy sends.
        """
        return _now(self.predict, obs)

    def orient(self, obs: Mapping[str, np.ndarray], guess: Guess) -> Guess:
        """Return `guess` with its target orientation turned onto the surface normal.

        The target orientation (pose + delta) is turned so the probe axis lies on the surface normal
        where the probe looks now (orientation "surface"), or within tilt_limit_deg of it
        (orientation "limit").

        Args:
            obs: The observation (its depth [m] and pose are used).
            guess: The model's answer for it.
        """
        delta = np.asarray(guess.delta, np.float64)
        if delta.shape != (POSE_DIM,) or not np.all(np.isfinite(delta)):
            return guess  # decide() holds on it
        pose = np.asarray(obs["pose"], np.float64).reshape(POSE_DIM)
        reach = self.spec.standoff_m or 0.03
        look = pose[:3] + reach * quat_to_matrix(pose[3:])[:, 2]
        n = surface_normal(obs["depth"], np.asarray(self.spec.camera_K), look,
                           self.config.surface_window_m)
        if n is None:
            return guess
        limit = self.config.orientation == "limit"
        within = np.radians(self.config.tilt_limit_deg) if limit else 0.0
        target = turn_onto(quat_normalize(pose[3:] + delta[3:]), n, within)
        target = target if target @ pose[3:] >= 0 else -target  # the pose's sign
        return dataclasses.replace(guess, delta=np.concatenate([delta[:3], target - pose[3:]]))

    def predict(self, obs: Mapping[str, np.ndarray]) -> Guess:
        """Return the model's answer for one observation (`history` too when the spec has one)."""
        raise NotImplementedError

    def reads_images(self) -> bool:
        """Whether select_action reads the observation's images (rgb, depth, mask).

        Not only its pose: a harness may render none for a policy that does not.
        """
        return True

    # --- scan memory ------------------------------------------------------------------------

    @property
    def tick(self) -> int:
        """Tick of the last observation (-1 before the first)."""
        return len(self._poses) - 1

    def history(self) -> np.ndarray:
        """Return the poses seen at history_indices(tick, L, stride) [L, 7], oldest first."""
        if not self._poses:
            raise RuntimeError("history: no observation since reset")
        idx = history_indices(self.tick, self.spec.history_length, self.spec.history_stride)
        return np.stack([self._poses[i] for i in idx]).astype(np.float32)

    def add_counts(self, counts: float) -> None:
        """Tell the policy the probe's counts over the last observed tick (at its pose).

        A policy that reads the counts (spec count_input) sends, from the next tick on, their
        rates at the history's ticks (`count_rate`); a tick never told is left out of its
        window (contract.spec.count_rates). Other policies keep them and send nothing.
        """
        if not self._poses:
            raise RuntimeError("add_counts: no observation since reset")
        n = float(counts)
        if not (math.isfinite(n) and n >= 0):
            raise ValueError(f"add_counts: counts must be finite and >= 0, got {counts!r}")
        self._counts[-1] = n

    def count_rate(self) -> np.ndarray:
        """Return the count rates [L] [counts/s] at the history's ticks, oldest first.

        contract.spec.count_rates of the counts told (add_counts) before this tick.
        """
        if not self._poses:
            raise RuntimeError("count_rate: no observation since reset")
        s = self.spec
        return count_rates(self._counts, self.tick, s.history_length, s.history_stride,
                           1.0 / s.control_rate_hz)

    # --- step and stop rules ----------------------------------------------------------------

    @property
    def step_fraction(self) -> float:
        """Share of the N-step delta executed per tick: step_fraction or 1 / N."""
        return self.config.step_fraction or 1.0 / self.spec.action_horizon

    def target_of(self, pose: np.ndarray, step: np.ndarray) -> np.ndarray:
        """Return the pose [7] to command this tick, and remember it.

        apply_delta(anchor, step): the anchor is the reported pose, or with step_anchor
        "command" the last commanded target while the pose is within anchor_tolerance_m of it
        (the first tick, a pose further off, a reset: the pose). Same frame as `pose`.

        Args:
            pose: The tip pose [7] the robot reports (position [m]).
            step: This tick's Action.step [7].
        """
        pose = np.asarray(pose, np.float64)
        anchor = pose
        last = self._commanded
        if (self.config.step_anchor == "command" and last is not None
                and float(np.linalg.norm(last[:3] - pose[:3])) <= self.config.anchor_tolerance_m):
            anchor = align_sign(last, pose)
        target = apply_delta(anchor, step)
        self._commanded = target
        return target

    def step_of(self, delta: np.ndarray) -> np.ndarray:
        """Apply the step rule: return what one tick executes of an N-step delta [7]."""
        return self.step_fraction * np.asarray(delta, np.float64)

    def decide(self, guess: Guess) -> Action:
        """Apply the step and stop rules to one answer (counts carry across ticks)."""
        delta = np.asarray(guess.delta, np.float64)
        if delta.shape != (POSE_DIM,) or not np.all(np.isfinite(delta)):
            shown = delta if delta.shape == (POSE_DIM,) else np.full(POSE_DIM, np.nan)
            return self._held("nan", shown)
        done = None if guess.done is None else float(guess.done)
        if done is not None and not np.isfinite(done):
            return self._held("nan", delta)
        use_done, use_motion = self._rules(done)
        self._done_run = self._done_run + 1 if (
            use_done and done is not None and done >= self.config.done_threshold) else 0
        small = use_motion and float(np.linalg.norm(delta[:3])) < self.config.stop_threshold_m
        self._still_run = self._still_run + 1 if small else 0
        reason = ("done" if self._done_run >= self.config.done_ticks
                  else "stopped" if self._still_run >= self.config.stop_ticks else "")
        std = None if guess.std is None else np.asarray(guess.std, np.float64)
        return Action(self.step_of(delta), delta, done, bool(reason), reason, std)

    def _rules(self, done: float | None) -> tuple[bool, bool]:
        """Return (learned stop on, motion rule on) for this answer."""
        rule = self.config.stop_rule
        if rule == "auto":
            has_done = done is not None or self.spec.stop_output
            return has_done, not has_done
        return rule in ("done", "both"), rule in ("motion", "both")

    def _held(self, hold: str, delta: np.ndarray) -> Action:
        self._done_run = self._still_run = 0
        return Action(np.zeros(POSE_DIM), np.asarray(delta, np.float64), hold=hold)


class ServicePolicy(ScanPolicy):
    """The learned policy behind the Zenoh inference service, through client.PolicyClient.

    The client is anything with `predict(obs) -> Prediction` and `info()`. `spec`: the served
    model's (None: read from the service's info card now).
    """

    name = "service"

    def __init__(
        self, client: Any, spec: PolicySpec | None = None, config: ScanPolicyConfig | None = None
    ):
        if spec is None:
            from gammapilot.client.policy_client import spec_from_info

            spec = spec_from_info(client.info())
        super().__init__(spec, config)
        self.client = client

    def predict(self, obs: Mapping[str, np.ndarray]) -> Guess:
        """Return the service's answer for one observation (its spec's keys only)."""
        query = {k: obs[k] for k in self.spec.obs_keys}
        return _guess(_client_call(self.client.predict, query))

    def predict_async(self, obs: Mapping[str, np.ndarray]) -> Answer:
        """Send the request now (the client's `submit`); the answer is read when asked for.

        A client without `submit` is asked at once (predict).
        """
        submit = getattr(self.client, "submit", None)
        if submit is None:
            return super().predict_async(obs)
        query = {k: obs[k] for k in self.spec.obs_keys}
        sent = _now(_client_call, submit, query)  # a request that cannot go out fails later
        return lambda: _guess(_client_call(sent().result))


def _now(fn: Callable[..., Any], *args: Any) -> Callable[[], Any]:
    """Run fn(*args) now; return a callable giving its value (or its PolicyHold/LostError)."""
    try:
        value = fn(*args)
    except (PolicyHoldError, PolicyLostError) as e:
        err = e

        def fail() -> Any:
            raise err

        return fail
    return lambda: value


def _client_call(fn: Callable[..., Any], *args: Any) -> Any:
    """Call fn(*args), the client's failures turned into the scan policy's.

    A busy or error reply holds this tick (PolicyHoldError), anything else ends the scan
    (PolicyLostError).
    """
    from gammapilot.client.policy_client import PolicyClientError, ServerError
    from gammapilot.contract.errors import ContractError

    try:
        return fn(*args)
    except ServerError as e:  # busy, or an error reply: this tick only
        raise PolicyHoldError(f"{e.code}: {e}") from None
    except (PolicyClientError, ContractError) as e:  # timeouts, no service, garbled replies
        raise PolicyLostError(str(e)) from None


def _guess(pred: Any) -> Guess:
    """Convert a client Prediction to a Guess (done None: protocol 1, or a model without a stop)."""
    done = getattr(pred, "done", None)
    return Guess(
        np.asarray(pred.delta, np.float64),
        np.asarray(pred.std, np.float64),
        None if done is None else float(np.asarray(done).reshape(-1)[0]),
    )
