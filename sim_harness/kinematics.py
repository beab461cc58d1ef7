"""Pinocchio kinematics of the probe tip: forward kinematics, Jacobians and limit-aware IK.

IK is differential IK with pink (a QP per step, solved by daqp): a frame task on the tip, a
small posture task toward HOME_Q, and pink's configuration and velocity limits, so every
iterate stays within the joint limits and steps are bounded near singularities. Solutions that
miss the tolerance come back as a typed failure, never as a silently wrong configuration.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from gammapilot.contract.pose import (
    matrix_to_pose,
    pose_compose,
    pose_inverse,
    pose_to_matrix,
)
from gammapilot.sim_harness.robot import HOME_Q, N_JOINTS, TIP_LINK, RobotConfig, write_urdf

# Shoulder (joint 2 axis) to wrist centre (joint 6 axis) at full stretch: 0.42 + 0.40 m; fully
# folded (joint 4 at its 120 deg limit) the two are still sqrt(.42^2 + .40^2 - .42 * .40) apart.
_ARM_REACH_M = 0.82
_ARM_MIN_REACH_M = 0.40  # 0.41 m, less a margin
_SHOULDER_Z_M = 0.36  # base to joint 2


class IKStatus(enum.Enum):
    """Outcome of an IK solve."""

    CONVERGED = "converged"
    OUT_OF_REACH = "out_of_reach"  # the wrist cannot get there at all (fails fast)
    NOT_CONVERGED = "not_converged"  # limits or iterations ran out before the tolerance


class IKError(RuntimeError):
    """Raised by IKResult.raise_for_status when a target was not reached."""

    def __init__(self, result: IKResult):
        self.result = result
        super().__init__(
            f"IK {result.status.value}: position error {result.pos_err_m * 1e3:.2f} mm, "
            f"angle error {np.degrees(result.rot_err_rad):.2f} deg after {result.iterations} "
            "iterations"
        )


@dataclass(frozen=True)
class IKResult:
    """An IK answer. q is the best configuration found [rad]; use it only when ok is True."""

    q: np.ndarray
    status: IKStatus
    pos_err_m: float
    rot_err_rad: float
    iterations: int

    @property
    def ok(self) -> bool:
        """Whether the solve converged."""
        return self.status is IKStatus.CONVERGED

    def raise_for_status(self) -> IKResult:
        """Return self when converged, else raise IKError."""
        if not self.ok:
            raise IKError(self)
        return self


@dataclass(frozen=True)
class IKConfig:
    """Differential-IK settings.

    tol_pos_m / tol_rot_rad: success tolerance (the IK target: 0.5 mm and 0.5 deg).
    stop_pos_m / stop_rot_rad: iterate until this tighter error (or max_iters), so a converged
      answer has margin. dt_s: pseudo time step of one iteration; with the velocity limits it
      bounds each iteration's joint step to v_max * dt_s. posture_cost: weight of the posture
      task (small: it shapes the null space, the tip task dominates); it is dropped once the tip
      is within refine_pos_m so it cannot bias the final answer. damping: Levenberg-Marquardt
      damping of the tip task (keeps steps finite near singularities).
    """

    tol_pos_m: float = 5e-4
    tol_rot_rad: float = float(np.radians(0.5))
    stop_pos_m: float = 5e-5
    stop_rot_rad: float = float(np.radians(0.05))
    max_iters: int = 300
    dt_s: float = 0.1
    position_cost: float = 1.0  # [cost / m]
    orientation_cost: float = 0.2  # [cost / rad]
    posture_cost: float = 1e-3  # [cost / rad]
    refine_pos_m: float = 2e-3
    damping: float = 1e-4
    solver: str = "daqp"
    restarts: int = 3  # extra starts (HOME_Q, then seeded perturbations) after a failed solve


class Kinematics:
    """Pinocchio model of the robot and probe, placed in the world by RobotConfig.

    All poses are (x, y, z, qw, qx, qy, qz) in the world frame unless a name says otherwise.
    """

    def __init__(self, config: RobotConfig | None = None, urdf_path: str | Path | None = None):
        self.config = config or RobotConfig()
        self.urdf_path = Path(urdf_path) if urdf_path else write_urdf(probe=self.config.probe)
        self.model = pin.buildModelFromUrdf(str(self.urdf_path))
        self.data = self.model.createData()
        self.tip_frame_id = self.model.getFrameId(TIP_LINK)
        self.T_world_base = self.config.base_pose()
        self._pose_base_world = pose_inverse(self.T_world_base)
        self._M_base_world = pin.SE3(pose_to_matrix(self._pose_base_world))
        self.q_lower = self.model.lowerPositionLimit.copy()
        self.q_upper = self.model.upperPositionLimit.copy()
        self.v_max = self.model.velocityLimit.copy()
        self.home_q = HOME_Q.copy()

    # --- forward kinematics ------------------------------------------------------------------

    def tip_pose(self, q: np.ndarray) -> np.ndarray:
        """Return the tip pose [7] in the world for one configuration.

        Args:
            q: Joint positions [7] [rad].
        """
        return pose_compose(self.T_world_base, self.tip_pose_base(q))

    def tip_pose_base(self, q: np.ndarray) -> np.ndarray:
        """Return the tip pose [7] in the robot base frame for joint positions q [7] [rad]."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=np.float64))
        return matrix_to_pose(self.data.oMf[self.tip_frame_id].homogeneous)

    def tip_poses(self, qs: np.ndarray) -> np.ndarray:
        """Return tip poses [N, 7] in the world for configurations qs [N, 7] [rad]."""
        return np.stack([self.tip_pose(q) for q in np.asarray(qs)])

    def within_limits(self, q: np.ndarray, tol: float = 1e-9) -> bool:
        """Tell whether q lies within the position limits.

        Args:
            q: Joint positions [7] [rad].
            tol: Allowed excess beyond each limit [rad].
        """
        q = np.asarray(q)
        return bool(np.all(q >= self.q_lower - tol) and np.all(q <= self.q_upper + tol))

    def random_configurations(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Draw n configurations [n, 7] [rad] uniformly within the joint limits."""
        return rng.uniform(self.q_lower, self.q_upper, size=(n, N_JOINTS))

    def limit_step(self, q_from: np.ndarray, q_to: np.ndarray, dt_s: float) -> np.ndarray:
        """Return q_to, moved back toward q_from so no joint exceeds its velocity limit over dt_s.

        Args:
            q_from: Current joint positions [7] [rad].
            q_to: Wanted joint positions [7] [rad].
            dt_s: The time the step takes [s].
        """
        step = np.asarray(q_to) - np.asarray(q_from)
        scale = np.max(np.abs(step) / (self.v_max * dt_s))
        return np.asarray(q_from) + (step / scale if scale > 1.0 else step)

    # --- inverse kinematics ------------------------------------------------------------------

    def _errors(self, M_target_base: pin.SE3) -> tuple[float, float]:
        M = self.data.oMf[self.tip_frame_id]
        pos = float(np.linalg.norm(M.translation - M_target_base.translation))
        R_err = M.rotation.T @ M_target_base.rotation
        rot = float(np.linalg.norm(pin.log3(R_err)))
        return pos, rot

    def out_of_reach(self, target_pose_world: np.ndarray) -> bool:
        """Tell whether the wrist centre cannot get to where this tip pose needs it (a cheap test).

        Args:
            target_pose_world: The tip pose [7] in the world (position [m]).
        """
        T = pose_to_matrix(pose_compose(self._pose_base_world, target_pose_world))
        wrist = T[:3, 3] - T[:3, 2] * (self.config.probe.tip_offset_m + 0.081)
        d = float(np.linalg.norm(wrist - [0.0, 0.0, _SHOULDER_Z_M]))
        return not _ARM_MIN_REACH_M <= d <= _ARM_REACH_M

    def solve_ik(
        self,
        target_pose_world: np.ndarray,
        q_init: np.ndarray | None = None,
        config: IKConfig | None = None,
        q_posture: np.ndarray | None = None,
    ) -> IKResult:
        """Find the joint configuration that puts the tip at target_pose_world.

        Returns an IKResult; check .ok (or call .raise_for_status()). Never raises for an
        unreachable target.

        Args:
            target_pose_world: The tip pose [7] in the world (position [m]).
            q_init: Start joint positions [7] [rad] (a warm start from the current configuration
                when tracking); default HOME_Q.
            config: IK settings (tolerances [m], [rad]); default IKConfig().
            q_posture: Joint positions [7] [rad] the null space is pulled toward; default HOME_Q.
        """
        cfg = config or IKConfig()
        q0 = np.clip(
            np.asarray(q_init if q_init is not None else self.home_q, np.float64),
            self.q_lower,
            self.q_upper,
        )
        M_target = self._M_base_world * pin.SE3(pose_to_matrix(target_pose_world))
        if self.out_of_reach(target_pose_world):
            self.tip_pose_base(q0)
            pos, rot = self._errors(M_target)
            return IKResult(q0, IKStatus.OUT_OF_REACH, pos, rot, 0)
        posture_q = self.home_q if q_posture is None else np.asarray(q_posture, np.float64)
        result = self._solve_from(M_target, q0, cfg, posture_q)
        # A local minimum at a joint limit is the usual failure: try fresh, deterministic starts
        # (seeded from the target so the answer does not depend on call history).
        seed = int(np.abs(np.asarray(target_pose_world[:3]) * 1e5).sum()) % (2**31)
        rng = np.random.default_rng(seed)
        iterations = result.iterations
        for k in range(cfg.restarts):
            if result.ok:
                break
            start = (
                self.home_q
                if k == 0
                else np.clip(
                    self.home_q + rng.normal(0.0, 0.6, N_JOINTS), self.q_lower, self.q_upper
                )
            )
            r = self._solve_from(M_target, start, cfg, posture_q)
            iterations += r.iterations
            if r.ok or r.pos_err_m < result.pos_err_m:
                result = r
        return IKResult(result.q, result.status, result.pos_err_m, result.rot_err_rad, iterations)

    def _solve_from(
        self, M_target: pin.SE3, q0: np.ndarray, cfg: IKConfig, q_posture: np.ndarray
    ) -> IKResult:
        import pink
        from pink.tasks import FrameTask, PostureTask

        configuration = pink.Configuration(self.model, self.data, q0, copy_data=False)
        tip_task = FrameTask(
            TIP_LINK,
            position_cost=cfg.position_cost,
            orientation_cost=cfg.orientation_cost,
            lm_damping=cfg.damping,
        )
        tip_task.set_target(M_target)
        posture = PostureTask(cost=cfg.posture_cost)
        posture.set_target(q_posture)
        best_q, best = q0.copy(), (np.inf, np.inf)
        it = 0
        for it in range(1, cfg.max_iters + 1):  # noqa: B007 (it is reported)
            pos, rot = self._errors(M_target)
            if pos + 0.1 * rot < best[0] + 0.1 * best[1]:
                best_q, best = configuration.q.copy(), (pos, rot)
            if pos <= cfg.stop_pos_m and rot <= cfg.stop_rot_rad:
                break
            tasks = [tip_task] if pos < cfg.refine_pos_m else [tip_task, posture]
            try:
                v = pink.solve_ik(
                    configuration, tasks, cfg.dt_s, solver=cfg.solver, safety_break=False
                )
            except pink.exceptions.PinkError:
                break
            configuration.integrate_inplace(v, cfg.dt_s)
        else:
            pos, rot = self._errors(M_target)
            if pos + 0.1 * rot < best[0] + 0.1 * best[1]:
                best_q, best = configuration.q.copy(), (pos, rot)
        best_q = np.clip(best_q, self.q_lower, self.q_upper)
        pos, rot = best
        ok = pos <= cfg.tol_pos_m and rot <= cfg.tol_rot_rad
        status = IKStatus.CONVERGED if ok else IKStatus.NOT_CONVERGED
        return IKResult(best_q, status, pos, rot, it)
