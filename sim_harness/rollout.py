"""The closed-loop rollout harness: render, ask a policy for dp, move 1/N of it through
Pinocchio IK, with the safety a real robot needs; every tick is published on Zenoh.

Episodes are drawn exactly as the generator draws demonstrations (scene, target area, camera,
lighting) but from a held-out seed stream: episode e uses rng([seed, HELD_OUT + e]) while
demonstration i uses rng([seed, i]), so no episode is a training demonstration.

Step rule: the policy's delta spans N ticks; each tick the target is p_t + dp / N (quaternion
renormalised), then clamped: at most max_step_m and max_step_rad per tick, inside the workspace
(the patch's x-y bounds, at most max_height_m above the tissue), and never closer than
min_standoff_m to the tissue along the probe axis. An IK failure or a non-finite prediction
holds position (and is counted); a lost service aborts the episode.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Protocol

import numpy as np

from contract.pose import (
    align_sign,
    apply_delta,
    quat_angle,
    quat_rotate,
    quat_slerp,
)
from contract.telemetry import STEP_FLAGS
from sim_harness.collect import Episode, GeneratorConfig, draw_episode, world_for

HELD_OUT = 1_000_000  # episode seeds start here; demonstration indices stay below
Z_AXIS = np.array([0.0, 0.0, 1.0])


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Closed-loop settings. Units: m, rad, s."""

    episodes: int = 3
    seed: int = 0  # the dataset's seed: episodes use the held-out stream of the same seed
    step_fraction: float | None = None  # of dp per tick; None: 1/N
    max_step_m: float = 0.005
    max_step_rad: float = math.radians(3.0)
    min_standoff_m: float = 0.01
    max_height_m: float = 0.08  # workspace: tip at most this far above the tissue
    workspace_margin_m: float = 0.01  # beyond the patch's x-y bounds
    stop_threshold_m: float = 0.0015  # |dp_xyz| below this counts as "stopped"
    stop_ticks: int = 5  # ... for this many ticks in a row ends the episode
    time_limit_factor: float = 2.0  # of the expert's duration
    telemetry_images: bool = True

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes: must be >= 1, got {self.episodes}")
        if self.step_fraction is not None and not 0 < self.step_fraction <= 1:
            raise ValueError(f"step_fraction: must be in (0, 1], got {self.step_fraction}")
        if self.min_standoff_m < 0.01:
            raise ValueError("min_standoff_m: the probe is never commanded closer than 1 cm")


class PolicyLostError(RuntimeError):
    """The policy can no longer answer (service gone); the episode is aborted."""


class PolicyHoldError(RuntimeError):
    """No usable answer this tick (the service replied busy or with an error): hold, count."""


class Policy(Protocol):
    name: str

    def reset(self, episode: Episode) -> None: ...

    def act(self, obs: dict[str, np.ndarray], tip_pose_world: np.ndarray) -> np.ndarray:
        """dp [7] in the camera frame for this observation."""
        ...


class ExpertTracker:
    """The expert's dp from the current state: the nearest point of the planned path (searched
    forward from the last one, so crossings and turns do not send it back), N ticks ahead,
    expressed as a camera-frame delta from the current pose."""

    def __init__(self, episode: Episode, horizon: int):
        self.planned = episode.planned.pose_world
        self.camera = episode.camera
        self.n = horizon
        self.k = 0

    def delta(self, tip_pose_world: np.ndarray, pose_cam: np.ndarray | None = None) -> np.ndarray:
        """dp from the current tip pose; pose_cam is that pose in the camera frame with the
        sign the policy saw (default: computed, qw >= 0), so p_t + dp reaches the target."""
        pos = self.planned[:, :3]
        lo, hi = max(self.k - self.n, 0), min(self.k + 3 * self.n + 1, len(pos))
        d = np.linalg.norm(pos[lo:hi] - tip_pose_world[:3], axis=1)
        k = lo + int(np.argmin(d))
        d_all = np.linalg.norm(pos - tip_pose_world[:3], axis=1)
        if d.min() > d_all.min() + 0.01:  # far off the window: relocate anywhere on the path
            k = int(np.argmin(d_all))
        self.k = k
        target = self.planned[min(k + self.n, len(pos) - 1)]
        now_cam = (
            align_sign(self.camera.pose_in_camera(tip_pose_world))
            if pose_cam is None
            else np.asarray(pose_cam, np.float64)
        )
        target_cam = align_sign(self.camera.pose_in_camera(target), now_cam)
        return target_cam - now_cam


