"""The closed-loop rollout harness: render, ask a scan policy, filter its action, move the robot.

The scan policy (client.scan_policy) gives this tick's action; it passes through the safety
filter and Pinocchio IK. Every tick is published on Zenoh and may be handed to a recorder
(DAgger).

Episodes are drawn exactly as the generator draws demonstrations (scene, target area, camera,
lighting) but from other seed streams: episode e of stream "held_out" uses rng([seed, HELD_OUT
+ e]), of "train" rng([seed, TRAIN_STREAM + e]) and of "valid" rng([seed, VALID_STREAM + e]),
while demonstration i uses rng([seed, i]), so no episode is a training demonstration.

Each tick: observe (render, tip pose in the camera frame with the demonstrations' sign
convention), ask the policy (a ServicePolicy's request goes out and the service computes while
the harness goes on: contact, the probe axis on the tissue and its standoff, the probe's counts
and the expert's action from the same state, none of which depends on the policy's answer),
decide (the policy's Action; with probability beta the expert's is executed, drawn from
rng([seed, stream + e, 7])), actuate (p_target = apply_delta(pose, step), clamped by
sim_harness.safety, IK), record. The policy
ends the scan (Action.stop: "done" by its learned stop, "stopped" by the motion rule); else
"time_limit", or "service_lost: ..." when the policy can no longer answer. A held tick (IK
failure, non-finite or no prediction) holds position and is counted.

run_rollouts is the whole of `gammapilot rollout` as a function: it opens the Zenoh session,
connects to the service, declares the telemetry publishers and runs each policy's episodes
(the command only maps its flags to the arguments).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from gammapilot.client.gamma import probe_axis
from gammapilot.client.scan_policy import (
    Action,
    Guess,
    PolicyHoldError,
    PolicyLostError,
    ScanPolicy,
    ScanPolicyConfig,
    ServicePolicy,
)
from gammapilot.common.zenoh_config import ZenohSettings
from gammapilot.contract import keys
from gammapilot.contract.pose import align_sign, quat_rotate
from gammapilot.contract.spec import DONE_WITHIN_M, PolicySpec, remaining_path_m
from gammapilot.contract.telemetry import STEP_FLAGS
from gammapilot.sim_harness.collect import (
    COUNT_DRAWS,
    Episode,
    GeneratorConfig,
    draw_episode,
    world_for,
)
from gammapilot.sim_harness.perturbation import Perturbation
from gammapilot.sim_harness.perturber import EpisodePerturber
from gammapilot.sim_harness.radiotracer import ProbeCounter
from gammapilot.sim_harness.refine import episode_posterior, with_settings
from gammapilot.sim_harness.safety import Z_AXIS, SafetyConfig, SafetyFilter
from gammapilot.sim_harness.scenes import SceneSpec

HELD_OUT = 1_000_000  # episode seeds start here; demonstration indices stay below
TRAIN_STREAM = 2_000_000  # DAgger's training draws
VALID_STREAM = 3_000_000  # DAgger's model selection
STREAMS = {"held_out": HELD_OUT, "train": TRAIN_STREAM, "valid": VALID_STREAM}
BETA_DRAWS = 7  # third seed word of the expert-or-policy draws: rng([seed, stream + e, 7])
# a hand-off's moves end the scan ("stopped") when the planner has got no further along them
# for this long [s]: a turn the arm does not follow, where the pass comes back near itself
HANDOFF_STUCK_S = 3.0

__all__ = [
    "BETA_DRAWS", "HELD_OUT", "POLICY_NAMES", "STREAMS", "TRAIN_STREAM", "VALID_STREAM",
    "Action", "ExpertPolicy", "ExpertTracker", "Harness", "ModelMismatchError",
    "PolicyHoldError", "PolicyLostError", "RolloutConfig", "ScanPolicy", "ScanPolicyConfig",
    "ServicePolicy", "TickRecord", "ZeroPolicy", "check_model_fits", "run_rollouts",
    "wait_for_subscriber",
]


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Closed-loop settings. Units: s.

    The step and stop rules belong to the policy (client.scan_policy.ScanPolicyConfig), the
    clamps to `safety`.
    """

    episodes: int = 3
    seed: int = 0  # the dataset's seed: episodes use the other streams of the same seed
    time_limit_factor: float = 2.0  # of the expert's duration
    telemetry_images: bool = True
    # the depth image too (telemetry version 3; for `metrics --rrd`): off by default, so the
    # telemetry stays version 2 for metrics clients that read no other
    telemetry_depth: bool = False
    safety: SafetyConfig = dataclasses.field(default_factory=SafetyConfig)
    # the expert that labels every state (and acts with probability beta): "plan" follows the
    # planned raster from the nearest point; "revisit" also goes back to skipped stretches
    # (ExpertTracker; DAgger's relabelling)
    expert: str = "plan"
    # which draws the episodes are: "held_out" (what reports score), "valid" (the dataset's
    # validation demonstrations' episodes: tune on these) or "train"
    stream: str = "held_out"
    # what a real robot sees that the simulator does not (sim_harness.perturb; default: none)
    perturbation: Perturbation = dataclasses.field(default_factory=Perturbation)
    # keep client.posterior.NodePosterior over the target area, updated from every tick's
    # counts (timed as the part "posterior"; its last state in the summary's `posterior`)
    posterior: bool = False
    # when the learned policy's stop fires, the planner looks again where the counts of its
    # scan leave a node open (the generator's refine moves, GeneratorConfig.refine, planned
    # from the executed ticks), then the scan ends: the learned raster, the count-aware
    # expert's second looks (their ticks executed "planner", the summary's `handoff`)
    handoff: bool = False
    # (RefineConfig field, value) pairs the hand-off plans with, over the refine moves' and
    # sim_harness.refine.HANDOFF_SETTINGS (`rollout --handoff-set`)
    handoff_settings: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if self.stream not in STREAMS:
            raise ValueError(f"stream: one of {', '.join(STREAMS)}, got {self.stream!r}")
        if self.expert not in ("plan", "revisit"):
            raise ValueError(f"expert: 'plan' or 'revisit', got {self.expert!r}")
        if self.episodes < 1:
            raise ValueError(f"episodes: must be >= 1, got {self.episodes}")
        if not self.time_limit_factor > 0:
            raise ValueError(f"time_limit_factor: must be > 0, got {self.time_limit_factor}")


