"""The virtual laparoscope: a pinhole RGBD camera (OpenCV convention) and its pybullet matrices.

Camera frame: x right, y down, z forward (OpenCV). Pixel (u, v) = (column, row), with integer
coordinates at pixel centres, as OpenCV's K assumes: u = fx * X / Z + cx. A centred principal
point is therefore cx = (W - 1) / 2. Depth is metric distance along the optical axis (camera z)
[m]; 0 marks pixels with no return.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from gammapilot.contract.pose import matrix_to_pose, pose_compose

# OpenCV camera frame -> OpenGL camera frame (y up, looking along -z): flip y and z.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def intrinsics_from_fov(fov_deg: float, width: int, height: int) -> np.ndarray:
    """Return K [3, 3] for a vertical field of view, square pixels and a centred principal point.

    Args:
        fov_deg: Vertical field of view [deg], in (0, 179).
        width: Image width [px].
        height: Image height [px].
    """
    if not 0.0 < fov_deg < 179.0:
        raise ValueError(f"fov_deg must lie in (0, 179), got {fov_deg}")
    fy = (height / 2.0) / np.tan(np.radians(fov_deg) / 2.0)
    return np.array([[fy, 0.0, (width - 1) / 2.0], [0.0, fy, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def look_at_matrix(
    eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0), roll_deg: float = 0.0
) -> np.ndarray:
    """Return T_world_cam [4, 4] (OpenCV) for a camera at `eye` looking at `target`.

    Args:
        eye: Camera position in the world [3] [m].
        target: Point the optical axis passes through [3] [m].
        up: World direction that appears toward the top of the image (image -y); when it is
            parallel to the viewing direction, world +y is used instead, then world +x.
        roll_deg: Rotation about the optical axis [deg]; positive turns the image content
            clockwise.
    """
    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    f = target - eye
    dist = np.linalg.norm(f)
    if dist < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    z = f / dist
    x = None
    for hint in (np.asarray(up, np.float64), np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])):
        c = np.cross(z, hint)
        if np.linalg.norm(c) > 1e-6 * max(np.linalg.norm(hint), 1e-12):
            x = c / np.linalg.norm(c)
            break
    y = np.cross(z, x)
    if roll_deg:
        r = np.radians(roll_deg)
        x, y = np.cos(r) * x + np.sin(r) * y, -np.sin(r) * x + np.cos(r) * y
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


@dataclass(frozen=True)
class Camera:
    """A pinhole RGBD camera.

    K: intrinsics [3, 3] (fx, fy, cx, cy in pixels, OpenCV convention). T_world_cam: pose of the
    camera in the world [4, 4], OpenCV frame. near_m / far_m: clipping range [m]; depth at or
    beyond far_m reads 0 (no return). The default far_m equals PolicySpec.max_depth_m.
    """

    K: np.ndarray
    T_world_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    width: int = 128
    height: int = 128
    near_m: float = 0.01
    far_m: float = 5.0

    def __post_init__(self):
        K = np.asarray(self.K, np.float64)
        T = np.asarray(self.T_world_cam, np.float64)
        if K.shape != (3, 3) or T.shape != (4, 4):
            raise ValueError(f"Camera: K must be 3x3 and T_world_cam 4x4, got {K.shape}, {T.shape}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"Camera: image size must be positive, got {self.width}x{self.height}")
        if not 0 < self.near_m < self.far_m:
            raise ValueError(f"Camera: need 0 < near_m < far_m, got {self.near_m}, {self.far_m}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "T_world_cam", T)
        # What the closed loop asks of a fixed camera every tick, computed once: keyed by the
        # bytes of K and T_world_cam, so an array changed in place is never served stale.
        object.__setattr__(self, "_derived", {})

    def _cached(self, name: str, make):
        """Return make(), called once per value of K, T_world_cam and the image size."""
        key = (name, self.K.tobytes(), self.T_world_cam.tobytes(), self.width, self.height)
        got = self._derived.get(key)
        if got is None:
            if len(self._derived) > 8:
                self._derived.clear()
            got = self._derived[key] = make()
        return got

    # --- constructors -----------------------------------------------------------------------

    @classmethod
    def from_fov(
        cls,
        T_world_cam: np.ndarray,
        fov_deg: float = 60.0,
        width: int = 128,
        height: int = 128,
        **kw,
    ) -> Camera:
        """Build a camera at T_world_cam with a vertical field of view.

        Args:
            T_world_cam: Camera pose in the world [4, 4], OpenCV frame (translation [m]).
            fov_deg: Vertical field of view [deg].
            width: Image width [px].
            height: Image height [px].
            **kw: Further Camera fields (near_m, far_m [m]).
        """
        return cls(
            K=intrinsics_from_fov(fov_deg, width, height),
            T_world_cam=T_world_cam,
            width=width,
            height=height,
            **kw,
        )

    @classmethod
    def look_at(
        cls,
        eye: np.ndarray,
        target: np.ndarray,
        up: np.ndarray = (0.0, 0.0, 1.0),
        roll_deg: float = 0.0,
        fov_deg: float = 60.0,
        width: int = 128,
        height: int = 128,
        **kw,
    ) -> Camera:
        """Build a camera at `eye` looking at `target` (see look_at_matrix).

        Args:
            eye: Camera position in the world [3] [m].
            target: Point the optical axis passes through [3] [m].
            up: World direction toward the top of the image.
            roll_deg: Rotation about the optical axis [deg].
            fov_deg: Vertical field of view [deg].
            width: Image width [px].
            height: Image height [px].
            **kw: Further Camera fields (near_m, far_m [m]).
        """
        return cls.from_fov(look_at_matrix(eye, target, up, roll_deg), fov_deg, width, height, **kw)

    def with_pose(self, T_world_cam: np.ndarray) -> Camera:
        """Return the same camera moved to T_world_cam [4, 4] (translation [m])."""
        return replace(self, T_world_cam=np.asarray(T_world_cam, np.float64))

    # --- frames -----------------------------------------------------------------------------

    @property
    def pose_world(self) -> np.ndarray:
        """T_world_cam as a pose (x, y, z, qw, qx, qy, qz)."""
        return matrix_to_pose(self.T_world_cam)

    @property
    def fov_deg(self) -> float:
        """Vertical field of view [deg]."""
        return float(np.degrees(2 * np.arctan((self.height / 2) / self.K[1, 1])))

    def world_to_cam(self, points_world: np.ndarray) -> np.ndarray:
        """Transform points [..., 3] [m] from the world into the camera frame."""
        T = np.linalg.inv(self.T_world_cam)
        return np.asarray(points_world) @ T[:3, :3].T + T[:3, 3]

    def pose_in_camera(self, pose_world: np.ndarray) -> np.ndarray:
        """Express world poses [..., 7] in the camera frame (the paper's p_t).

        The quaternion sign follows the input's, so a sign-continuous trajectory stays continuous
        (contract.pose.change_frame with the inverse of T_world_cam, its pose computed once).

        Args:
            pose_world: Poses [..., 7] in the world (position [m]).
        """
        cam_world = self._cached("cam_world",
                                 lambda: matrix_to_pose(np.linalg.inv(self.T_world_cam)))
        return pose_compose(cam_world, pose_world)

    def pose_in_world(self, pose_cam: np.ndarray) -> np.ndarray:
        """Express camera-frame poses [..., 7] (position [m]) in the world (sign kept)."""
        return pose_compose(self._cached("world_cam", lambda: matrix_to_pose(self.T_world_cam)),
                            pose_cam)

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points: pixel coordinates (u, v) [..., 2] [px] and depth z [...] [m].

        Args:
            points_world: Points [..., 3] in the world [m].
        """
        pc = self.world_to_cam(points_world)
        z = pc[..., 2]
        uv = (pc[..., :2] / z[..., None]) * self.K[[0, 1], [0, 1]] + self.K[:2, 2]
        return uv, z

    def pixel_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Return the u, v pixel-centre coordinates [px], each [H, W]."""
        return np.meshgrid(
            np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64)
        )

    def back_project(self, depth_m: np.ndarray) -> np.ndarray:
        """Return the world points [H, W, 3] [m] of every pixel of a depth image.

        Pixels with depth 0 come back as NaN.

        Args:
            depth_m: Depth image [H, W] along the optical axis (camera z) [m]; 0: no return.
        """
        x, y = self._cached("rays", self._normalised_grid)
        z = np.where(depth_m > 0, depth_m, np.nan).astype(np.float64)
        pc = np.stack([x * z, y * z, z], axis=-1)
        return pc @ self.T_world_cam[:3, :3].T + self.T_world_cam[:3, 3]

    def _normalised_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Return (u - cx) / fx and (v - cy) / fy at every pixel centre, each [H, W]."""
        u, v = self.pixel_grid()
        return (u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1]

    def pixel_rays_world(self) -> tuple[np.ndarray, np.ndarray]:
        """Return the ray origin [3] [m] and unit directions [H, W, 3] through each pixel centre."""
        u, v = self.pixel_grid()
        d = np.stack(
            [(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1], np.ones_like(u)],
            axis=-1,
        )
        d = d @ self.T_world_cam[:3, :3].T
        return self.T_world_cam[:3, 3].copy(), d / np.linalg.norm(d, axis=-1, keepdims=True)

    # --- pybullet ---------------------------------------------------------------------------

    def view_matrix(self) -> list[float]:
        """Return the pybullet view matrix (world -> OpenGL camera), column-major, 16 floats."""
        V = np.linalg.inv(self.T_world_cam @ _CV_TO_GL)
        return V.T.reshape(-1).tolist()

    def projection_matrix(self, renderer: str = "tiny") -> list[float]:
        """Return the pybullet projection matrix built from K (no field of view), column-major.

        Args:
            renderer: "tiny" (TinyRenderer) or "egl" (OpenGL); they sample pixels differently.
        """
        W, H, n, f = self.width, self.height, self.near_m, self.far_m
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        if renderer == "tiny":
            # TinyRenderer samples column i at window x = i and returns image row v from window
            # y = H - 1 - v, not at pixel centres: measured against ray casts, a centre-sampling
            # matrix leaves a half-pixel shift (up to 2.7 mm at grazing views at 10 cm). So
            # OpenCV u maps to window x = u, and v to window y = H - 1 - v.
            ox, oy = 0.0, 1.0
        elif renderer == "egl":
            # OpenGL samples pixel centres: u maps to window x = u + 0.5, v to H - (v + 0.5).
            ox, oy = 0.5, 0.5
        else:
            raise ValueError(f"renderer must be 'tiny' or 'egl', got {renderer!r}")
        P = np.array(
            [
                [2 * fx / W, 0.0, 1.0 - 2 * (cx + ox) / W, 0.0],
                [0.0, 2 * fy / H, 2 * (cy + oy) / H - 1.0, 0.0],
                [0.0, 0.0, -(f + n) / (f - n), -2 * f * n / (f - n)],
                [0.0, 0.0, -1.0, 0.0],
            ]
        )
        return P.T.reshape(-1).tolist()

    def depth_from_buffer(self, buffer: np.ndarray) -> np.ndarray:
        """Convert pybullet's depth buffer d in [0, 1] to metric depth along the optical axis [m].

        z = far * near / (far - (far - near) * d); pixels at the far plane (no return) read 0.

        Args:
            buffer: pybullet's depth buffer [H, W] (unitless, in [0, 1]).
        """
        d = np.asarray(buffer, np.float64)
        n, f = self.near_m, self.far_m
        z = f * n / (f - (f - n) * d)
        return np.where(d >= 1.0 - 1e-7, 0.0, z).astype(np.float32)

    def to_dict(self) -> dict:
        """Return a JSON-able description (K, T_world_cam, size, clipping)."""
        return {
            "K": self.K.tolist(),
            "T_world_cam": self.T_world_cam.tolist(),
            "width": self.width,
            "height": self.height,
            "near_m": self.near_m,
            "far_m": self.far_m,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        """Build a camera from `to_dict`'s output."""
        return cls(
            K=np.asarray(d["K"]),
            T_world_cam=np.asarray(d["T_world_cam"]),
            width=int(d["width"]),
            height=int(d["height"]),
            near_m=float(d["near_m"]),
            far_m=float(d["far_m"]),
        )