class ExpertPolicy:
    """The planner itself, in the loop: the upper bound."""

    name = "expert"

    def __init__(self, horizon: int):
        self.horizon = horizon
        self.tracker: ExpertTracker | None = None

    def reset(self, episode: Episode) -> None:
        self.tracker = ExpertTracker(episode, self.horizon)

    def act(self, obs: dict[str, np.ndarray], tip_pose_world: np.ndarray) -> np.ndarray:
        return self.tracker.delta(tip_pose_world, obs["pose"].astype(np.float64))


class ZeroPolicy:
    """Never moves: the lower bound."""

    name = "zero"

    def reset(self, episode: Episode) -> None:
        pass

    def act(self, obs: dict[str, np.ndarray], tip_pose_world: np.ndarray) -> np.ndarray:
        return np.zeros(7)


class ServicePolicy:
    """The learned policy behind the Zenoh inference service, through client.PolicyClient."""

    name = "service"

    def __init__(self, client: Any):
        self.client = client

    def reset(self, episode: Episode) -> None:
        pass

    def act(self, obs: dict[str, np.ndarray], tip_pose_world: np.ndarray) -> np.ndarray:
        from client.policy_client import PolicyClientError, ServerError
        from contract.errors import ContractError

        try:
            return np.asarray(self.client.predict(obs).delta, np.float64)
        except ServerError as e:  # busy, or an error reply: this tick only
            raise PolicyHoldError(f"{e.code}: {e}") from None
        except (PolicyClientError, ContractError) as e:  # timeouts, no service, garbled replies
            raise PolicyLostError(str(e)) from None


def _limit_rotation(q_from: np.ndarray, q_to: np.ndarray, max_rad: float):
    """(q, clamped): q_to, or the orientation max_rad from q_from toward it."""
    angle = float(quat_angle(q_from, q_to))
    if angle <= max_rad:
        return q_to, False
    return quat_slerp(q_from, q_to, max_rad / angle), True