class ExpertTracker:
    """The expert's dp from the current state, and its stop label there.

    The dp heads for the nearest point of the planned path (searched forward from the last one,
    so crossings and turns do not send it back), N ticks ahead, expressed as a camera-frame delta
    from the current pose.

    `revisit` (DAgger's relabelling): the tracker also remembers which planned points the tip
    has passed within `covered_m` of. When a stretch of at least `gap_m` of the plan behind
    the tip was never passed (a skipped line, a premature turn), the dp heads back to that
    stretch's start, at the plan's own N-step length, and the scan is not done until no such
    stretch is left; the plan alone would tell a state that skipped a line to go on.
    """

    def __init__(self, episode: Episode, horizon: int, revisit: bool = False,
                 covered_m: float = 0.0165, gap_m: float = 0.01):
        self.planned = episode.planned.pose_world
        # where the refine passes begin (GeneratorConfig.refine; the plan's end without them)
        self.refine_from = int(episode.info.get("raster_ticks", len(self.planned)))
        self.camera = episode.camera
        self.n = horizon
        self.k = 0
        self._remaining_m = remaining_path_m(self.planned[:, :3])
        self._located: np.ndarray | None = None
        self.revisit, self.covered_m, self.gap_m = revisit, covered_m, gap_m
        self.covered = np.zeros(len(self.planned), bool)
        pos = self.planned[:, :3]
        steps = np.linalg.norm(pos[horizon:] - pos[:-horizon], axis=1) if len(pos) > horizon \
            else np.linalg.norm(pos[-1:] - pos[:1], axis=1)
        self._step_m = float(max(np.median(steps), 1e-3))
        self._along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0),
                                                                      axis=1))])

    def locate(self, tip_pose_world: np.ndarray) -> int:
        """Return the index of the planned point the tip is at (and remember it)."""
        tip = np.asarray(tip_pose_world, np.float64)
        if self._located is not None and np.array_equal(tip, self._located):
            return self.k  # the same state again: no second step of the forward search
        pos = self.planned[:, :3]
        lo, hi = max(self.k - self.n, 0), min(self.k + 3 * self.n + 1, len(pos))
        d = np.linalg.norm(pos[lo:hi] - tip[:3], axis=1)
        k = lo + int(np.argmin(d))
        if hi > self.refine_from:
            # the refine passes may come back near themselves (a pass on a steep slope that
            # ends where it turned): there, of points about as near (10 um), the furthest
            # along, or the tip at the plan's end would be taken for a point before it (the
            # raster keeps the first, as its labels always did)
            k = lo + int(np.flatnonzero(d <= d.min() + 1e-5)[-1])
        d_all = np.linalg.norm(pos - tip[:3], axis=1)
        if d.min() > d_all.min() + 0.01:  # far off the window: relocate anywhere on the path
            k = int(np.argmin(d_all))
        self.covered |= d_all < self.covered_m
        self.k, self._located = k, tip.copy()
        return k

    def gap(self) -> int | None:
        """Return the first planned point of the first skipped stretch behind the tip, else None.

        With `revisit` only: a stretch behind the tip (before the located point) at least `gap_m`
        long that the tip never passed.
        """
        if not self.revisit:
            return None
        missed = ~self.covered[: self.k]
        if not missed.any():
            return None
        # runs of missed points: starts and ends (exclusive)
        edges = np.diff(np.concatenate([[0], missed.astype(np.int8), [0]]))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        for a, b in zip(starts, ends, strict=True):
            if self._along[b - 1] - self._along[a] >= self.gap_m:
                return int(a)
        return None

    def delta(self, tip_pose_world: np.ndarray, pose_cam: np.ndarray | None = None) -> np.ndarray:
        """Return the expert's dp [7] from the current tip pose, so p_t + dp reaches the target.

        Args:
            tip_pose_world: The tip pose [7] in the world (position [m]).
            pose_cam: That pose in the camera frame with the sign the policy saw (default:
                computed, qw >= 0).
        """
        k = self.locate(tip_pose_world)
        g = self.gap()
        target = self.planned[g if g is not None else min(k + self.n, len(self.planned) - 1)]
        now_cam = (
            align_sign(self.camera.pose_in_camera(tip_pose_world))
            if pose_cam is None
            else np.asarray(pose_cam, np.float64)
        )
        target_cam = align_sign(self.camera.pose_in_camera(target), now_cam)
        dp = target_cam - now_cam
        if g is not None:  # back to the gap at the plan's pace
            dp = dp * min(1.0, self._step_m / max(float(np.linalg.norm(dp[:3])), 1e-9))
        return dp

    def remaining_m(self, tip_pose_world: np.ndarray | None = None) -> float:
        """Planned path length [m] left from the tip's point (default: the last located)."""
        k = self.k if tip_pose_world is None else self.locate(tip_pose_world)
        return float(self._remaining_m[k])

    def done_label(self, tip_pose_world: np.ndarray | None = None) -> bool:
        """Return the learned stop's label: whether less than DONE_WITHIN_M of the plan is left.

        With `revisit`, also no stretch of it may have been skipped.
        """
        return self.remaining_m(tip_pose_world) < DONE_WITHIN_M and self.gap() is None

    def left_label_m(self) -> float:
        """Return what the stop label reads, as a distance [m].

        The planned path left from the last located point, infinite while a stretch is skipped (the
        graded "soft" label of GammaPolicyConfig.stop_label is 0.5 ** (left / DONE_WITHIN_M)).
        """
        return self.remaining_m() if self.gap() is None else math.inf


class ExpertPolicy(ScanPolicy):
    """The planner itself, in the loop: the upper bound.

    Its done is the stop label (1 where less than DONE_WITHIN_M of the plan is left), so it stops
    by the learner's rule.
    """

    name = "expert"

    def __init__(self, horizon: int, config: ScanPolicyConfig | None = None,
                 revisit: bool = False):
        # the learner's step and stop rules, but the plan's own orientation
        config = None if config is None else dataclasses.replace(config, orientation="policy")
        super().__init__(PolicySpec(action_horizon=horizon, stop_output=True), config)
        self.tracker: ExpertTracker | None = None
        self.revisit = revisit  # see ExpertTracker

    def reset(self, episode: Episode | None = None) -> None:
        """Start an episode: track its planned path (the expert needs the episode)."""
        if episode is None:
            raise ValueError("ExpertPolicy.reset: the expert needs the episode (its plan)")
        super().reset()
        self.tracker = ExpertTracker(episode, self.spec.action_horizon, self.revisit)

    def reads_images(self) -> bool:
        """Return False: the expert reads the pose alone (and its plan)."""
        return False

    def predict(self, obs: Mapping[str, np.ndarray]) -> Guess:
        """Return the expert's dp toward the plan and its stop label."""
        pose_cam = np.asarray(obs["pose"], np.float64)
        tip_world = self.tracker.camera.pose_in_world(pose_cam)
        delta = self.tracker.delta(tip_world, pose_cam)
        return Guess(delta, done=float(self.tracker.done_label()))


class ZeroPolicy(ScanPolicy):
    """Never moves: the lower bound (it stops by the motion rule)."""

    name = "zero"

    def reads_images(self) -> bool:
        """Return whether its orientation rule turns the probe onto the surface (the depth)."""
        return self.config.orientation in ("surface", "limit")

    def predict(self, obs: Mapping[str, np.ndarray]) -> Guess:
        """Return a zero delta."""
        return Guess(np.zeros(7))


