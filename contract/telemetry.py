"""Rollout telemetry: one message per closed-loop tick (safetensors) and one episode summary
(JSON), published by the harness and read by the metrics client, possibly on another machine.

Step message tensors (float64 unless noted): tick int64 [1]; time_s [1]; tip_pose_world [7];
tip_pose_cam [7]; pred_delta float32 [7] (the policy's dp, camera frame); expert_delta [7] (the
expert's dp from the current state); standoff_m [1] (along the probe axis, NaN: axis misses the
tissue); tilt_rad [1] (probe axis against the surface normal); hit_xy [2] (where the axis meets
the tissue, world x-y); flags uint8 [len(STEP_FLAGS)]; K [3, 3]; T_world_cam [4, 4]; optionally
rgb uint8 [H, W, 3] and mask uint8 [H, W] (for the video). Metadata: protocol, kind
"rollout_step", run, episode, policy.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import numpy as np
import safetensors.numpy

from contract.errors import ContractError, ErrorCode
from contract.wire import parse_header  # same bounded header checks

# Telemetry has its own version, independent of the inference protocol (contract.wire).
TELEMETRY_PROTOCOL = "1"

STEP_FLAGS = (
    "hold_ik",
    "hold_nan",
    "hold_error",
    "contact",
    "clamped_step",
    "clamped_standoff",
    "clamped_workspace",
)
# name -> (safetensors dtype, numpy dtype, shape; None: any size there)
STEP_SPEC = {
    "tick": ("I64", np.int64, (1,)),
    "time_s": ("F64", np.float64, (1,)),
    "tip_pose_world": ("F64", np.float64, (7,)),
    "tip_pose_cam": ("F64", np.float64, (7,)),
    "pred_delta": ("F32", np.float32, (7,)),
    "expert_delta": ("F64", np.float64, (7,)),
    "standoff_m": ("F64", np.float64, (1,)),
    "tilt_rad": ("F64", np.float64, (1,)),
    "hit_xy": ("F64", np.float64, (2,)),
    "flags": ("U8", np.uint8, (len(STEP_FLAGS),)),
    "K": ("F64", np.float64, (3, 3)),
    "T_world_cam": ("F64", np.float64, (4, 4)),
}
OPTIONAL_STEP_SPEC = {
    "rgb": ("U8", np.uint8, (None, None, 3)),
    "mask": ("U8", np.uint8, (None, None)),
}
STEP_KEYS = tuple(STEP_SPEC)
OPTIONAL_STEP_KEYS = tuple(OPTIONAL_STEP_SPEC)
MAX_TELEMETRY_BYTES = 8 * 1024 * 1024


def encode_step(tensors: Mapping[str, np.ndarray], run: str, episode: int, policy: str) -> bytes:
    """A step message; tensors must hold every STEP_KEYS entry (and may hold rgb, mask)."""
    missing = [k for k in STEP_KEYS if k not in tensors]
    if missing:
        raise ContractError(ErrorCode.MISSING_FIELD, "telemetry tensor is missing", missing[0])
    extra = set(tensors) - set(STEP_KEYS) - set(OPTIONAL_STEP_KEYS)
    if extra:
        raise ContractError(ErrorCode.UNKNOWN_FIELD, "not a telemetry tensor", sorted(extra)[0])
    spec = {**STEP_SPEC, **OPTIONAL_STEP_SPEC}
    arrays = {k: np.ascontiguousarray(v, dtype=spec[k][1]) for k, v in tensors.items()}
    for key, arr in arrays.items():
        _check_shape(key, arr.shape, spec[key][2])
    meta = {
        "protocol": TELEMETRY_PROTOCOL,
        "kind": "rollout_step",
        "run": run,
        "episode": str(int(episode)),
        "policy": policy,
    }
    return safetensors.numpy.save(arrays, metadata=meta)


def decode_step(data: Any) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(tensors, metadata) of a step message; raises ContractError on anything else."""

    try:
        raw, header, meta = parse_header(data, MAX_TELEMETRY_BYTES)
        if meta.get("protocol") != TELEMETRY_PROTOCOL:
            raise ContractError(ErrorCode.BAD_VERSION, "unsupported telemetry protocol", "protocol")
        if meta.get("kind") != "rollout_step":
            raise ContractError(ErrorCode.MALFORMED, "not a rollout step message", "kind")
        for key in STEP_KEYS:
            if key not in header:
                raise ContractError(ErrorCode.MISSING_FIELD, "telemetry tensor is missing", key)
        spec = {**STEP_SPEC, **OPTIONAL_STEP_SPEC}
        for key, entry in header.items():
            if key not in spec:
                raise ContractError(ErrorCode.UNKNOWN_FIELD, "not a telemetry tensor", key[:64])
            if entry.get("dtype") != spec[key][0]:
                raise ContractError(
                    ErrorCode.BAD_DTYPE, f"expected {spec[key][0]}, got {entry.get('dtype')!r}", key
                )
            _check_shape(key, tuple(entry["shape"]), spec[key][2])
        tensors = safetensors.numpy.load(raw)
        int(meta.get("episode", ""))
        return tensors, meta
    except ContractError:
        raise
    except Exception as e:
        raise ContractError(ErrorCode.MALFORMED, f"undecodable telemetry: {e}") from None


def _check_shape(key: str, shape: tuple, want: tuple) -> None:
    if len(shape) != len(want) or any(
        w is not None and s != w for s, w in zip(shape, want, strict=True)
    ):
        shown = ["*" if w is None else w for w in want]
        raise ContractError(ErrorCode.BAD_SHAPE, f"expected shape {shown}, got {list(shape)}", key)


def flags_dict(flags: np.ndarray) -> dict[str, bool]:
    return {name: bool(v) for name, v in zip(STEP_FLAGS, np.asarray(flags), strict=True)}


def encode_summary(summary: Mapping[str, Any]) -> bytes:
    """An episode summary: UTF-8 JSON with protocol and kind added."""
    body = {**summary, "protocol": TELEMETRY_PROTOCOL, "kind": "rollout_summary"}
    return json.dumps(body, allow_nan=True).encode("utf-8")


def decode_summary(data: Any) -> dict[str, Any]:
    try:
        body = json.loads(bytes(data).decode("utf-8"))
    except Exception as e:
        raise ContractError(ErrorCode.MALFORMED, f"summary is not JSON: {e}") from None
    if not isinstance(body, dict) or body.get("kind") != "rollout_summary":
        raise ContractError(ErrorCode.MALFORMED, "not a rollout summary", "kind")
    if body.get("protocol") != TELEMETRY_PROTOCOL:
        raise ContractError(ErrorCode.BAD_VERSION, "unsupported telemetry protocol", "protocol")
    for key in ("run", "episode", "policy"):
        if key not in body:
            raise ContractError(ErrorCode.MISSING_FIELD, "summary field is missing", key)
    return body