class Harness:
    """Runs episodes of one policy on one world per scene; `publish(kind, payload)` is called
    with every step and summary (telemetry), or nothing when None."""

    def __init__(self, gen: GeneratorConfig, cfg: RolloutConfig, publish=None):
        self.gen = gen
        self.cfg = cfg
        self.publish = publish
        self._worlds: dict[Any, Any] = {}

    def draw(self, episode: int, scene: int | str | None = None) -> tuple[Any, Episode]:
        """The world and the episode of held-out draw `episode` (the expert can execute it)."""
        scene = self.gen.scenes[episode % len(self.gen.scenes)] if scene is None else scene
        world = world_for(scene, self._worlds)
        rng = np.random.default_rng([self.cfg.seed, HELD_OUT + episode])
        ep, _, _ = draw_episode(world, rng, self.gen, record=False)
        return world, ep

    def _clamp(self, world, now: np.ndarray, target: np.ndarray, flags: dict[str, bool]):
        cfg = self.cfg
        step = target[:3] - now[:3]
        if np.linalg.norm(step) > cfg.max_step_m:
            target[:3] = now[:3] + step * (cfg.max_step_m / np.linalg.norm(step))
            flags["clamped_step"] = True
        target[3:], clamped = _limit_rotation(now[3:], target[3:], cfg.max_step_rad)
        flags["clamped_step"] |= clamped
        lo = world.scene.bounds[0, :2] - cfg.workspace_margin_m
        hi = world.scene.bounds[1, :2] + cfg.workspace_margin_m
        xy = np.clip(target[:2], lo, hi)
        if not np.allclose(xy, target[:2]):
            target[:2] = xy
            flags["clamped_workspace"] = True
        below, _, hit = world.project_down(target[None, :2])
        if hit[0] and target[2] > below[0, 2] + cfg.max_height_m:
            target[2] = below[0, 2] + cfg.max_height_m
            flags["clamped_workspace"] = True
        standoff = world.standoff(target)
        if not np.isfinite(standoff) and hit[0]:
            standoff = target[2] - below[0, 2]  # axis misses the tissue: use the vertical
        if np.isfinite(standoff) and standoff < cfg.min_standoff_m:
            axis = quat_rotate(target[3:], Z_AXIS)
            target[:3] -= (cfg.min_standoff_m - standoff) * axis  # back off along the axis
            flags["clamped_standoff"] = True
        return target

    def run_episode(
        self,
        policy: Policy,
        episode: int,
        run: str = "run",
        scene: int | str | None = None,
        render_size: tuple[int, int] | None = None,
    ) -> dict[str, Any]:
        """One closed-loop episode; returns its summary (also published)."""
        cfg, gen = self.cfg, self.gen
        world, ep = self.draw(episode, scene)
        if render_size is not None and (render_size[0], render_size[1]) != (
            ep.camera.height,
            ep.camera.width,
        ):
            ep = _resize_camera(ep, *render_size)
        n = gen.action_horizon
        frac = cfg.step_fraction or 1.0 / n
        dt = 1.0 / gen.expert.control_rate_hz
        expert = ExpertTracker(ep, n)
        policy.reset(ep)
        kin = world.kin
        res = kin.solve_ik(ep.planned.pose_world[0], kin.home_q)
        q = res.q
        limit_ticks = math.ceil(cfg.time_limit_factor * len(ep.planned.time_s))
        counts = {f: 0 for f in STEP_FLAGS}
        still, end_reason, ticks = 0, "time_limit", 0
        prev_cam = None
        timing = {"render": 0.0, "policy": 0.0, "ik": 0.0, "safety": 0.0, "telemetry": 0.0}
        t0 = time.perf_counter()
        for tick in range(limit_ticks):
            world.set_joints(q)
            flags = {f: False for f in STEP_FLAGS}
            t_a = time.perf_counter()
            frame = world.render(ep.camera, ep.polygon, ep.light, ep.tint_rgb)
            timing["render"] += time.perf_counter() - t_a
            tip = world.tip_pose()
            # The demonstrations' convention: first qw >= 0, then sign-continuous.
            pose_cam = align_sign(ep.camera.pose_in_camera(tip), prev_cam)
            prev_cam = pose_cam
            obs = {
                "rgb": frame.rgb,
                "depth": frame.depth,
                "mask": frame.mask,
                "pose": pose_cam.astype(np.float32),
            }
            axis = quat_rotate(tip[3:], Z_AXIS)
            # From behind the tip, so a tip inside the tissue reads a negative standoff.
            back = 0.1
            ray = world.raycast((tip[:3] - back * axis)[None], (tip[:3] + 0.5 * axis)[None])
            standoff = float(ray.distance[0]) - back if ray.hit[0] else float("nan")
            hit_xy = ray.position[0, :2] if ray.hit[0] else np.full(2, np.nan)
            tilt = (
                float(np.arccos(np.clip(-axis @ ray.normal[0], -1, 1)))
                if ray.hit[0]
                else float("nan")
            )
            flags["contact"] = world.tissue_distance(0.01) <= 0.0
            t_a = time.perf_counter()
            try:
                dp = np.asarray(policy.act(obs, tip), np.float64)
            except PolicyLostError as e:
                end_reason = f"service_lost: {e}"
                break
            except PolicyHoldError:
                flags["hold_error"] = True
                dp = np.full(7, np.nan)
            timing["policy"] += time.perf_counter() - t_a
            expert_dp = expert.delta(tip, pose_cam)
            held = dp.shape != (7,) or not np.all(np.isfinite(dp))
            if held:
                flags["hold_nan"] |= not flags["hold_error"]
                dp_move = np.zeros(7)
            else:
                dp_move = dp
                t_a = time.perf_counter()
                target = apply_delta(pose_cam, frac * dp_move)
                target_w = self._clamp(world, tip.copy(), ep.camera.pose_in_world(target), flags)
                t_b = time.perf_counter()
                r = kin.solve_ik(target_w, q)
                if r.ok:
                    q = kin.limit_step(q, r.q, dt)
                else:
                    flags["hold_ik"] = True
                timing["safety"] += t_b - t_a
                timing["ik"] += time.perf_counter() - t_b
            for f, v in flags.items():
                counts[f] += int(v)
            t_a = time.perf_counter()
            if self.publish is not None:
                tensors = {
                    "tick": np.array([tick], np.int64),
                    "time_s": np.array([tick * dt]),
                    "tip_pose_world": tip,
                    "tip_pose_cam": pose_cam,
                    "pred_delta": (
                        dp.astype(np.float32)
                        if dp.shape == (7,)
                        else np.full(7, np.nan, np.float32)
                    ),
                    "expert_delta": expert_dp,
                    "standoff_m": np.array([standoff]),
                    "tilt_rad": np.array([tilt]),
                    "hit_xy": hit_xy,
                    "flags": np.array([flags[f] for f in STEP_FLAGS], np.uint8),
                    "K": ep.camera.K,
                    "T_world_cam": ep.camera.T_world_cam,
                }
                if cfg.telemetry_images:
                    tensors["rgb"], tensors["mask"] = frame.rgb, frame.mask
                self.publish("step", tensors, episode)
            timing["telemetry"] += time.perf_counter() - t_a
            ticks = tick + 1
            # A held tick is no answer, not a decision to stop.
            small = not held and np.linalg.norm(dp_move[:3]) < cfg.stop_threshold_m
            still = still + 1 if small else 0
            if still >= cfg.stop_ticks:
                end_reason = "stopped"
                break
        planned_hits = _axis_hits(world, ep.planned.pose_world)
        summary = {
            "run": run,
            "episode": episode,
            "policy": policy.name,
            "scene": world.scene.name,
            "ticks": ticks,
            "duration_s": ticks * dt,
            "time_limit_s": limit_ticks * dt,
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
            "planned_hits_xy": planned_hits.tolist(),
            "planned_tip_path_world": ep.planned.pose_world[:, :3].tolist(),
            "expert_path_length_m": float(ep.info["path_length_m"]),
            "standoff_target_m": gen.expert.standoff_m,
            "swath_spacing_m": gen.coverage.spacing_m,
            "control_rate_hz": gen.expert.control_rate_hz,
            "action_horizon": n,
            "wall_s": time.perf_counter() - t0,
            "timing_ms_per_tick": {k: 1000 * v / max(ticks, 1) for k, v in timing.items()},
        }
        if self.publish is not None:
            self.publish("summary", summary, episode)
        return summary

    def close(self) -> None:
        for w in self._worlds.values():
            w.close()
        self._worlds.clear()


def _axis_hits(world, poses: np.ndarray) -> np.ndarray:
    """World x-y where each pose's probe axis meets the tissue (NaN where it misses)."""
    axis = quat_rotate(poses[:, 3:], Z_AXIS)
    r = world.raycast(poses[:, :3], poses[:, :3] + 0.5 * axis)
    return np.where(r.hit[:, None], r.position[:, :2], np.nan)


def _resize_camera(ep: Episode, height: int, width: int) -> Episode:
    """The same camera pose and field of view at the size the served model expects."""
    from sim_harness.camera import Camera

    cam = Camera.from_fov(ep.camera.T_world_cam, ep.camera.fov_deg, width, height)
    return dataclasses.replace(ep, camera=cam)