@dataclasses.dataclass
class TickRecord:
    """One closed-loop tick, as DAgger and the telemetry need it.

    obs: what the policy saw (rgb, depth, mask, pose float32 [7], camera frame; its history
    follows from the poses by contract.spec.history_indices); tip_pose_world [7];
    tip_pose_cam [7] (float64, the sign convention of obs); policy_delta [7] (NaN: no answer),
    policy_done (None: no learned stop); expert_delta [7] (the expert's dp from this state,
    camera frame, same sign convention), expert_done (its stop label); executed: "policy",
    "expert" or "planner" (the second looks after a hand-off, RolloutConfig.handoff);
    step [7]: the executed step before the safety filter (zeros when held);
    standoff_m, tilt_rad, hit_xy [2]: the probe axis on the tissue (NaN: it misses); flags:
    STEP_FLAGS -> bool; stop_reason: "done", "stopped" or "" (the scan goes on).
    """

    tick: int
    time_s: float
    obs: dict[str, np.ndarray]
    tip_pose_world: np.ndarray
    tip_pose_cam: np.ndarray
    policy_delta: np.ndarray
    policy_done: float | None
    expert_delta: np.ndarray
    expert_done: bool
    executed: str
    step: np.ndarray
    standoff_m: float
    tilt_rad: float
    hit_xy: np.ndarray
    flags: dict[str, bool]
    K: np.ndarray
    T_world_cam: np.ndarray
    stop_reason: str = ""
    counts: int | None = None  # the gamma probe's counts over this tick (None: not simulated)
    expert_left_m: float = math.inf  # the plan left behind the stop label (ExpertTracker)

    def to_telemetry(self, images: bool = True, depth: bool = False) -> dict[str, np.ndarray]:
        """Return the step message's tensors (contract.telemetry STEP_SPEC).

        rgb and mask come with `images`, the depth image with `depth`.
        """
        tensors = {
            "tick": np.array([self.tick], np.int64),
            "time_s": np.array([self.time_s]),
            "tip_pose_world": self.tip_pose_world,
            "tip_pose_cam": self.tip_pose_cam,
            "pred_delta": np.asarray(self.policy_delta, np.float32),
            "expert_delta": self.expert_delta,
            "standoff_m": np.array([self.standoff_m]),
            "tilt_rad": np.array([self.tilt_rad]),
            "hit_xy": self.hit_xy,
            "flags": np.array([self.flags[f] for f in STEP_FLAGS], np.uint8),
            "K": self.K,
            "T_world_cam": self.T_world_cam,
        }
        if images:
            tensors["rgb"], tensors["mask"] = self.obs["rgb"], self.obs["mask"]
        if depth:
            tensors["depth"] = self.obs["depth"]
        if self.counts is not None:
            tensors["counts"] = np.array([self.counts], np.int64)
        return tensors


@dataclasses.dataclass
class _Seen:
    """What observe() found this tick (and sense() added)."""

    tick: int
    obs: dict[str, np.ndarray]
    tip: np.ndarray
    pose_cam: np.ndarray
    flags: dict[str, bool]
    axis: Any = None  # sim_harness.world.AxisHit
    counts: int | None = None


Recorder = Callable[[TickRecord], None]


