"""The observation/action spec: what the policy sees and returns, and a validator for it.

One typed description, shared by the camera, the dataset, the network, the ONNX graph and the
service. Observation (single or batched with a leading B axis):
rgb uint8 [H, W, 3]; depth float32 [H, W] metres along the optical axis (0 = no return);
mask uint8 [H, W] in {0, 1}; pose float32 [7] = (x, y, z, qw, qx, qy, qz) in the camera frame.
Action: delta float32 [7] = p_{t+N} - p_t in the camera frame, and its standard deviation [7].
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from typing import Any

import numpy as np

from contract.errors import ContractError, ErrorCode
from contract.pose import POSE_DIM, POSE_LAYOUT

OBS_KEYS = ("rgb", "depth", "mask", "pose")
ACTION_KEYS = ("delta", "std")
OBS_DTYPES = {"rgb": np.uint8, "depth": np.float32, "mask": np.uint8, "pose": np.float32}
ACTION_DTYPES = {"delta": np.float32, "std": np.float32}


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """Image size, horizon and tolerances of the observation -> action contract.

    Units: metres, seconds. `quat_norm_tol` is how far |q| of the observed pose may be from 1.
    """

    height: int = 128
    width: int = 128
    action_horizon: int = 10  # N: the action is p_{t+N} - p_t
    control_rate_hz: float = 10.0
    max_depth_m: float = 5.0  # a laparoscope sees centimetres; beyond this a depth is corrupt
    quat_norm_tol: float = 0.05
    pose_frame: str = "camera (OpenCV: x right, y down, z forward)"

    def __post_init__(self) -> None:
        for name in ("height", "width", "action_horizon"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: must be a positive integer, got {v!r}")
        if not self.control_rate_hz > 0:
            raise ValueError(f"control_rate_hz: must be > 0, got {self.control_rate_hz!r}")

    @property
    def image_shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    def obs_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-sample shapes (no batch axis) of each observation key."""
        h, w = self.height, self.width
        return {"rgb": (h, w, 3), "depth": (h, w), "mask": (h, w), "pose": (POSE_DIM,)}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description, with dtypes and units, for model cards and ONNX metadata."""
        d = dataclasses.asdict(self)
        d["pose_layout"] = list(POSE_LAYOUT)
        d["units"] = {"position": "m", "depth": "m", "time": "s", "angle": "rad"}
        d["observation"] = {
            k: {"dtype": np.dtype(OBS_DTYPES[k]).name, "shape": ["B", *s]}
            for k, s in self.obs_shapes().items()
        }
        d["action"] = {
            k: {"dtype": np.dtype(ACTION_DTYPES[k]).name, "shape": ["B", POSE_DIM]}
            for k in ACTION_KEYS
        }
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PolicySpec:
        """Inverse of to_dict; unknown keys (the derived description) are ignored."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def validate_observation(
    obs: Mapping[str, np.ndarray], spec: PolicySpec | None = None
) -> dict[str, np.ndarray]:
    """Check an observation and return it batched (leading B axis on every key).

    Accepts one observation or a batch; all keys must agree. With `spec`, the image size must be
    the spec's; without, any size consistent across keys. Raises ContractError naming the field
    and the problem: missing or unknown key, dtype, shape, NaN/Inf, mask outside {0, 1},
    negative or absurd depth, quaternion norm far from 1.
    """
    limits = spec or PolicySpec()
    for key in OBS_KEYS:
        if key not in obs:
            raise ContractError(ErrorCode.MISSING_FIELD, "required observation is missing", key)
    extra = sorted(set(obs) - set(OBS_KEYS))
    if extra:
        raise ContractError(ErrorCode.UNKNOWN_FIELD, "not an observation key", extra[0])
    arrs = {k: np.asarray(obs[k]) for k in OBS_KEYS}
    for key, arr in arrs.items():
        if arr.dtype != OBS_DTYPES[key]:
            raise ContractError(
                ErrorCode.BAD_DTYPE,
                f"expected dtype {np.dtype(OBS_DTYPES[key]).name}, got {arr.dtype.name}",
                key,
            )

    batched = arrs["pose"].ndim == 2
    if arrs["pose"].ndim not in (1, 2) or arrs["pose"].shape[-1] != POSE_DIM:
        raise ContractError(
            ErrorCode.BAD_SHAPE, f"expected [7] or [B, 7], got {list(arrs['pose'].shape)}", "pose"
        )
    if not batched:
        arrs = {k: a[None] for k, a in arrs.items()}
    b = arrs["pose"].shape[0]
    if b == 0:
        raise ContractError(ErrorCode.BAD_SHAPE, "empty batch (B = 0)", "pose")
    if spec is not None:
        h, w = spec.height, spec.width
    elif arrs["depth"].ndim == 3:
        h, w = arrs["depth"].shape[1:]
    else:
        got = list(arrs["depth"].shape if batched else arrs["depth"].shape[1:])
        raise ContractError(ErrorCode.BAD_SHAPE, f"expected [H, W] per sample, got {got}", "depth")
    want = {"rgb": (b, h, w, 3), "depth": (b, h, w), "mask": (b, h, w), "pose": (b, POSE_DIM)}
    for key, arr in arrs.items():
        if arr.shape != want[key]:
            shown = list(want[key]) if batched else list(want[key][1:])
            got = list(arr.shape) if batched else list(arr.shape[1:])
            raise ContractError(ErrorCode.BAD_SHAPE, f"expected shape {shown}, got {got}", key)

    for key in ("depth", "pose"):
        if not np.all(np.isfinite(arrs[key])):
            raise ContractError(ErrorCode.NON_FINITE, "contains NaN or Inf", key)
    mask = arrs["mask"]
    if mask.size and mask.max() > 1:
        raise ContractError(
            ErrorCode.BAD_VALUE, f"values must be 0 or 1, found {int(mask.max())}", "mask"
        )
    depth = arrs["depth"]
    if depth.size and depth.min() < 0:
        raise ContractError(
            ErrorCode.BAD_VALUE,
            f"must be >= 0 metres (0 = no return), found {depth.min():.4g}",
            "depth",
        )
    if depth.size and depth.max() > limits.max_depth_m:
        raise ContractError(
            ErrorCode.BAD_VALUE,
            f"{depth.max():.4g} m is beyond {limits.max_depth_m} m; depth must be in metres",
            "depth",
        )
    qn = np.linalg.norm(arrs["pose"][:, 3:].astype(np.float64), axis=-1)
    worst = float(np.max(np.abs(qn - 1.0)))
    if worst > limits.quat_norm_tol:
        raise ContractError(
            ErrorCode.BAD_VALUE,
            f"quaternion norm must be 1 +/- {limits.quat_norm_tol}, found "
            f"{float(qn[np.argmax(np.abs(qn - 1.0))]):.4g}",
            "pose",
        )
    return arrs


def example_observation(
    batch: int = 1, height: int = 128, width: int = 128, seed: int = 0
) -> dict[str, np.ndarray]:
    """A valid, batched observation: random RGB, depth about 10 cm, a disc mask, a unit pose.

    For examples and tests of code that moves observations around (wire, service, client).
    """
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width]
    disc = ((yy - height / 2) ** 2 + (xx - width / 2) ** 2) < (min(height, width) / 4) ** 2
    q = rng.normal(size=(batch, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return {
        "rgb": rng.integers(0, 256, size=(batch, height, width, 3), dtype=np.uint8),
        "depth": (0.10 + 0.01 * rng.random((batch, height, width))).astype(np.float32),
        "mask": np.broadcast_to(disc, (batch, height, width)).astype(np.uint8),
        "pose": np.concatenate([rng.normal(0, 0.02, (batch, 3)) + [0, 0, 0.07], q], 1).astype(
            np.float32
        ),
    }
