"""The observation/action spec: what the policy sees and returns, and a validator for it.

One typed description, shared by the camera, the dataset, the network, the ONNX graph and the
service. Observation (single or batched with a leading B axis):
rgb uint8 [H, W, 3]; depth float32 [H, W] metres along the optical axis (0 = no return);
mask uint8 [H, W] in {0, 1}; pose float32 [7] = (x, y, z, qw, qx, qy, qz) in the camera frame;
and, for a policy with scan memory (history_length L > 0), history float32 [L, 7]: the tip's past
poses in the current camera frame, oldest first, entry j taken at tick max(t - (L - j) * stride,
0) (`history_indices`), so before the scan's start the first pose repeats; and, for a policy that
reads the probe's counts (count_input), count_rate float32 [L]: the probe's mean count rate
[counts/s] over the `stride` ticks that start at each history entry's tick, of the ticks before
the current one (`count_rates`; 0 where no tick is in the window yet).
Action: delta float32 [7] = p_{t+N} - p_t in the camera frame, and its standard deviation [7];
a policy with a learned stop also returns done float32 [] in [0, 1]: its probability that the
scan is complete (the expert would stop here).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
from collections.abc import Mapping
from typing import Any

import numpy as np

from gammapilot.contract.errors import ContractError, ErrorCode
from gammapilot.contract.pose import POSE_DIM, POSE_LAYOUT

OBS_KEYS = ("rgb", "depth", "mask", "pose")  # what every policy needs
HISTORY_KEY = "history"  # scan memory: only for a spec with history_length > 0
COUNT_KEY = "count_rate"  # the probe's counts at the history's ticks: only with count_input
DONE_KEY = "done"  # the learned stop: only from a spec with stop_output
ACTION_KEYS = ("delta", "std")
OBS_DTYPES = {"rgb": np.uint8, "depth": np.float32, "mask": np.uint8, "pose": np.float32,
              HISTORY_KEY: np.float32, COUNT_KEY: np.float32}
ACTION_DTYPES = {"delta": np.float32, "std": np.float32, DONE_KEY: np.float32}


def history_indices(t: np.ndarray | int, length: int, stride: int) -> np.ndarray:
    """Return the tick indices [..., L] of the history at tick(s) t, oldest first.

    Entry j is max(t - (L - j) * stride, 0) (the last is `stride` ticks ago); before tick 0 the
    start repeats.

    Args:
        t: The current tick(s) [ticks], any shape.
        length: The history length L [entries].
        stride: Ticks between history entries [ticks].
    """
    t = np.asarray(t, np.int64)
    back = (length - np.arange(length, dtype=np.int64)) * int(stride)
    return np.maximum(t[..., None] - back, 0)


def count_rates(counts: np.ndarray, t: np.ndarray | int, length: int, stride: int,
                dt: float) -> np.ndarray:
    """Return the count rates [..., L] [counts/s] a count-aware policy sees at tick(s) t.

    Oldest first. Entry j is the mean rate over the ticks t_j ... t_j + stride - 1 (t_j: history
    entry j's tick, `history_indices`) of those before tick t: the counts of tick t itself are
    not in when its request goes out. A tick whose counts are unknown (NaN, or past the end
    of `counts`) is left out of its window; 0 where no tick is known (the scan's first tick).

    Args:
        counts: The probe's counts per tick from tick 0 [counts].
        t: The current tick(s) [ticks], any shape.
        length: The history length L [entries].
        stride: Ticks between history entries [ticks].
        dt: The control period [s].
    """
    c = np.asarray(counts, np.float64).ravel()
    t = np.asarray(t, np.int64)
    known = np.isfinite(c)
    cum = np.concatenate([[0.0], np.cumsum(np.where(known, c, 0.0))])
    seen = np.concatenate([[0], np.cumsum(known)])
    lo = np.minimum(history_indices(t, length, stride), len(c))
    hi = np.maximum(np.minimum(np.minimum(lo + int(stride), t[..., None]), len(c)), lo)
    n = seen[hi] - seen[lo]
    total = cum[hi] - cum[lo]
    return np.where(n > 0, total / np.maximum(n, 1) / float(dt), 0.0).astype(np.float32)


# The learned stop's label: the scan is done where less than this much of the expert's path
# is left (at the expert's 1 cm/s and 10 Hz, the last three ticks).
DONE_WITHIN_M = 0.003


def remaining_path_m(positions: np.ndarray) -> np.ndarray:
    """Return the path length [m] left from each point of a path to its end, [T].

    Args:
        positions: Points along the path [T, 3] [m].
    """
    p = np.asarray(positions, np.float64)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]])


# The largest image side the commands take [px]: one observation of 2048 x 2048 is 32 MiB on
# the wire, half its default payload limit (wire.DEFAULT_MAX_BYTES); a camera of the paper's
# kind is 128 x 128.
MAX_IMAGE_PX = 2048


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
    # scan memory: L past tip poses at a stride of `history_stride` ticks (0: no memory)
    history_length: int = 0
    history_stride: int = 1
    stop_output: bool = False  # the policy returns `done`, its learned stop
    # the policy reads the probe's counts: count_rate [L] beside history (count_rates)
    count_input: bool = False
    # what the model assumes about the camera and the probe (None: nothing, any camera): K
    # [3, 3] for images of height x width, and the tip's standoff above the tissue [m]
    camera_K: tuple[tuple[float, float, float], ...] | None = None  # noqa: N815 (K as written)
    standoff_m: float | None = None

    def __post_init__(self) -> None:
        for name in ("height", "width", "action_horizon", "history_stride"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: must be a positive integer, got {v!r}")
        if not isinstance(self.history_length, int) or self.history_length < 0:
            raise ValueError(f"history_length: must be an integer >= 0, got "
                             f"{self.history_length!r}")
        if self.count_input and not self.history_length:
            raise ValueError("count_input: needs scan memory (history_length > 0)")
        if not self.control_rate_hz > 0:
            raise ValueError(f"control_rate_hz: must be > 0, got {self.control_rate_hz!r}")
        if self.camera_K is not None:
            K = np.asarray(self.camera_K, np.float64)
            if K.shape != (3, 3) or not np.all(np.isfinite(K)):
                raise ValueError(f"camera_K: must be a finite 3x3, got {self.camera_K!r}")
            object.__setattr__(self, "camera_K", tuple(tuple(map(float, r)) for r in K))
        if self.standoff_m is not None and not self.standoff_m > 0:
            raise ValueError(f"standoff_m: must be > 0, got {self.standoff_m!r}")

    @property
    def obs_keys(self) -> tuple[str, ...]:
        """The observation keys this spec needs, in order.

        OBS_KEYS, history with scan memory, count_rate when it reads the counts.
        """
        return (OBS_KEYS + ((HISTORY_KEY,) if self.history_length else ())
                + ((COUNT_KEY,) if self.count_input else ()))

    @property
    def action_keys(self) -> tuple[str, ...]:
        """The outputs: delta, std, and done with a learned stop."""
        return ACTION_KEYS + ((DONE_KEY,) if self.stop_output else ())

    @property
    def image_shape(self) -> tuple[int, int]:
        """The image size (height, width) [px]."""
        return (self.height, self.width)

    def obs_shapes(self) -> dict[str, tuple[int, ...]]:
        """Return the per-sample shapes (no batch axis) of each observation key."""
        h, w = self.height, self.width
        shapes = {"rgb": (h, w, 3), "depth": (h, w), "mask": (h, w), "pose": (POSE_DIM,)}
        if self.history_length:
            shapes[HISTORY_KEY] = (self.history_length, POSE_DIM)
        if self.count_input:
            shapes[COUNT_KEY] = (self.history_length,)
        return shapes

    def to_dict(self) -> dict[str, Any]:
        """Return a JSON-ready description, with dtypes and units, for cards and ONNX metadata."""
        d = dataclasses.asdict(self)
        d["pose_layout"] = list(POSE_LAYOUT)
        d["units"] = {"position": "m", "depth": "m", "time": "s", "angle": "rad"}
        d["observation"] = {
            k: {"dtype": np.dtype(OBS_DTYPES[k]).name, "shape": ["B", *s]}
            for k, s in self.obs_shapes().items()
        }
        d["action"] = {
            k: {"dtype": np.dtype(ACTION_DTYPES[k]).name,
                "shape": ["B"] if k == DONE_KEY else ["B", POSE_DIM]}
            for k in self.action_keys
        }
        if self.camera_K is not None:
            d["camera_K"] = [list(r) for r in self.camera_K]
        return d

    def to_json(self) -> str:
        """Return `to_dict` as JSON text with sorted keys."""
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PolicySpec:
        """Build a spec from `to_dict`'s output; unknown (derived) keys are ignored."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


_DEFAULT_LIMITS = PolicySpec()  # the tolerances checked without a spec (frozen: shared)


def validate_observation(
    obs: Mapping[str, np.ndarray], spec: PolicySpec | None = None
) -> dict[str, np.ndarray]:
    """Check an observation and return it batched (leading B axis on every key).

    Accepts one observation or a batch; all keys must agree. With `spec`, the image size must be
    the spec's; without, any size consistent across keys, history optional and count_rate
    optional beside it. Raises ContractError naming the field and the problem: missing or
    unknown key (count_rate without history among them), dtype, shape, NaN/Inf, mask outside
    {0, 1}, negative or absurd depth, quaternion norm far from 1, negative count rate.

    Args:
        obs: rgb uint8 [(B,) H, W, 3], depth float32 [(B,) H, W] [m], mask uint8 [(B,) H, W],
            pose float32 [(B,) 7] (position [m], camera frame), history float32 [(B,) L, 7]
            for a spec with scan memory, and count_rate float32 [(B,) L] [counts/s] for a spec
            with count_input (L: history's).
        spec: The model's spec (image size [px], history length, count input, depth limit
            [m]), or None for the default limits.
    """
    batched = _plainly_valid(obs, spec)
    return batched if batched is not None else _check_observation(obs, spec)


_DTYPES = {k: np.dtype(v) for k, v in OBS_DTYPES.items()}
_POSE_SHAPE = (POSE_DIM,)
_U32 = np.dtype(np.uint32)
# A float32's bits read as uint32: +0 and up to the largest finite value lie below the bits of
# +inf; a NaN, +inf or anything with the sign bit set (a negative value, -0.0) at or above them
_F32_INF_BITS = int(np.float32(np.inf).view(np.uint32))
_NORM_MARGIN = 1e-9  # the fast path's quaternion norms round apart from _check_observation's


@functools.lru_cache(maxsize=32)
def _sample_layout(spec: PolicySpec) -> tuple[tuple[str, np.dtype, tuple[int, ...]], ...]:
    """Return (key, dtype, per-sample shape) of every observation key of `spec`, in key order.

    Kept per spec (PolicySpec is frozen and hashable: a spec with other fields is another entry).
    """
    shapes = spec.obs_shapes()
    return tuple((k, _DTYPES[k], shapes[k]) for k in spec.obs_keys)


# The spec asked last and its layout: a client or a service checks every observation against
# one spec object, and `is` spares the lru_cache's hash of all its fields (about 1 us) each time.
_last_layout: tuple[PolicySpec | None, tuple] = (None, ())


def _layout_for(spec: PolicySpec) -> tuple[tuple[str, np.dtype, tuple[int, ...]], ...]:
    global _last_layout
    last = _last_layout  # one read: another thread may replace it, never half of it
    if last[0] is spec:
        return last[1]
    layout = _sample_layout(spec)
    _last_layout = (spec, layout)
    return layout


@functools.lru_cache(maxsize=32)
def _sized_layout(h: int, w: int, length: int, counts: bool = False
                  ) -> tuple[tuple[str, np.dtype, tuple[int, ...]], ...]:
    """Return the layout of an observation of h x w images and `length` history poses (0: none).

    With `counts`, count_rate [length] too (only beside a history). Built once per size rather
    than per observation.
    """
    layout = (("rgb", _DTYPES["rgb"], (h, w, 3)), ("depth", _DTYPES["depth"], (h, w)),
              ("mask", _DTYPES["mask"], (h, w)), ("pose", _DTYPES["pose"], _POSE_SHAPE))
    if not length:
        return layout
    layout = (*layout, (HISTORY_KEY, _DTYPES[HISTORY_KEY], (length, POSE_DIM)))
    return (*layout, (COUNT_KEY, _DTYPES[COUNT_KEY], (length,))) if counts else layout


def _layout_of(obs: Mapping[str, np.ndarray], single: bool
               ) -> tuple[tuple[str, np.dtype, tuple[int, ...]], ...] | None:
    """Return the layout `obs` must have without a spec, or None where it cannot be told.

    The image size comes from its depth, the history length from its history (count_rate, when
    there, has one entry per history entry); None where those two cannot say, and for
    count_rate without history, which `_check_observation` refuses.
    """
    depth, hist = obs.get("depth"), obs.get(HISTORY_KEY)
    rank = 2 if single else 3
    if type(depth) is not np.ndarray or depth.ndim != rank:
        return None
    h, w = depth.shape[-2:]
    counts = COUNT_KEY in obs
    if HISTORY_KEY not in obs:
        return None if counts else _sized_layout(h, w, 0)
    if type(hist) is not np.ndarray or hist.ndim != rank or hist.shape[-2] == 0:
        return None
    return _sized_layout(h, w, hist.shape[-2], counts)


def plain_sizes(obs: Mapping[str, np.ndarray], spec: PolicySpec | None
                ) -> tuple[int, int, int, int, bool] | None:
    """Return (B, H, W, L, counts) of a plainly valid observation, else None.

    B = 1 for a single observation, L = 0 without history, counts: it carries count_rate (only
    beside a history). Plainly valid: numpy arrays of exactly the keys, dtypes and shapes
    required and values inside the limits. Otherwise
    `_check_observation` decides (and names what is wrong), so every refusal and its message
    come from one place.

    What this accepts `_check_observation` accepts too; it is the path every valid request
    takes on the client and the service, so it looks at each key once, against a layout
    worked out once per spec, and skips what a numpy array of the right dtype needs no
    longer (np.asarray, sorted key sets, ranks tried one by one). The arrays are checked as
    they are, without a batch axis added: encode_request writes their bytes from them.
    """
    pose = obs.get("pose")
    if type(pose) is not np.ndarray:
        return None
    single = pose.shape == _POSE_SHAPE
    if not single and (pose.ndim != 2 or pose.shape[1] != POSE_DIM or pose.shape[0] == 0):
        return None
    layout = _layout_for(spec) if spec is not None else _layout_of(obs, single)
    if layout is None or len(obs) != len(layout):
        return None
    b = 1 if single else pose.shape[0]
    for key, dtype, shape in layout:
        a = obs.get(key)
        if (type(a) is not np.ndarray or a.dtype != dtype
                or a.shape != (shape if single else (b, *shape))):
            return None
    if not _values_ok(obs, spec or _DEFAULT_LIMITS):
        return None
    # depth's size; the layouts list rgb, depth, mask, pose, then history, then count_rate (4,
    # 5 or 6 entries: count_rate never comes without history)
    h, w = layout[1][2]
    n = len(layout)
    return b, h, w, (layout[4][2][0] if n > 4 else 0), n == 6


def _plainly_valid(
    obs: Mapping[str, np.ndarray], spec: PolicySpec | None
) -> dict[str, np.ndarray] | None:
    """Return the observation batched when `plain_sizes` finds it plainly valid, else None.

    Batched as `_check_observation` returns it: the same keys in the same order, the same arrays.
    """
    sizes = plain_sizes(obs, spec)
    if sizes is None:
        return None
    keys = OBS_KEYS + ((HISTORY_KEY,) if sizes[3] else ()) + ((COUNT_KEY,) if sizes[4] else ())
    if obs["pose"].ndim == 1:
        return {k: obs[k][None] for k in keys}
    return {k: obs[k] for k in keys}


@functools.lru_cache(maxsize=8)
def _depth_bits_limit(max_depth_m: float) -> int:
    """Return the bits of the largest float32 <= max_depth_m, as a uint32 (-1: none can pass).

    Float32 values from +0 up compare as their bits do, read as uint32; a negative value (sign
    bit set), an infinity or a NaN (exponent all ones) reads larger than any finite limit's
    bits. So one max over the depth's bits checks 0 <= depth <= max_depth_m, finite, where
    min and max would scan the image twice (-0.0 is left to the full check, which takes it).
    """
    if not (math.isfinite(max_depth_m) and max_depth_m >= 0.0):
        return -1
    limit = np.float32(max_depth_m)
    if float(limit) > max_depth_m:
        limit = np.nextafter(limit, np.float32(0.0))
    return int(limit.view(np.uint32))


def _values_ok(arrs: Mapping[str, np.ndarray], limits: PolicySpec) -> bool:
    """Tell whether `_check_observation` would refuse no value of `arrs`.

    That is: depth finite in [0, max_depth_m], mask in {0, 1}, poses finite with unit
    quaternions, count rates finite and >= 0.
    """
    # The largest value as a.item(a.argmax()), not a.max(): the same number, but max goes
    # through numpy's ufunc reduction (type resolution, an iterator) and argmax through the
    # dtype's own loop, far less code; on the client each check follows a round trip, which
    # leaves little of numpy in the caches, so the code a call runs is most of what it costs.
    depth, bound = arrs["depth"], _depth_bits_limit(limits.max_depth_m)
    if bound < 0 or not depth.size:
        return False
    bits, mask = depth.view(_U32), arrs["mask"]
    if bits.item(bits.argmax()) > bound or mask.item(mask.argmax()) > 1:
        return False
    counts = arrs.get(COUNT_KEY)
    if counts is not None:
        # one max over the bits, as for depth: below +inf's exactly when finite and >= +0
        # (-0.0 reads above and is left to the full check, which takes it)
        bits = counts.view(_U32)
        if bits.item(bits.argmax()) >= _F32_INF_BITS:
            return False
    return all(_poses_ok(arrs[k], limits.quat_norm_tol)
               for k in ("pose", HISTORY_KEY) if k in arrs)


def _poses_ok(a: np.ndarray, tol: float) -> bool:
    """Tell whether every pose of `a` [..., 7] is finite, its quaternion norm within `tol` of 1."""
    if a.size == POSE_DIM:
        # One pose, the usual request: plain floats cost a fraction of numpy's per-call
        # overhead. A sum of float32 values cannot overflow in float64, so it is finite
        # exactly when they all are; a NaN or infinite quaternion fails the comparison.
        x, y, z, qw, qx, qy, qz = a.tolist() if a.ndim == 1 else a.ravel().tolist()
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        return math.isfinite(x + y + z) and abs(norm - 1.0) <= tol - _NORM_MARGIN
    if not np.isfinite(a).all():
        return False
    q = a[..., 3:].astype(np.float64)
    return float(np.max(np.abs(np.sqrt(np.einsum("...i,...i->...", q, q)) - 1.0))) <= tol


def _with_byte_order(dtype: np.dtype) -> str:
    """Return the dtype's name and its byte order, e.g. 'float32 (big-endian)'."""
    order = {"<": "little", ">": "big"}.get(dtype.byteorder, sys.byteorder)  # '=': native
    return f"{dtype.name} ({order}-endian)"


def _check_observation(
    obs: Mapping[str, np.ndarray], spec: PolicySpec | None
) -> dict[str, np.ndarray]:
    """Run every check of validate_observation in turn, raising the first that fails.

    This is the reference: `_plainly_valid` only spares a valid observation this walk.
    """
    limits = spec or _DEFAULT_LIMITS
    # Without a spec, history is optional, and count_rate beside it (one rate per history
    # entry: without a history it belongs to no model); with one, each is required exactly
    # when the spec has scan memory, or reads the counts (a model without refuses it as
    # unknown).
    if spec is not None:
        keys = spec.obs_keys
    else:
        keys = OBS_KEYS + ((HISTORY_KEY,) if HISTORY_KEY in obs else ())
        if HISTORY_KEY in obs and COUNT_KEY in obs:
            keys += (COUNT_KEY,)
    for key in keys:
        if key not in obs:
            raise ContractError(ErrorCode.MISSING_FIELD, "required observation is missing", key)
    extra = sorted(set(obs) - set(keys))
    if extra:
        why = "not an observation key"
        if extra[0] == COUNT_KEY:
            why = ("this model does not read the probe's counts (count_input false)"
                   if spec is not None else
                   "count_rate comes only beside history (one rate per history entry)")
        raise ContractError(ErrorCode.UNKNOWN_FIELD, why, extra[0])
    arrs = {k: np.asarray(obs[k]) for k in keys}
    for key, arr in arrs.items():
        if arr.dtype != OBS_DTYPES[key]:
            want, got = np.dtype(OBS_DTYPES[key]), arr.dtype
            if want.name == got.name:  # the same type in the other byte order
                want_text, got_text = _with_byte_order(want), _with_byte_order(got)
            else:
                want_text, got_text = want.name, got.name
            raise ContractError(
                ErrorCode.BAD_DTYPE, f"expected dtype {want_text}, got {got_text}", key)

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
    if HISTORY_KEY in arrs:
        hist = arrs[HISTORY_KEY]
        length = spec.history_length if spec is not None else (
            hist.shape[1] if hist.ndim == 3 and hist.shape[1] > 0 else 1)
        want[HISTORY_KEY] = (b, length, POSE_DIM)
        if COUNT_KEY in arrs:  # never without history (above): one rate per history entry
            want[COUNT_KEY] = (b, length)
    for key, arr in arrs.items():
        if arr.shape != want[key]:
            shown = list(want[key]) if batched else list(want[key][1:])
            got = list(arr.shape) if batched else list(arr.shape[1:])
            raise ContractError(ErrorCode.BAD_SHAPE, f"expected shape {shown}, got {got}", key)

    # The image is scanned twice (min, max): a NaN or Inf shows in one of them, so the
    # finiteness check needs no pass of its own.
    depth = arrs["depth"]
    lo, hi = (float(depth.min()), float(depth.max())) if depth.size else (0.0, 0.0)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ContractError(ErrorCode.NON_FINITE, "contains NaN or Inf", "depth")
    for key in ("pose", HISTORY_KEY, COUNT_KEY):
        if key in arrs and not np.isfinite(arrs[key]).all():
            raise ContractError(ErrorCode.NON_FINITE, "contains NaN or Inf", key)
    mask = arrs["mask"]
    if mask.size and mask.max() > 1:
        raise ContractError(
            ErrorCode.BAD_VALUE, f"values must be 0 or 1, found {int(mask.max())}", "mask"
        )
    if lo < 0:
        raise ContractError(
            ErrorCode.BAD_VALUE, f"must be >= 0 metres (0 = no return), found {lo:.4g}", "depth"
        )
    if hi > limits.max_depth_m:
        raise ContractError(
            ErrorCode.BAD_VALUE,
            f"{hi:.4g} m is beyond {limits.max_depth_m} m; depth must be in metres",
            "depth",
        )
    for key in ("pose", HISTORY_KEY):
        if key not in arrs:
            continue
        q = arrs[key][..., 3:].astype(np.float64)
        qn = np.sqrt(np.einsum("...i,...i->...", q, q)).ravel()
        worst = float(np.max(np.abs(qn - 1.0)))
        if worst > limits.quat_norm_tol:
            raise ContractError(
                ErrorCode.BAD_VALUE,
                f"quaternion norm must be 1 +/- {limits.quat_norm_tol}, found "
                f"{float(qn[np.argmax(np.abs(qn - 1.0))]):.4g}",
                key,
            )
    if COUNT_KEY in arrs:
        low = float(arrs[COUNT_KEY].min())
        if low < 0:
            raise ContractError(
                ErrorCode.BAD_VALUE, f"must be >= 0 counts/s (a count rate), found {low:.4g}",
                COUNT_KEY)
    return arrs


def example_observation(
    batch: int = 1, height: int = 128, width: int = 128, seed: int = 0, history_length: int = 0,
    counts: bool = False,
) -> dict[str, np.ndarray]:
    """Return a valid, batched observation of random content.

    Random RGB, depth about 10 cm, a disc mask, a unit pose, with `history_length` a history
    of small steps back from the pose, and with `counts` count rates at those entries. For
    examples and tests of code that moves observations around (wire, service, client).

    Args:
        batch: The batch size B.
        height: Image height [px].
        width: Image width [px].
        seed: Seed of the random generator.
        history_length: Number of history poses L (0: no history key).
        counts: Add count_rate [B, L]: random rates of 50 to 250 counts/s (needs a history).
    """
    if counts and not history_length:
        raise ValueError("counts: count_rate needs a history (history_length > 0)")
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width]
    disc = ((yy - height / 2) ** 2 + (xx - width / 2) ** 2) < (min(height, width) / 4) ** 2
    q = rng.normal(size=(batch, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    obs = {
        "rgb": rng.integers(0, 256, size=(batch, height, width, 3), dtype=np.uint8),
        "depth": (0.10 + 0.01 * rng.random((batch, height, width))).astype(np.float32),
        "mask": np.broadcast_to(disc, (batch, height, width)).astype(np.uint8),
        "pose": np.concatenate([rng.normal(0, 0.02, (batch, 3)) + [0, 0, 0.07], q], 1).astype(
            np.float32
        ),
    }
    if history_length:
        back = np.arange(history_length, 0, -1, dtype=np.float32)[None, :, None] * 0.002
        hist = np.repeat(obs["pose"][:, None], history_length, axis=1)
        hist[:, :, :1] -= back  # it came from the left, 2 mm per entry
        obs[HISTORY_KEY] = hist
    if counts:  # drawn last: the other keys are those of the same seed without counts
        obs[COUNT_KEY] = (50.0 + 200.0 * rng.random((batch, history_length))).astype(np.float32)
    return obs