class _EpisodeRun:
    """One episode's state and its steps per tick: observe, decide, actuate, record."""

    def __init__(self, harness: Harness, policy: ScanPolicy, episode: int, world, ep: Episode,
                 beta: float, stream: str, recorder: Recorder | None):
        gen, cfg = harness.gen, harness.cfg
        self.harness, self.policy, self.index, self.stream = harness, policy, episode, stream
        self.world, self.ep, self.beta, self.recorder = world, ep, beta, recorder
        self.dt = 1.0 / gen.expert.control_rate_hz
        self.limit_ticks = math.ceil(cfg.time_limit_factor * len(ep.planned.time_s))
        self.safety = SafetyFilter(cfg.safety, world, world.scene.bounds)
        self.expert = ExpertPolicy(gen.action_horizon, getattr(policy, "config", None),
                                   revisit=cfg.expert == "revisit")
        # the camera the image is rendered with, and the one the robot believes it has (the
        # told tip pose is in its frame, the policy's answer goes back through it)
        self.perturber = (EpisodePerturber(cfg.perturbation, ep.camera,
                                           [cfg.seed, STREAMS[stream] + episode], self.dt)
                          if cfg.perturbation.active else None)
        self.render_camera = ep.camera if self.perturber is None else \
            self.perturber.render_camera
        self.told_camera = ep.camera if self.perturber is None else self.perturber.told_camera
        # this tick's: the tissue moving against the robot moves the robot's frame (and its
        # camera, unless the camera follows the tissue) in the world by base_offset [m]; the
        # episode starts with the robot where kin has it (Harness.draw put it there)
        self.render_t, self.told_t, self.base_offset = (self.render_camera, self.told_camera,
                                                        np.zeros(3))
        # what the robot knows of the episode: the camera it believes (the expert plans in the
        # world and reads the tip through that camera, as it is told it)
        known = ep if self.told_camera is ep.camera else \
            dataclasses.replace(ep, camera=self.told_camera)
        self.expert.reset(known)
        policy.reset(known)
        self.draws = np.random.default_rng([cfg.seed, STREAMS[stream] + episode, BETA_DRAWS])
        self.q = world.kin.solve_ik(ep.planned.pose_world[0], world.kin.home_q).q
        self.prev_cam: np.ndarray | None = None
        self.counts = {f: 0 for f in STEP_FLAGS}
        self.expert_ticks = 0
        self.timing = {"render": 0.0, "policy": 0.0, "ik": 0.0, "safety": 0.0, "telemetry": 0.0,
                       "checks": 0.0, "expert": 0.0}
        self.counter = episode_counter(gen, world, ep, cfg.seed, stream, episode)
        self.posterior = (episode_posterior(gen, world, ep)
                          if cfg.posterior and self.counter is not None else None)
        # a policy that reads no image (the expert, the zero reference) gets none rendered,
        # unless the telemetry, a recorder or a perturbation takes the frames: the same
        # episode without most of its CPU time
        self.renders = (policy.reads_images() or recorder is not None
                        or self.perturber is not None or cfg.telemetry_images
                        or cfg.telemetry_depth)
        # RolloutConfig.handoff (the learned policy's: the references run as they are): the
        # ticks so far (true tip pose, where its axis met the tissue, counts), then the
        # planner that takes over (an ExpertPolicy on the moves)
        self.handoff = (cfg.handoff and self.counter is not None and gen.refine.move != "none"
                        and not isinstance(policy, ExpertPolicy | ZeroPolicy))
        self.scanned: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = []
        self.handed: ExpertPolicy | None = None
        self.handoff_info: dict[str, Any] | None = (
            {"tick": None, "rounds": 0, "moves": 0, "plan_s": 0.0} if self.handoff else None)
        self.handoff_tries = 0  # rounds planned (with moves or without)
        self.handoff_reach = (-1, 0)  # (the furthest point of the moves reached, its tick)

    def observe(self, tick: int) -> _Seen:
        """Render and read the tip pose.

        The pose follows the demonstrations' sign convention: first qw >= 0, then sign-continuous.
        """
        world, ep = self.world, self.ep
        world.set_joints(self.q)
        if self.perturber is not None and self.perturber.p.breathing:
            pert = self.perturber
            self.base_offset = -pert.breath(tick * self.dt)
            world.set_base_offset(self.base_offset)
            self.told_t = pert.shifted(self.told_camera, self.base_offset)
            self.render_t = (pert.shifted(self.render_camera, self.base_offset)
                             if pert.p.breath_camera == "robot" else self.render_camera)
        tip = world.tip_pose()
        if not self.renders:
            pose_cam = align_sign(self.told_t.pose_in_camera(tip), self.prev_cam)
            self.prev_cam = pose_cam
            return _Seen(tick, {"pose": pose_cam.astype(np.float32)}, tip, pose_cam,
                         {f: False for f in STEP_FLAGS})
        t0 = time.perf_counter()
        frame = world.render(self.render_t, ep.polygon, ep.light, ep.tint_rgb)
        self.timing["render"] += time.perf_counter() - t0
        rgb, depth, told = frame.rgb, frame.depth, tip
        if self.perturber is not None:
            t0 = time.perf_counter()
            rgb, depth = self.perturber.image(rgb, depth)
            told = self.perturber.reported_tip(tip)
            self.timing["perturb"] = self.timing.get("perturb", 0.0) + time.perf_counter() - t0
        pose_cam = align_sign(self.told_t.pose_in_camera(told), self.prev_cam)
        self.prev_cam = pose_cam
        obs = {"rgb": rgb, "depth": depth, "mask": frame.mask,
               "pose": pose_cam.astype(np.float32)}
        return _Seen(tick, obs, tip, pose_cam, {f: False for f in STEP_FLAGS})

    def sense(self, seen: _Seen) -> None:
        """Sense what the state shows beside the image.

        Contact, the probe axis on the tissue, the probe's counts over this tick.
        """
        t0 = time.perf_counter()
        seen.flags["contact"] = self.world.tissue_distance(0.01) <= 0.0
        seen.axis = self.world.axis_hit(seen.tip)
        self.timing["checks"] += time.perf_counter() - t0
        seen.counts = self.count(seen.tip)
        if seen.counts is not None:
            self.policy.add_counts(seen.counts)  # a count-aware policy sends them next tick
        if self.handoff and np.isfinite(seen.axis.standoff_m):
            self.scanned.append((seen.tip, seen.axis.position, seen.axis.normal, seen.counts))

    def decide(self, seen: _Seen) -> tuple[Action, Action, str]:
        """Return (the policy's action, the expert's, which one is executed).

        The policy is asked every tick, so its memory stays continuous; while it answers (a
        ServicePolicy's request is out) the harness senses and asks the expert. Raises
        PolicyLostError.
        """
        t0 = time.perf_counter()
        pending = self.policy.request_action(seen.obs)
        asked = time.perf_counter() - t0
        self.sense(seen)
        t0 = time.perf_counter()
        expert = self.expert.select_action(seen.obs)
        t1 = time.perf_counter()
        action = pending.result()
        self.timing["policy"] += asked + time.perf_counter() - t1
        self.timing["expert"] += t1 - t0
        seen.flags["hold_error"] = action.hold == "error"
        seen.flags["hold_nan"] = action.hold == "nan"
        executed = "expert" if self.draws.random() < self.beta else "policy"
        return action, expert, executed

    def replied(self, tick: int, action: Action) -> Action:
        """Return the policy's answer the client acts on this tick.

        This tick's, unless the answers come late or get lost (sim_harness.perturb): then the
        newest that has arrived, else the last one again (on_missing "keep") or a hold.
        """
        if self.perturber is None or not self.perturber.p.replies_fail:
            return action
        got, status = self.perturber.replies.deliver(tick, action)
        if status == "fresh":
            return got
        if status == "stale":
            return dataclasses.replace(got, stop=False, stop_reason="")
        return Action(np.zeros(7), np.full(7, np.nan), hold="late")

    def step_of(self, action: Action, expert: Action, executed: str) -> Action:
        """Return the executed action: the policy's, or the expert's delta under its step rule."""
        if executed == "policy":
            return action
        step_rule = getattr(self.policy, "step_of", self.expert.step_of)
        return dataclasses.replace(expert, step=step_rule(expert.delta))

    def actuate(self, seen: _Seen, chosen: Action) -> None:
        """Move toward apply_delta(pose, step) through the safety filter and IK.

        A held action or an IK failure holds position.
        """
        if chosen.held:
            return
        t0 = time.perf_counter()
        acting = self.policy if self.handed is None else self.handed
        target_cam = acting.target_of(seen.pose_cam, chosen.step)  # its client's anchor
        target, clamps = self.safety.filter(seen.tip, self.told_t.pose_in_world(target_cam))
        seen.flags["clamped_step"] = clamps.step
        seen.flags["clamped_workspace"] = clamps.workspace
        seen.flags["clamped_standoff"] = clamps.standoff
        t1 = time.perf_counter()
        kin = self.world.kin
        if np.any(self.base_offset):  # kin's frame is the unmoved base's
            target = np.concatenate([target[:3] - self.base_offset, target[3:]])
        r = kin.solve_ik(target, self.q)
        if r.ok:
            self.q = kin.limit_step(self.q, r.q, self.dt)
        else:
            seen.flags["hold_ik"] = True
        self.timing["safety"] += t1 - t0
        self.timing["ik"] += time.perf_counter() - t1

    def record(self, seen: _Seen, action: Action, expert: Action, executed: str,
               chosen: Action) -> TickRecord:
        """Count the flags, publish the tick, hand it to the recorder."""
        for f, v in seen.flags.items():
            self.counts[f] += int(v)
        self.expert_ticks += executed == "expert"
        axis = seen.axis
        rec = TickRecord(
            tick=seen.tick, time_s=seen.tick * self.dt, obs=seen.obs, tip_pose_world=seen.tip,
            tip_pose_cam=seen.pose_cam, policy_delta=action.delta, policy_done=action.done,
            expert_delta=expert.delta, expert_done=bool(expert.done), executed=executed,
            step=chosen.step, standoff_m=axis.standoff_m, tilt_rad=axis.tilt_rad,
            hit_xy=axis.position[:2].copy(), flags=seen.flags, K=self.ep.camera.K,
            T_world_cam=self.render_t.T_world_cam, stop_reason=chosen.stop_reason,
            expert_left_m=self.expert.tracker.left_label_m(), counts=seen.counts,
        )
        t0 = time.perf_counter()
        publish = self.harness.publish
        if publish is not None:
            cfg = self.harness.cfg
            publish("step", rec.to_telemetry(cfg.telemetry_images, cfg.telemetry_depth),
                    self.index)
        self.timing["telemetry"] += time.perf_counter() - t0
        if self.recorder is not None:
            self.recorder(rec)
        return rec

    def count(self, tip_pose_world: np.ndarray) -> int | None:
        """Return the probe's counts over this tick at this pose (None without a counter)."""
        if self.counter is None:
            return None
        t0 = time.perf_counter()
        n = int(self.counter.counts(tip_pose_world)[0])
        t1 = time.perf_counter()
        self.timing["counts"] = self.timing.get("counts", 0.0) + t1 - t0
        if self.posterior is not None:  # what the counts so far say, this tick's added
            self.posterior.update(tip_pose_world[None, :3], probe_axis(tip_pose_world[None]),
                                  [n], self.dt)
            self.timing["posterior"] = (self.timing.get("posterior", 0.0)
                                        + time.perf_counter() - t1)
        return n

    def tick(self, tick: int) -> TickRecord:
        """One tick: observe, decide, actuate, record (raises PolicyLostError)."""
        return self.finish(self.observe(tick))

    def finish(self, seen: _Seen) -> TickRecord:
        """Finish a tick after observe: decide, actuate, record (the Gymnasium env's step).

        Raises PolicyLostError.
        """
        if self.handed is not None:
            return self.second_look(seen)
        action, expert, executed = self.decide(seen)
        chosen = self.step_of(self.replied(seen.tick, action), expert, executed)
        if chosen.stop and self.handoff and not self.handoff_tries and self.hand_off(seen.tick):
            chosen = dataclasses.replace(chosen, stop=False, stop_reason="")
        self.actuate(seen, chosen)
        return self.record(seen, action, expert, executed, chosen)

    def hand_off(self, tick: int) -> bool:
        """Plan a round of second looks over the counts so far; True when it has any moves.

        Called when the learned policy's stop fires, and again where a round's moves end while
        RefineConfig.rounds allows: each round is planned from every tick's counts so far (the
        learned policy's and the earlier rounds'). While a round lasts the planner (an
        ExpertPolicy on its moves alone, through the camera the robot believes) acts; its end
        ends the scan by the policy's stop rule.
        """
        from gammapilot.sim_harness.refine import (
            executed_path,
            executed_scan,
            handoff_settings,
            moves_after,
        )

        info = self.handoff_info
        info["tick"] = tick if info["tick"] is None else info["tick"]
        self.handoff_tries += 1
        if len(self.scanned) < 2:
            return False
        tips, surfaces, normals, counts = (np.array(c) for c in zip(*self.scanned, strict=True))
        t0 = time.perf_counter()
        path = executed_path(tips, surfaces, normals, self.dt)
        gen = self.harness.gen
        gen = dataclasses.replace(gen, refine=handoff_settings(
            gen.refine, self.harness.cfg.handoff_settings))
        ext, moves = moves_after(path, executed_scan(path, counts, self.dt), self.world,
                                 self.ep, gen)
        info["plan_s"] += time.perf_counter() - t0
        self.timing["handoff"] = self.timing.get("handoff", 0.0) + time.perf_counter() - t0
        if ext is None:
            return False
        info["rounds"] += 1
        info["moves"] += moves
        # the moves are a plan, held to the plan's limit: time_limit_factor x their duration
        # from here (the episode's own limit where that is later)
        self.limit_ticks = max(self.limit_ticks, tick + 1 + math.ceil(
            self.harness.cfg.time_limit_factor * len(ext.time_s)))
        known = self.expert.tracker.camera
        ep = dataclasses.replace(self.ep, planned=ext, camera=known,
                                 info={**self.ep.info, "raster_ticks": 0})
        self.handed = ExpertPolicy(self.harness.gen.action_horizon,
                                   getattr(self.policy, "config", None))
        self.handed.reset(ep)
        self.handoff_reach = (-1, tick)
        return True

    def second_look(self, seen: _Seen) -> TickRecord:
        """One tick of the planner's second looks after a hand-off: sense, follow, record."""
        self.sense(seen)
        expert = self.expert.select_action(seen.obs)
        chosen = self.handed.select_action(seen.obs)
        far, since = self.handoff_reach
        k = self.handed.tracker.k
        self.handoff_reach = (k, seen.tick) if k > far else (far, since)
        if not chosen.stop and (seen.tick - self.handoff_reach[1]) * self.dt >= HANDOFF_STUCK_S:
            self.handoff_info["stuck"] = seen.tick  # it gets no further: the scan ends
            chosen = dataclasses.replace(chosen, stop=True, stop_reason="stopped")
        elif chosen.stop and self.handoff_tries < self.harness.gen.refine.rounds \
                and self.hand_off(seen.tick):  # the next round, from where this one ended
            chosen = dataclasses.replace(chosen, stop=False, stop_reason="")
        self.actuate(seen, chosen)
        return self.record(seen, chosen, expert, "planner", chosen)


