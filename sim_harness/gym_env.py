"""The scanning task as a Gymnasium environment: `gammapilot/ProbeScan-v0`.

The same world, episodes, safety filter, IK and perturbations as `gammapilot rollout`: each
step is one tick of the harness (sim_harness.rollout; its observe, then its finish with the
step's action: no second copy of the tick). Importing this module registers the id:

    import gymnasium as gym
    import gammapilot.sim_harness.gym_env  # noqa: F401 (registers gammapilot/ProbeScan-v0)
    env = gym.make("gammapilot/ProbeScan-v0", scene=0, perturb="latency:mid")
    # or, without the import: gym.make("gammapilot.sim_harness.gym_env:gammapilot/ProbeScan-v0")

Observation (a Dict): rgb uint8 [H, W, 3], depth float32 [H, W] (m; 0 = no return), mask
uint8 [H, W] (1 inside the target area), pose float32 [7] (the tip in the camera frame, as the
wire carries it); with `history_length` L > 0 also history float32 [L, 7] (the past poses at
contract.spec.history_indices), and with `counts` the probe's counts over the last tick
(int64 [1]).

Action (a Dict): delta float32 [7], the N-step pose delta of the wire (camera frame, the
harness's step rule executes 1/N of it; with `action="step"` it is this tick's step itself),
and done float32 in [0, 1], the stop probability (the learned-stop rule ends the scan when it
is at least 0.5 for 2 ticks; 0 never stops).

Reward: the share of the target area newly covered this tick (coverage counts within the
footprint radius of the probe axis' hit while the standoff and tilt are within the report's
rule, client.metrics.CoverageRule); the rewards of an episode add up to its coverage. No
shaping. `terminated` when the stop rule ends the scan, `truncated` at the time limit (twice
the expert's duration). `info`: tick, end_reason ("" while it runs), coverage, contacts so far,
counts, flags of the tick, the expert's delta and done label from that state, and at the end
the harness's episode summary; with `metrics=True` also, at the end, the episode's metrics as
`gammapilot metrics` scores a rollout (client.metrics.episode_metrics: success, coverage
against the expert's, tilt, end reason and, from the counts, the nodes found), so a policy run
through the env gets the closed-loop table's row (client.metrics.policy_rows).

`reset(seed=k)` starts episode k of the stream (each episode a function of its index, as the
harness's); without a seed, the next episode in order. `render()` gives the camera image.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from shapely.geometry import LineString, Point

from gammapilot.client.metrics import CoverageRule, coverage, episode_metrics
from gammapilot.client.scan_policy import Guess, ScanPolicy, ScanPolicyConfig
from gammapilot.contract.spec import PolicySpec, history_indices
from gammapilot.sim_harness.camera import intrinsics_from_fov
from gammapilot.sim_harness.collect import GeneratorConfig
from gammapilot.sim_harness.perturbation import parse_perturbation
from gammapilot.sim_harness.rollout import STREAMS, Harness, RolloutConfig

ENV_ID = "gammapilot/ProbeScan-v0"
ACTIONS = ("delta", "step")
DELTA_BOUND = 2.0  # |component| of a pose delta: metres of position, quaternion components
POSE_BOUND = 10.0  # |component| of a pose: metres from the camera, quaternion components

__all__ = ["ACTIONS", "ENV_ID", "ProbeScanEnv"]


class _Told(ScanPolicy):
    """The env's action as a scan policy's answer: the harness asks it as it asks a model."""

    name = "env"

    def __init__(self, spec: PolicySpec, config: ScanPolicyConfig):
        super().__init__(spec, config)
        self.answer = Guess(np.zeros(7), done=0.0)

    def predict(self, obs) -> Guess:
        """Return the action the env was given for this tick."""
        return self.answer


class ProbeScanEnv(gym.Env):
    """One closed-loop scan per episode (see the module docstring for the spaces).

    Args:
        scene: A built-in scene index (default: cycle the five, as the harness does).
        mesh: A mesh file to scan instead (placed by default, as `--mesh`).
        seed: The dataset's seed whose episode stream is used.
        stream: "held_out" (default), "valid" or "train".
        image_size: The camera image's side [px].
        horizon: N, the action's horizon [ticks].
        rate_hz: The control rate [Hz].
        action: "delta" (the N-step delta; default) or "step" (this tick's).
        perturb: A `--perturb` spec (e.g. "depth_noise:mid,latency_ms=80"), or None.
        history_length: L past poses in the observation (0: none), every history_stride ticks.
        counts: The probe's counts in the observation.
        posterior: The node posterior after the counts so far in the observation
            (client/posterior.py, updated every tick): p of a node under the target area,
            its mean's x-y spread [m] and its mean in the camera frame [m], float32 [5].
        scan: The step and stop rules (client.scan_policy.ScanPolicyConfig).
        metrics: Score each episode as `gammapilot metrics` does (info["metrics"] at its end).
        render_mode: "rgb_array" (render() returns the camera image) or None.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, scene: int | None = None, mesh: str | None = None, seed: int = 0,
                 stream: str = "held_out", image_size: int = 128, horizon: int = 10,
                 rate_hz: float = 10.0, action: str = "delta", perturb: str | None = None,
                 history_length: int = 0, history_stride: int = 1, counts: bool = False,
                 scan: ScanPolicyConfig | None = None, metrics: bool = False,
                 render_mode: str | None = None, posterior: bool = False):
        if stream not in STREAMS:
            raise ValueError(f"stream: one of {', '.join(STREAMS)}, got {stream!r}")
        if action not in ACTIONS:
            raise ValueError(f"action: one of {', '.join(ACTIONS)}, got {action!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: 'rgb_array' or None, got {render_mode!r}")
        if scene is not None and mesh is not None:
            raise ValueError("scene and mesh: give one, not both")
        scenes: tuple = ()
        if mesh is not None:
            from gammapilot.sim_harness.scenes import UserMeshConfig

            scenes = (UserMeshConfig(path=str(mesh)),)
        elif scene is not None:
            scenes = (int(scene),)
        base = GeneratorConfig(seed=seed)
        self.gen = dataclasses.replace(
            base, scenes=scenes or base.scenes, image_height=image_size, image_width=image_size,
            action_horizon=horizon,
            expert=dataclasses.replace(base.expert, control_rate_hz=rate_hz))
        self.cfg = RolloutConfig(seed=seed, stream=stream, telemetry_images=False,
                                 perturbation=parse_perturbation([perturb] if perturb else []),
                                 posterior=posterior)
        self.stream, self.action_kind, self.render_mode = stream, action, render_mode
        # the camera's K and the standoff as a model card names them: the client's surface
        # and tilt-limit orientation rules (ScanPolicyConfig.orientation) fit the normal with K
        self.spec_policy = PolicySpec(
            action_horizon=horizon, stop_output=True, history_length=history_length,
            history_stride=history_stride, height=image_size, width=image_size,
            control_rate_hz=rate_hz, standoff_m=self.gen.expert.standoff_m,
            camera_K=intrinsics_from_fov(self.gen.camera.fov_deg, image_size, image_size))
        self.scan = scan or ScanPolicyConfig()
        self.with_counts, self.with_metrics = counts, metrics
        self.rule = CoverageRule()
        self._steps: list[dict[str, np.ndarray]] = []
        self.harness = Harness(self.gen, self.cfg)
        self.metadata = {**self.metadata, "render_fps": rate_hz}
        h = w = image_size
        obs = {
            "rgb": spaces.Box(0, 255, (h, w, 3), np.uint8),
            "depth": spaces.Box(0.0, np.float32(self.spec_policy.max_depth_m), (h, w),
                                np.float32),
            "mask": spaces.Box(0, 1, (h, w), np.uint8),
            "pose": spaces.Box(-POSE_BOUND, POSE_BOUND, (7,), np.float32),
        }
        if history_length:
            obs["history"] = spaces.Box(-POSE_BOUND, POSE_BOUND, (history_length, 7),
                                        np.float32)
        if counts:
            obs["counts"] = spaces.Box(0, np.iinfo(np.int64).max, (1,), np.int64)
        if posterior:
            obs["posterior"] = spaces.Box(np.array([0, 0, *(3 * [-POSE_BOUND])], np.float32),
                                          np.array([1, *(4 * [POSE_BOUND])], np.float32),
                                          dtype=np.float32)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Dict({
            "delta": spaces.Box(-DELTA_BOUND, DELTA_BOUND, (7,), np.float32),
            "done": spaces.Box(0.0, 1.0, (), np.float32),
        })
        self._next_episode = 0
        self._loop = None
        self._seen = None

    # --- the Gymnasium interface ------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start episode `seed` of the stream (or options["episode"], else the next one)."""
        super().reset(seed=seed)
        episode = (options or {}).get("episode", seed if seed is not None else self._next_episode)
        if not isinstance(episode, int | np.integer) or episode < 0:
            raise ValueError(f"reset: the episode must be an integer >= 0, got {episode!r}")
        self._loop = None
        self._next_episode = int(episode) + 1
        self.policy = _Told(self.spec_policy, self.scan)
        self._loop = self.harness.start(self.policy, int(episode), stream=self.stream)
        self._covered = None
        self._last_hit: np.ndarray | None = None
        self._coverage = 0.0
        self._contacts = 0
        self._counts = 0
        self._tick = 0
        self._poses: list[np.ndarray] = []
        self._steps = []
        self._seen = self._loop.observe(0)
        return self._observation(), {"episode": int(episode), "tick": 0,
                                     "scene": self._loop.world.scene.name}

    def step(self, action: dict[str, Any]):
        """One tick with this action; returns (obs, reward, terminated, truncated, info)."""
        if self._loop is None:
            raise RuntimeError("step: call reset() first")
        delta = np.asarray(action["delta"], np.float64).reshape(7)
        done = float(np.asarray(action.get("done", 0.0)))
        if self.action_kind == "step":
            delta = delta / self.policy.step_fraction  # the step rule gives this step back
        self.policy.answer = Guess(delta, done=done)
        rec = self._loop.finish(self._seen)
        self._tick += 1
        reward = self._cover(rec)
        self._contacts += int(rec.flags["contact"])
        self._counts = 0 if rec.counts is None else int(rec.counts)
        if self.with_metrics:
            self._steps.append(rec.to_telemetry(images=False))
        terminated = bool(rec.stop_reason)
        truncated = not terminated and self._tick >= self._loop.limit_ticks
        info = {"tick": rec.tick, "end_reason": rec.stop_reason, "coverage": self._coverage,
                "contacts": self._contacts, "counts": self._counts, "flags": dict(rec.flags),
                "expert_delta": rec.expert_delta.astype(np.float32),
                "expert_done": bool(rec.expert_done)}
        if terminated or truncated:
            end = rec.stop_reason or "time_limit"
            info["end_reason"] = end
            info["summary"] = self.harness.end(self._loop, "gym", end, self._tick)
            if self.with_metrics:
                info["metrics"] = episode_metrics(self._steps, info["summary"], self.rule)
                self._steps = []
            obs = self._observation()  # the last state's (no next tick is rendered)
            self._loop = None
            return obs, reward, terminated, truncated, info
        self._seen = self._loop.observe(self._tick)
        return self._observation(), reward, False, False, info

    def expert_action(self) -> dict[str, np.ndarray]:
        """Return the expert's action for the current observation (the action space's form).

        The planner's N-step delta toward its plan from this state and its stop label: what
        the harness's expert policy would answer (the imitation target of every tick).
        """
        if self._loop is None:
            raise RuntimeError("expert_action: call reset() first")
        # the run's own labelling expert; predict leaves its stop counts alone (select_action
        # in this tick's finish asks it again from the same state)
        guess = self._loop.expert.predict(self._seen.obs)
        delta = np.asarray(guess.delta, np.float64)
        if self.action_kind == "step":
            delta = delta * self.policy.step_fraction
        return {"delta": delta.astype(np.float32), "done": np.float32(guess.done)}

    def render(self) -> np.ndarray | None:
        """Return the camera image the policy sees now (rgb_array), or None."""
        if self.render_mode != "rgb_array" or self._seen is None:
            return None
        return self._seen.obs["rgb"].copy()

    def close(self) -> None:
        """Close the worlds."""
        self._loop = None
        self.harness.close()

    # --- inside -----------------------------------------------------------------------------

    def _observation(self) -> dict[str, np.ndarray]:
        obs = self._seen.obs
        out = {"rgb": obs["rgb"], "depth": obs["depth"].astype(np.float32),
               "mask": np.minimum(obs["mask"], 1).astype(np.uint8),
               "pose": np.asarray(obs["pose"], np.float32)}
        if self.spec_policy.history_length:
            # the poses seen so far, this tick's last, at the wire's history indices
            self._poses.append(out["pose"])
            idx = history_indices(len(self._poses) - 1, self.spec_policy.history_length,
                                  self.spec_policy.history_stride)
            out["history"] = np.stack([self._poses[i] for i in idx]).astype(np.float32)
        if self.with_counts:
            out["counts"] = np.array([self._counts], np.int64)
        if self.cfg.posterior:
            out["posterior"] = self._posterior()
        return out

    def _posterior(self) -> np.ndarray:
        """Return the observation's posterior [5]: p, spread, the mean in the told camera frame.

        Zeros where the episode has no counter (no sources drawn).
        """
        if self._loop.posterior is None:
            return np.zeros(5, np.float32)
        s = self._loop.posterior.summary()
        T = np.asarray(self._loop.told_t.T_world_cam, np.float64)
        mean_cam = T[:3, :3].T @ (np.asarray(s["mean_world_m"], np.float64) - T[:3, 3])
        return np.array([s["p_present"], s["spread_xy_m"], *mean_cam], np.float32)

    def _cover(self, rec) -> float:
        """Add this tick's footprint to the covered area; return the coverage gained."""
        ep = self._loop.ep
        radius = self.rule.footprint_radius_m or self.gen.coverage.spacing_m / 2
        ok = bool(self.rule.counts(np.array([rec.standoff_m]), np.array([rec.tilt_rad]),
                                   self.gen.expert.standoff_m)[0]) and bool(
            np.all(np.isfinite(rec.hit_xy)))
        if not ok:
            self._last_hit = None
            return 0.0
        hit = np.asarray(rec.hit_xy, float)
        piece = (Point(hit).buffer(radius, quad_segs=32) if self._last_hit is None
                 else LineString([self._last_hit, hit]).buffer(radius, quad_segs=32))
        self._covered = piece if self._covered is None else self._covered.union(piece)
        self._last_hit = hit
        before = self._coverage
        self._coverage = coverage(np.asarray(ep.polygon.exterior.coords), self._covered)
        return float(self._coverage - before)


def _register() -> None:
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=ProbeScanEnv, max_episode_steps=None)


_register()