class Harness:
    """Runs episodes of a scan policy on one world per scene.

    `publish(kind, payload, episode)` is called with every step's tensors and every summary
    (telemetry), or nothing when None.
    """

    DRAWS_KEPT = 64  # episodes remembered by draw(): every policy of a rollout runs them

    def __init__(self, gen: GeneratorConfig, cfg: RolloutConfig, publish=None):
        self.gen = gen
        self.cfg = cfg
        self.publish = publish
        self._worlds: dict[Any, Any] = {}
        self._draws: dict[tuple, Episode] = {}

    def draw(
        self, episode: int, scene: int | str | None = None, stream: str = "held_out"
    ) -> tuple[Any, Episode]:
        """Return the world and the episode of draw `episode` of a seed stream.

        The expert can execute it. A draw is a function of its seed, scene and the generator
        config, so the last DRAWS_KEPT are kept: the next policy on the same episode skips the
        expert's tracking (about a second each).
        """
        if stream not in STREAMS:
            raise ValueError(f"stream: must be one of {sorted(STREAMS)}, got {stream!r}")
        scene = self.gen.scenes[episode % len(self.gen.scenes)] if scene is None else scene
        world = world_for(scene, self._worlds)
        # the robot where kin has it, whatever an episode before left (breathing moves it)
        world.set_base_offset(np.zeros(3))
        key = (self.cfg.seed, stream, episode, repr(scene), repr(self.gen))
        ep = self._draws.pop(key, None)
        if ep is None:
            rng = np.random.default_rng([self.cfg.seed, STREAMS[stream] + episode])
            world.reset_renderer()  # the same draw whatever the world rendered before
            ep, _, _ = draw_episode(world, rng, self.gen, record=False,
                                    counts_rng=episode_counts_rng(self.cfg.seed, stream, episode))
        self._draws[key] = ep  # the newest last: the oldest goes first
        while len(self._draws) > self.DRAWS_KEPT:
            del self._draws[next(iter(self._draws))]
        return world, ep

    def run_episode(
        self,
        policy: ScanPolicy,
        episode: int,
        run: str = "run",
        scene: int | str | None = None,
        render_size: tuple[int, int] | None = None,
        beta: float = 0.0,
        recorder: Recorder | None = None,
        stream: str = "held_out",
        end_on: str = "policy",
        overrun_ticks: int = 10,
    ) -> dict[str, Any]:
        """One closed-loop episode; returns its summary (also published).

        beta: each tick the expert's action is executed with this probability (else the
        policy's); recorder: called with every TickRecord; stream: "held_out", "train" or
        "valid" (see the module docstring). end_on "policy": the executed action's stop ends
        the episode; "expert" (DAgger's collection): the policy's stop is only recorded, and
        the episode ends once the expert's done label has held for `overrun_ticks` ticks (so
        the states after a premature stop, and just past the true end, get their labels).
        """
        if end_on not in ("policy", "expert"):
            raise ValueError(f"end_on: 'policy' or 'expert', got {end_on!r}")
        loop = self.start(policy, episode, scene, render_size, beta, recorder, stream)
        t0 = time.perf_counter()
        end_reason, ticks, expert_done, tick = "time_limit", 0, 0, 0
        while tick < loop.limit_ticks:  # a hand-off may extend it (RolloutConfig.handoff)
            try:
                rec = loop.tick(tick)
            except PolicyLostError as e:
                end_reason = f"service_lost: {e}"
                break
            ticks = tick + 1
            expert_done = expert_done + 1 if rec.expert_done else 0
            if end_on == "expert" and expert_done >= overrun_ticks:
                end_reason = "expert_done"
                break
            if end_on == "policy" and rec.stop_reason:
                end_reason = rec.stop_reason
                break
            tick += 1
        return self.end(loop, run, end_reason, ticks, wall_s=time.perf_counter() - t0)

    def start(self, policy: ScanPolicy, episode: int, scene: int | str | None = None,
              render_size: tuple[int, int] | None = None, beta: float = 0.0,
              recorder: Recorder | None = None, stream: str = "held_out") -> _EpisodeRun:
        """Draw an episode and set it up for `policy`: its ticks are the run's tick() calls.

        run_episode's arguments; the Gymnasium env (sim_harness.gym_env) steps the run itself
        (observe, then finish with its action) and ends it with `end`.
        """
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta: must be in [0, 1], got {beta!r}")
        world, ep = self.draw(episode, scene, stream)
        if render_size is not None and tuple(render_size[:2]) != (ep.camera.height,
                                                                  ep.camera.width):
            ep = _resize_camera(ep, *render_size)
        # pybullet's TinyRenderer carries state from its last call: from one fixed frame, an
        # episode renders the same whichever episodes this process ran before (so episodes
        # run in parallel processes give the serial run's results)
        world.reset_renderer()
        return _EpisodeRun(self, policy, episode, world, ep, beta, stream, recorder)

    def end(self, loop: _EpisodeRun, run: str, end_reason: str, ticks: int,
            wall_s: float | None = None) -> dict[str, Any]:
        """Return an episode's summary (and publish it); the robot's base back in place."""
        loop.world.set_base_offset(np.zeros(3))
        summary = self._summary(loop, run, end_reason, ticks, loop.stream, loop.beta)
        if wall_s is not None:
            summary["wall_s"] = wall_s
        if self.publish is not None:
            self.publish("summary", summary, loop.index)
        return summary

    def _summary(self, loop: _EpisodeRun, run: str, end_reason: str, ticks: int, stream: str,
                 beta: float) -> dict[str, Any]:
        gen, ep, world, counts = self.gen, loop.ep, loop.world, loop.counts
        return {
            "run": run,
            "episode": loop.index,
            "policy": loop.policy.name,
            "scene": world.scene.name,
            "stream": stream,
            "beta": float(beta),
            "ticks": ticks,
            "expert_ticks": loop.expert_ticks,
            "duration_s": ticks * loop.dt,
            "time_limit_s": loop.limit_ticks * loop.dt,
            "expert_duration_s": ep.planned.duration_s,
            "end_reason": end_reason,
            "holds_ik": counts["hold_ik"],
            "holds_nan": counts["hold_nan"],
            "holds_error": counts["hold_error"],
            "contacts": counts["contact"],
            "clamped_step": counts["clamped_step"],
            "clamped_standoff": counts["clamped_standoff"],
            "clamped_workspace": counts["clamped_workspace"],
            "polygon_xy": np.asarray(ep.polygon.exterior.coords).tolist(),
            "planned_hits_xy": _axis_hits(world, ep.planned.pose_world).tolist(),
            "planned_tip_path_world": ep.planned.pose_world[:, :3].tolist(),
            "planned_raster_ticks": int(ep.info.get("raster_ticks", len(ep.planned.time_s))),
            "expert_path_length_m": float(ep.info["path_length_m"]),
            "standoff_target_m": gen.expert.standoff_m,
            "swath_spacing_m": gen.coverage.spacing_m,
            "control_rate_hz": gen.expert.control_rate_hz,
            "action_horizon": gen.action_horizon,
            "timing_ms_per_tick": {k: 1000 * v / max(ticks, 1) for k, v in loop.timing.items()},
            **radiation_summary(gen, ep),
            **perturbation_summary(loop.perturber),
            **({"posterior": loop.posterior.summary()} if loop.posterior is not None else {}),
            **({"handoff": loop.handoff_info} if loop.handoff_info is not None else {}),
        }

    def close(self) -> None:
        """Close every world and forget the kept draws."""
        for w in self._worlds.values():
            w.close()
        self._worlds.clear()
        self._draws.clear()


def episode_counter(gen: GeneratorConfig, world, ep: Episode, seed: int, stream: str,
                    episode: int) -> ProbeCounter | None:
    """Return the probe's counter of an episode, or None when the config turns counts off.

    Its Poisson draws come from rng([seed, stream + e, 13]).
    """
    if not gen.radiation.counts or ep.sources is None:
        return None
    return ProbeCounter(world, ep.sources, gen.radiation.probe, gen.expert.control_rate_hz,
                        episode_counts_rng(seed, stream, episode))


def episode_counts_rng(seed: int, stream: str, episode: int) -> np.random.Generator:
    """Return the random stream of a rollout episode's counts: rng([seed, stream + e, 13])."""
    return np.random.default_rng([seed, STREAMS[stream] + episode, COUNT_DRAWS])


def radiation_summary(gen: GeneratorConfig, ep: Episode) -> dict[str, Any]:
    """Return the summary's `radiation` entry (contract.telemetry.check_radiation), or nothing."""
    if ep.sources is None:
        return {}
    return {"radiation": {"sources": ep.sources.to_dict(), "probe": gen.radiation.probe.to_dict(),
                          "counts": bool(gen.radiation.counts)}}


def perturbation_summary(perturber: EpisodePerturber | None) -> dict[str, Any]:
    """Return the summary's `perturbation` (the fields set) and `perturbation_stats`, or nothing.

    The stats: answers that came late (used at a later tick) or never, and ticks without a new
    answer (held, or the last one repeated).
    """
    if perturber is None:
        return {}
    return {"perturbation": perturber.p.to_dict(),
            "perturbation_stats": dict(perturber.replies.stats)}


def _axis_hits(world, poses: np.ndarray) -> np.ndarray:
    """World x-y where each pose's probe axis meets the tissue (NaN where it misses)."""
    axis = quat_rotate(poses[:, 3:], Z_AXIS)
    r = world.raycast(poses[:, :3], poses[:, :3] + 0.5 * axis)
    return np.where(r.hit[:, None], r.position[:, :2], np.nan)


def _resize_camera(ep: Episode, height: int, width: int) -> Episode:
    """Return the episode with the same camera pose and field of view at the model's size."""
    from gammapilot.sim_harness.camera import Camera

    cam = Camera.from_fov(ep.camera.T_world_cam, ep.camera.fov_deg, width, height)
    return dataclasses.replace(ep, camera=cam)


# --- rollouts through the service, published on Zenoh ----------------------------------------

POLICY_NAMES = ("service", "expert", "zero")
REFERENCE_POLICIES = ("expert", "zero")


def wait_for_subscriber(publishers, wait_s: float, require: bool, key: str) -> bool:
    """Wait up to wait_s [s] for every publisher to be routed to a subscriber; return whether.

    Without a subscriber the first ticks are lost. None by then: RuntimeError with `require`,
    else a warning on stderr when there was a wait (without one, discovery has had no time to
    happen).
    """
    def matched() -> bool:
        return all(p.matching_status.matching for p in publishers)

    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline and not matched():
        time.sleep(0.05)
    if matched():
        return True
    what = f"no telemetry subscriber on {key} after {wait_s:g} s"
    if require:
        raise RuntimeError(f"--require-metrics: {what}; start `gammapilot metrics` first")
    if wait_s > 0:
        print(f"gammapilot rollout: warning: {what}; the episodes' telemetry goes nowhere "
              "(start `gammapilot metrics` first, or pass --require-metrics to refuse)",
              file=sys.stderr, flush=True)
    return False


class ModelMismatchError(ValueError):
    """The served model assumes another camera or probe than the episodes have.

    `field`, `model` and `episodes` hold what differs.
    """

    def __init__(self, field: str, model: str, episodes: str) -> None:
        self.field, self.model, self.episodes = field, model, episodes
        super().__init__(
            f"the model assumes {field} {model}, the episodes have {episodes}; it was not "
            "trained for this camera or probe"
        )


def check_model_fits(spec: PolicySpec, gen: GeneratorConfig,
                     render_size: tuple[int, int] | None = None) -> None:
    """Refuse (ModelMismatchError) a model whose spec differs from the episodes.

    The episodes are those of generator config `gen` rendered at render_size [px] (height,
    width; default: gen's image size). Compared: camera_K (the model's, scaled to the render
    size, against the episodes' camera), standoff_m and image size. A camera_K or standoff_m
    of None assumes nothing and fits.
    """
    from gammapilot.sim_harness.camera import intrinsics_from_fov

    h, w = render_size or (gen.image_height, gen.image_width)
    if spec.camera_K is not None:
        K = np.asarray(spec.camera_K, np.float64)
        sx, sy = w / spec.width, h / spec.height  # pixel centres: u' = (u + 0.5) * s - 0.5
        scaled = np.array([[K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5],
                           [0.0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5], [0.0, 0.0, 1.0]])
        ours = intrinsics_from_fov(gen.camera.fov_deg, w, h)
        if not np.allclose(scaled, ours, rtol=1e-4, atol=1e-3):
            raise ModelMismatchError("camera_K", _k_text(scaled, h, w), _k_text(ours, h, w))
    if spec.standoff_m is not None and not math.isclose(
        spec.standoff_m, gen.expert.standoff_m, rel_tol=1e-6, abs_tol=1e-9
    ):
        raise ModelMismatchError(
            "standoff_m", f"{spec.standoff_m:g} m", f"{gen.expert.standoff_m:g} m"
        )
    if (spec.height, spec.width) != (h, w):  # after K: a lens that differs is named first
        raise ModelMismatchError("image size", f"{spec.height}x{spec.width}", f"{h}x{w}")


def _k_text(K: np.ndarray, h: int, w: int) -> str:
    return (f"fx={K[0, 0]:.2f} fy={K[1, 1]:.2f} cx={K[0, 2]:.2f} cy={K[1, 2]:.2f} "
            f"at {h}x{w}")


def _named(policy: ScanPolicy, name: str) -> ScanPolicy:
    policy.name = name  # the instance's name in telemetry, the class keeps its own
    return policy


def _connect_service(connect: Sequence[str], namespace: str, timeout_s: float,
                     ready_timeout_s: float, settings: ZenohSettings | None = None):
    """Connect to the service: return (PolicyClient, the served model's PolicySpec).

    Raises RuntimeError when none answers. `settings`: the rollout's session settings (file,
    TLS); the client connects only, it does not listen.
    """
    from gammapilot.client.policy_client import PolicyClient, PolicyClientError, spec_from_info

    zs = None if settings is None else settings.replace(listen=())
    client = PolicyClient(connect=connect, namespace=namespace, timeout_s=timeout_s,
                          zenoh_settings=zs)
    try:
        return client, spec_from_info(client.wait_ready(ready_timeout_s))
    except PolicyClientError as e:
        client.close()
        raise RuntimeError(f"no usable inference service on {list(connect)}: {e}") from None


def _make_policy(name: str, client, spec: PolicySpec | None, scan: ScanPolicyConfig,
                 label: str, horizon: int) -> ScanPolicy:
    """Return a fresh policy of `name` (service, expert, zero) as run_rollouts runs it."""
    if name == "service":
        return _named(ServicePolicy(client, spec, scan), label)
    if name == "expert":  # the learner's client anchor, its own stop label
        return ExpertPolicy(horizon, ScanPolicyConfig(
            step_anchor=scan.step_anchor, anchor_tolerance_m=scan.anchor_tolerance_m))
    return ZeroPolicy()


def _publisher(step_pub, sum_pub, run: str, policy_name: str):
    """Return the harness's publish(kind, payload, episode) onto the telemetry publishers."""
    from gammapilot.contract.telemetry import encode_step, encode_summary

    def publish(kind: str, payload: Any, episode: int) -> None:
        if kind == "step":
            step_pub.put(encode_step(payload, run, episode, policy_name))
        else:
            sum_pub.put(encode_summary(payload))

    return publish


# --- parallel episodes: one harness, session and client per worker process -------------------

_WORKER: dict[str, Any] = {}


def _worker_start(setup: dict[str, Any]) -> Callable[[], None]:
    """Open a worker's Zenoh session, publishers, service client and harness; return its close.

    The worker closes them itself before it exits (a Zenoh session closed from an atexit
    handler can hang the process's exit).
    """
    import zenoh

    from gammapilot.common.zenoh_config import client_defaults

    settings = setup["settings"]
    session = zenoh.open(settings.build(**client_defaults(settings)))
    block = zenoh.CongestionControl.BLOCK
    ns, run = setup["namespace"], setup["run"]
    step_pub = session.declare_publisher(keys.rollout_step_key(ns, run), congestion_control=block)
    sum_pub = session.declare_publisher(keys.rollout_summary_key(ns, run),
                                        congestion_control=block)
    if setup["wait_s"] > 0:  # the parent saw the metrics client: so must this session
        wait_for_subscriber((step_pub, sum_pub), setup["wait_s"], False,
                            keys.rollout_step_key(ns, run))
    client = None
    if setup["spec"] is not None:
        client, _ = _connect_service(setup["connect"], ns, setup["timeout_s"],
                                     setup["ready_timeout_s"], settings)
    harness = Harness(setup["gen"], setup["cfg"])
    _WORKER.update(setup=setup, step_pub=step_pub, sum_pub=sum_pub, client=client,
                   harness=harness)

    def close() -> None:
        harness.close()
        if client is not None:
            client.close()
        time.sleep(0.3)  # let the last publications leave
        for pub in (step_pub, sum_pub):
            pub.undeclare()
        session.close()

    return close


def _worker_episode(job: tuple[str, int]) -> dict[str, Any]:
    """Run episode `job[1]` of policy `job[0]` in this worker; return its summary."""
    name, episode = job
    w, setup = _WORKER, _WORKER["setup"]
    policy = _make_policy(name, w["client"], setup["spec"], setup["scan"], setup["label"],
                          setup["horizon"])
    harness = w["harness"]
    harness.publish = _publisher(w["step_pub"], w["sum_pub"], setup["run"], policy.name)
    return harness.run_episode(policy, episode, run=setup["run"],
                               stream=setup["cfg"].stream)


def _worker_main(setup: dict[str, Any], jobs, results) -> None:
    """Run (index, policy, episode) jobs until None, then close and exit: a worker process.

    Puts (index, summary, None) per job, or (index, None, error text) when it failed.
    """
    close = _worker_start(setup)
    try:
        while (job := jobs.get()) is not None:
            index, name, episode = job
            try:
                results.put((index, _worker_episode((name, episode)), None))
            except Exception as e:  # the parent raises it, naming the episode
                results.put((index, None, f"{type(e).__name__}: {e}"))
    finally:
        close()


def _run_parallel(setup: dict[str, Any], policies: Sequence[str], workers: int,
                  on_episode: Callable[[dict[str, Any]], None] | None) -> list[dict[str, Any]]:
    """Run each policy's episodes on `workers` processes; the summaries in the serial order.

    Each episode is a function of its seeds alone (Harness.start resets the renderer), so the
    episodes give what the serial run gives, whichever worker runs them. Raises RuntimeError
    when a worker fails an episode or dies.
    """
    import multiprocessing
    import queue

    ctx = multiprocessing.get_context("spawn")  # pybullet and zenoh keep state per process
    jobs, results = ctx.Queue(), ctx.Queue()
    procs = [ctx.Process(target=_worker_main, args=(setup, jobs, results), daemon=True)
             for _ in range(workers)]
    for proc in procs:
        proc.start()
    order = [(name, e) for name in policies for e in range(setup["cfg"].episodes)]
    for i, (name, e) in enumerate(order):
        jobs.put((i, name, e))
    for _ in procs:
        jobs.put(None)
    done: dict[int, dict[str, Any]] = {}
    out: list[dict[str, Any]] = []
    try:
        while len(out) < len(order):
            try:
                index, summary, error = results.get(timeout=1.0)
            except queue.Empty:
                dead = [p.exitcode for p in procs if p.exitcode not in (None, 0)]
                if dead:  # its episode would never come back
                    raise RuntimeError(f"rollout: a worker process died (exit {dead[0]}); "
                                       "see its message above") from None
                continue
            if error is not None:
                name, e = order[index]
                raise RuntimeError(f"rollout: {name} episode {e} failed in a worker: {error}")
            done[index] = summary
            while len(out) in done:  # hand them on in the serial order
                out.append(done.pop(len(out)))
                if on_episode is not None:
                    on_episode(out[-1])
    except BaseException:
        for proc in procs:  # the episodes left are not wanted
            proc.terminate()
        raise
    finally:
        for proc in procs:
            proc.join(timeout=60)
            if proc.is_alive():
                proc.terminate()
    return out


def run_rollouts(
    policies: Sequence[str] = POLICY_NAMES,
    *,
    run: str,
    rollout: RolloutConfig | None = None,
    scenes: Sequence[SceneSpec] = (),
    scan: ScanPolicyConfig | None = None,
    label: str = "service",
    namespace: str = keys.DEFAULT_NAMESPACE,
    zenoh_settings: ZenohSettings | None = None,
    timeout_s: float = 2.0,
    ready_timeout_s: float = 30.0,
    wait_metrics_s: float = 0.0,
    require_metrics: bool = False,
    image_size: int = 128,
    horizon: int = 10,
    rate_hz: float = 10.0,
    counts: bool = True,
    refine: str = "none",
    refine_settings: Sequence[tuple[str, Any]] = (),
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    workers: int = 1,
) -> list[dict[str, Any]]:
    """Run closed-loop episodes of each policy in turn on the same held-out episodes.

    Every tick and summary is published as telemetry on Zenoh (what `gammapilot rollout` runs).

    Args:
        policies: names among "service" (the learned policy through the inference service),
            "expert" and "zero" (the references), run in this order.
        run: the run's name in the telemetry keys (1-64 of [A-Za-z0-9_.-]).
        rollout: episodes, seed (held-out streams of the dataset's seed), telemetry images
            and depth, safety clamps (default RolloutConfig()).
        scenes: the scenes the episodes cycle (built-in indices or placed user meshes,
            sim_harness.scenes.SceneSpec); () for the generator's default built-ins.
        scan: the service policy's step and stop rules (default ScanPolicyConfig()).
        label: the service policy's name in telemetry and reports (not "expert" or "zero").
        namespace: the service's and the telemetry's Zenoh namespace.
        zenoh_settings: the session (endpoints, mode, --zenoh-config file, TLS); the
            client-side defaults fill what it leaves out (peer, connect to the service's
            default endpoint, listen on an ephemeral loopback port). Default: all defaults.
        timeout_s: the most one inference query may take [s].
        ready_timeout_s: how long to wait for the service to answer [s].
        wait_metrics_s: how long to wait for a telemetry subscriber before the first
            episode [s] (0: no wait).
        require_metrics: no subscriber after wait_metrics_s is a RuntimeError (else a
            warning on stderr when there was a wait).
        image_size: render size [px] without a service (with one, its model's size).
        horizon: the action horizon N [ticks] without a service (with one, its model's).
        rate_hz: the control rate [Hz] without a service (with one, its model's).
        counts: simulate the gamma probe's counts (the sources are drawn either way).
        refine: the expert's plan with its refine moves (sim_harness.refine.MOVES;
            GeneratorConfig's).
        refine_settings: (RefineConfig field, value) pairs for those moves
            (sim_harness.refine.with_settings; `rollout --refine-set`).
        on_episode: called with each episode's summary as it ends (progress; in the
            serial order).
        workers: episodes run at once, each in a process of its own with its own session,
            client and worlds (the service's batcher takes their requests together); the
            summaries are those of the serial run (1, the default: in this process).

    Returns:
        Every episode's summary (policy, episode, scene, ticks, end_reason, ...), in the
        order run; an end_reason starting "service_lost" is an episode the service
        abandoned.

    Raises:
        ValueError: a bad argument, endpoint, configuration file or TLS setting (naming it).
        RuntimeError: no usable service, or no telemetry subscriber with require_metrics.
        ModelMismatchError: the served model was trained for another camera, image size or
            standoff.
    """
    import zenoh

    from gammapilot.common.zenoh_config import client_defaults

    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: must be an integer >= 1, got {workers!r}")
    policies = list(policies)
    unknown = set(policies) - set(POLICY_NAMES)
    if unknown:
        raise ValueError(f"policies: unknown {sorted(unknown)}; use {', '.join(POLICY_NAMES)}")
    run = keys.check_chunk(run, "run")
    label = keys.check_chunk(label, "label")
    if label in REFERENCE_POLICIES:
        raise ValueError(f"label: {label!r} is a reference policy's name; choose another")
    cfg = rollout or RolloutConfig()
    scan = scan or ScanPolicyConfig()
    settings = zenoh_settings or ZenohSettings()
    defaults = client_defaults(settings)
    conf = settings.build(**defaults)  # a bad endpoint, file or TLS flag: now
    connect = tuple(settings.endpoints(defaults["listen"], defaults["connect"])[1])
    size = (image_size, image_size)
    client, spec = None, None
    if "service" in policies:
        client, spec = _connect_service(connect, namespace, timeout_s, ready_timeout_s,
                                        settings)
        size, horizon = (spec.height, spec.width), spec.action_horizon
        rate_hz = spec.control_rate_hz
    results: list[dict[str, Any]] = []
    try:
        base = GeneratorConfig(seed=cfg.seed)
        gen = dataclasses.replace(
            base,
            scenes=tuple(scenes) or base.scenes,
            image_height=size[0],
            image_width=size[1],
            action_horizon=horizon,
            expert=dataclasses.replace(base.expert, control_rate_hz=rate_hz),
            radiation=dataclasses.replace(base.radiation, counts=counts),
            refine=with_settings(dataclasses.replace(base.refine, move=refine),
                                 refine_settings),
        )
        if refine != "none" and not counts:
            raise ValueError("refine: the second look decides from the counts; they are off")
        if cfg.handoff and refine == "none":
            raise ValueError("handoff: the planner's second looks are the refine moves; give "
                             "refine (e.g. 'gain')")
        from gammapilot.sim_harness.refine import handoff_settings

        handoff_settings(gen.refine, cfg.handoff_settings)  # bad ones: now, not at a hand-off
        if spec is not None:
            check_model_fits(spec, gen)
        with zenoh.open(conf) as session:
            block = zenoh.CongestionControl.BLOCK
            step_key = keys.rollout_step_key(namespace, run)
            step_pub = session.declare_publisher(step_key, congestion_control=block)
            sum_pub = session.declare_publisher(keys.rollout_summary_key(namespace, run),
                                                congestion_control=block)
            wait_for_subscriber((step_pub, sum_pub), wait_metrics_s, require_metrics, step_key)
            if workers > 1:
                found = wait_metrics_s > 0 and all(p.matching_status.matching
                                                   for p in (step_pub, sum_pub))
                setup = {"gen": gen, "cfg": cfg, "settings": settings, "connect": connect,
                         "namespace": namespace, "run": run, "label": label, "spec": spec,
                         "scan": scan, "horizon": horizon, "timeout_s": timeout_s,
                         "ready_timeout_s": ready_timeout_s,
                         "wait_s": min(wait_metrics_s, 30.0) if found else 0.0}
                results += _run_parallel(setup, policies, workers, on_episode)
            else:
                harness = Harness(gen, cfg)  # one world per scene, shared by the policies
                try:
                    for name in policies:
                        policy = _make_policy(name, client, spec, scan, label, horizon)
                        harness.publish = _publisher(step_pub, sum_pub, run, policy.name)
                        for e in range(cfg.episodes):
                            summary = harness.run_episode(policy, e, run=run,
                                                          stream=cfg.stream)
                            results.append(summary)
                            if on_episode is not None:
                                on_episode(summary)
                finally:
                    harness.close()
            time.sleep(0.3)  # let the last publications leave before the session closes
    finally:
        if client is not None:
            client.close()
    return results
