"""Rollout telemetry: one message per closed-loop tick and one episode summary.

The step message is safetensors, the summary JSON; the harness publishes them and the metrics
client reads them, possibly on another machine.

Step message tensors (float64 unless noted): tick int64 [1]; time_s [1]; tip_pose_world [7];
tip_pose_cam [7]; pred_delta float32 [7] (the policy's dp, camera frame); expert_delta [7] (the
expert's dp from the current state); standoff_m [1] (along the probe axis, NaN: axis misses the
tissue); tilt_rad [1] (probe axis against the surface normal); hit_xy [2] (where the axis meets
the tissue, world x-y); flags uint8 [len(STEP_FLAGS)]; K [3, 3]; T_world_cam [4, 4]; optionally
rgb uint8 [H, W, 3] and mask uint8 [H, W] (for the video), (version 2) counts int64 [1],
the gamma probe's counts over this tick, and (version 3) depth float32 [H, W], the camera's
depth image in metres along the optical axis (0: no return; rgb's height x width when both
come). Metadata: protocol, kind "rollout_step", run, episode, policy. Version 2 also adds the
summary's optional `radiation` object (RADIATION_SCHEMA: the episode's sources and the probe
model the counts were drawn with).

A step message is written in the lowest version that holds its tensors (STEP_SINCE): without
depth it is version 2, byte for byte what a harness wrote before depth existed, so a metrics
client that reads only versions 1 and 2 still reads it; with depth it is version 3, which such
a client refuses by its version. Summaries are version 2. Version 1 and 2 messages (no counts
and radiation; no depth) are still read.

Both messages travel on an open network, so the decoders check a schema: every field the metrics
client reads, its type, shape and range (STEP_SPEC + STEP_RANGES, STEP_META, SUMMARY_SCHEMA).
A message that breaks it raises ContractError naming the field; nothing else escapes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np
import safetensors.numpy

from gammapilot.contract.errors import ContractError, ErrorCode
from gammapilot.contract.keys import check_chunk
from gammapilot.contract.wire import parse_header  # same bounded header checks

# Telemetry has its own version, independent of the inference protocol (contract.wire).
TELEMETRY_PROTOCOL = "2"  # summaries, and steps without depth
READ_PROTOCOLS = ("1", "2", "3")  # what the decoders accept; "1" has no counts and no radiation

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
    "counts": ("I64", np.int64, (1,)),  # version 2
    "depth": ("F32", np.float32, (None, None)),  # version 3
}
# The version that introduced each optional step tensor (the protocol a message holding it is
# written in, and the lowest in which a decoder accepts it).
STEP_SINCE = {"rgb": "1", "mask": "1", "counts": "2", "depth": "3"}
MAX_COUNTS = 10**9  # per tick
STEP_KEYS = tuple(STEP_SPEC)
OPTIONAL_STEP_KEYS = tuple(OPTIONAL_STEP_SPEC)
MAX_TELEMETRY_BYTES = 8 * 1024 * 1024
MAX_IMAGE_SIDE = 4096  # rgb / mask height and width [px]
MAX_EPISODE = 10**9  # episode index and tick
MAX_COORD_M = 1000.0  # any position or length [m]


@dataclasses.dataclass(frozen=True)
class Range:
    """Allowed values of a number or of every element of a tensor.

    Values lie within [lo, hi] where finite; nan: NaN allowed (a documented "none", e.g. the probe
    axis misses the tissue); inf: +-Inf allowed too (a broken prediction is recorded as it came).
    """

    lo: float = -math.inf
    hi: float = math.inf
    nan: bool = False
    inf: bool = False


# The value ranges of the step tensors (see the module docstring for their meaning).
STEP_RANGES = {
    "tick": Range(0, MAX_EPISODE),
    "time_s": Range(0, 1e7),
    "tip_pose_world": Range(-MAX_COORD_M, MAX_COORD_M),
    "tip_pose_cam": Range(-MAX_COORD_M, MAX_COORD_M),
    "pred_delta": Range(nan=True, inf=True),  # NaN/Inf predictions are held and recorded
    "expert_delta": Range(-MAX_COORD_M, MAX_COORD_M),
    "standoff_m": Range(-MAX_COORD_M, MAX_COORD_M, nan=True),  # NaN: the axis misses
    "tilt_rad": Range(0, math.pi, nan=True),
    "hit_xy": Range(-MAX_COORD_M, MAX_COORD_M, nan=True),
    "flags": Range(0, 1),
    "K": Range(-1e7, 1e7),
    "T_world_cam": Range(-MAX_COORD_M, MAX_COORD_M),
}
# Step metadata: run and policy are key-expression chunks, episode a decimal integer.
STEP_META = {"protocol": READ_PROTOCOLS, "kind": "rollout_step",
             "run": "chunk", "episode": "index", "policy": "chunk"}
_INDEX = re.compile(r"^[0-9]{1,10}$")


@dataclasses.dataclass(frozen=True)
class Field:
    """One summary field: its kind, its length limits and the range of its numbers.

    Kind "chunk" (a key-expression chunk), "text" (a string of at most `max_len` characters),
    "int", "number" (int or float, never bool), "numbers" (a list of them, at most max_len) or
    "points" (a list of `dim`-vectors, between min_len and max_len of them); numbers lie in
    `range`.
    """

    kind: str
    range: Range = Range()
    dim: int = 0
    min_len: int = 0
    max_len: int = 1024


_COORD = Range(-MAX_COORD_M, MAX_COORD_M)
_COORD_OR_NAN = Range(-MAX_COORD_M, MAX_COORD_M, nan=True)
_MAX_POINTS = 200_000
# Every field of a summary the metrics client reads (client/metrics.py `episode_metrics`, the
# collector and the report); a summary may carry more, which is passed through unchecked.
SUMMARY_SCHEMA = {
    "run": Field("chunk"),
    "episode": Field("int", Range(0, MAX_EPISODE)),
    "policy": Field("chunk"),
    "scene": Field("text", max_len=256),
    "ticks": Field("int", Range(0, MAX_EPISODE)),
    "end_reason": Field("text", max_len=1024),
    "polygon_xy": Field("points", _COORD, dim=2, min_len=3, max_len=_MAX_POINTS),
    "planned_hits_xy": Field("points", _COORD_OR_NAN, dim=2, max_len=_MAX_POINTS),
    "planned_tip_path_world": Field("points", _COORD_OR_NAN, dim=3, max_len=_MAX_POINTS),
    "expert_path_length_m": Field("number", Range(0, 1e6)),
    "standoff_target_m": Field("number", Range(1e-6, MAX_COORD_M)),
    "swath_spacing_m": Field("number", Range(1e-6, MAX_COORD_M)),
    "duration_s": Field("number", Range(0, 1e7)),
    "time_limit_s": Field("number", Range(0, 1e7)),
    "control_rate_hz": Field("number", Range(1e-3, 1e4)),
}
# Fields a summary may lack (the harness's older summaries do), checked where present:
# planned_raster_ticks, the expert plan's ticks before its refine passes (all of them when it
# has none; sim_harness/refine.py), which the report's pictures draw apart.
OPTIONAL_SUMMARY_SCHEMA = {
    "planned_raster_ticks": Field("int", Range(0, _MAX_POINTS)),
}


def encode_step(tensors: Mapping[str, np.ndarray], run: str, episode: int, policy: str) -> bytes:
    """Encode a step message from its tensors and metadata.

    `tensors` must hold every STEP_KEYS entry (and may hold rgb, mask, counts, depth); the
    message is written in the lowest version that holds them (TELEMETRY_PROTOCOL at least).
    """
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
    protocol = max([TELEMETRY_PROTOCOL] + [STEP_SINCE[k] for k in arrays if k in STEP_SINCE],
                   key=int)
    meta = {
        "protocol": protocol,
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
        if meta.get("protocol") not in READ_PROTOCOLS:
            raise ContractError(ErrorCode.BAD_VERSION, "unsupported telemetry protocol", "protocol")
        if meta.get("kind") != "rollout_step":
            raise ContractError(ErrorCode.MALFORMED, "not a rollout step message", "kind")
        for key in STEP_KEYS:
            if key not in header:
                raise ContractError(ErrorCode.MISSING_FIELD, "telemetry tensor is missing", key)
        version = int(meta["protocol"])
        spec = {**STEP_SPEC, **{k: v for k, v in OPTIONAL_STEP_SPEC.items()
                                if int(STEP_SINCE[k]) <= version}}
        for key, entry in header.items():
            if key not in spec:
                raise ContractError(ErrorCode.UNKNOWN_FIELD, "not a telemetry tensor", key[:64])
            if entry.get("dtype") != spec[key][0]:
                raise ContractError(
                    ErrorCode.BAD_DTYPE, f"expected {spec[key][0]}, got {entry.get('dtype')!r}", key
                )
            _check_shape(key, tuple(entry["shape"]), spec[key][2])
        _check_step_meta(meta)
        if ("rgb" in header) != ("mask" in header):
            raise ContractError(ErrorCode.MISSING_FIELD, "rgb and mask come together", "mask")
        if "rgb" in header:
            h, w = header["rgb"]["shape"][:2]
            if tuple(header["mask"]["shape"]) != (h, w):
                raise ContractError(ErrorCode.BAD_SHAPE, "mask must be rgb's height x width",
                                    "mask")
            if not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE):
                raise ContractError(ErrorCode.BAD_SHAPE, f"image of {h} x {w} px", "rgb")
        if "depth" in header:
            h, w = header["depth"]["shape"]
            if "rgb" in header and (h, w) != tuple(header["rgb"]["shape"][:2]):
                raise ContractError(ErrorCode.BAD_SHAPE, "depth must be rgb's height x width",
                                    "depth")
            if not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE):
                raise ContractError(ErrorCode.BAD_SHAPE, f"image of {h} x {w} px", "depth")
        tensors = safetensors.numpy.load(raw)
        for key, rng in STEP_RANGES.items():
            check_range(key, tensors[key], rng)
        if "counts" in tensors:
            check_range("counts", tensors["counts"], Range(0, MAX_COUNTS))
        if "depth" in tensors:  # metres along the optical axis, 0: no return
            check_range("depth", tensors["depth"], Range(0, MAX_COORD_M))
        return tensors, meta
    except ContractError:
        raise
    except Exception as e:
        raise ContractError(ErrorCode.MALFORMED, f"undecodable telemetry: {e}") from None


def _check_step_meta(meta: Mapping[str, Any]) -> None:
    for key, want in STEP_META.items():
        value = meta.get(key)
        if value is None:
            raise ContractError(ErrorCode.MISSING_FIELD, "step metadata is missing", key)
        if want == "chunk":
            _chunk(key, value)
        elif want == "index":
            if not (isinstance(value, str) and _INDEX.match(value)):
                raise ContractError(ErrorCode.BAD_VALUE, "must be a decimal episode index", key)
        elif isinstance(want, tuple):
            if value not in want:
                raise ContractError(ErrorCode.BAD_VERSION, f"must be one of {list(want)}", key)
        elif value != want:
            raise ContractError(ErrorCode.MALFORMED, f"must be {want!r}", key)


def _chunk(key: str, value: Any) -> None:
    try:
        check_chunk(value, key)
    except ValueError:
        raise ContractError(
            ErrorCode.BAD_VALUE, "must be 1-64 characters of letters, digits, '_', '.', '-'", key
        ) from None


def check_range(key: str, values: Any, rng: Range) -> None:
    """Raise ContractError unless every element of `values` lies in `rng`.

    The error is non_finite or bad_value and names `key`.
    """
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (OverflowError, TypeError, ValueError):
        raise ContractError(ErrorCode.BAD_VALUE, "numbers out of the float64 range", key) from None
    nan = np.isnan(arr)
    inf = np.isinf(arr)
    if (nan.any() and not rng.nan) or (inf.any() and not rng.inf):
        raise ContractError(ErrorCode.NON_FINITE, "holds NaN or Inf", key)
    finite = arr[~(nan | inf)]
    if finite.size and (finite.min() < rng.lo or finite.max() > rng.hi):
        bad = finite[(finite < rng.lo) | (finite > rng.hi)][0]
        raise ContractError(ErrorCode.BAD_VALUE, f"{bad!r} outside [{rng.lo}, {rng.hi}]", key)


def _check_shape(key: str, shape: tuple, want: tuple) -> None:
    if len(shape) != len(want) or any(
        w is not None and s != w for s, w in zip(shape, want, strict=True)
    ):
        shown = ["*" if w is None else w for w in want]
        raise ContractError(ErrorCode.BAD_SHAPE, f"expected shape {shown}, got {list(shape)}", key)


def flags_dict(flags: np.ndarray) -> dict[str, bool]:
    """Return the step flags as a dict {STEP_FLAGS name: bool}."""
    return {name: bool(v) for name, v in zip(STEP_FLAGS, np.asarray(flags), strict=True)}


def encode_summary(summary: Mapping[str, Any]) -> bytes:
    """Encode an episode summary: UTF-8 JSON with protocol and kind added."""
    body = {**summary, "protocol": TELEMETRY_PROTOCOL, "kind": "rollout_summary"}
    return json.dumps(body, allow_nan=True).encode("utf-8")


def decode_summary(data: Any) -> dict[str, Any]:
    """Decode an episode summary's JSON object, checked against SUMMARY_SCHEMA.

    Raises ContractError on anything else (never another exception).
    """
    try:
        raw = bytes(data)
    except Exception:
        raise ContractError(ErrorCode.MALFORMED, "summary is not bytes") from None
    if len(raw) > MAX_TELEMETRY_BYTES:
        raise ContractError(ErrorCode.TOO_LARGE, f"summary of {len(raw)} bytes")
    try:
        body = json.loads(raw.decode("utf-8"))
    except Exception as e:  # also RecursionError on absurd nesting
        raise ContractError(ErrorCode.MALFORMED, f"summary is not JSON: {str(e)[:200]}") from None
    if not isinstance(body, dict) or body.get("kind") != "rollout_summary":
        raise ContractError(ErrorCode.MALFORMED, "not a rollout summary", "kind")
    if body.get("protocol") not in READ_PROTOCOLS:
        raise ContractError(ErrorCode.BAD_VERSION, "unsupported telemetry protocol", "protocol")
    for key, field in SUMMARY_SCHEMA.items():
        if key not in body:
            raise ContractError(ErrorCode.MISSING_FIELD, "summary field is missing", key)
        check_summary_field(key, body[key], field)
    for key, field in OPTIONAL_SUMMARY_SCHEMA.items():
        if key in body:
            check_summary_field(key, body[key], field)
    if "radiation" in body:
        if body["protocol"] == "1":
            raise ContractError(ErrorCode.UNKNOWN_FIELD, "not in telemetry version 1",
                                "radiation")
        check_radiation(body["radiation"])
    return body


# The summary's optional `radiation` object (version 2): the episode's sources (positions of
# the nodes and the injection site, world frame, m; the surface point above each and its
# outward normal; depth; activity MBq; kind) and the probe model (client.gamma.ProbeModel's
# fields) the counts were drawn with; counts: whether they were simulated.
MAX_SOURCES = 64
SOURCE_KINDS = ("node", "injection")
_SOURCES_SCHEMA = {
    "position_world": Field("points", _COORD, dim=3, max_len=MAX_SOURCES),
    "surface_world": Field("points", _COORD, dim=3, max_len=MAX_SOURCES),
    "normal_world": Field("points", Range(-1.0001, 1.0001), dim=3, max_len=MAX_SOURCES),
    "depth_m": Field("numbers", Range(0, MAX_COORD_M), max_len=MAX_SOURCES),
    "activity_mbq": Field("numbers", Range(0, 1e6), max_len=MAX_SOURCES),
    "background_cps": Field("number", Range(0, 1e9)),
}
_PROBE_SCHEMA = {
    "sensitivity_cps_per_mbq": Field("number", Range(1e-9, 1e12)),
    "reference_distance_m": Field("number", Range(1e-6, MAX_COORD_M)),
    "fwhm_deg": Field("number", Range(1e-3, 360.0)),
    "shield_transmission": Field("number", Range(0, 1)),
    "mu_per_m": Field("number", Range(0, 1e4)),
    "min_distance_m": Field("number", Range(1e-9, MAX_COORD_M)),
}


def check_radiation(value: Any) -> None:
    """Raise ContractError (naming `radiation.<field>`) unless `value` is a radiation object.

    A radiation object follows the schema above, its per-source lists all of one length.
    """
    if not isinstance(value, dict):
        raise ContractError(ErrorCode.BAD_DTYPE, "must be an object", "radiation")
    for part, schema in (("sources", _SOURCES_SCHEMA), ("probe", _PROBE_SCHEMA)):
        obj = value.get(part)
        if not isinstance(obj, dict):
            raise ContractError(ErrorCode.MISSING_FIELD, "must be an object",
                                f"radiation.{part}")
        for key, field in schema.items():
            name = f"radiation.{part}.{key}"
            if key not in obj:
                raise ContractError(ErrorCode.MISSING_FIELD, "summary field is missing", name)
            check_summary_field(name, obj[key], field)
    src = value["sources"]
    kinds = src.get("kind")
    if not isinstance(kinds, list) or any(k not in SOURCE_KINDS for k in kinds):
        raise ContractError(ErrorCode.BAD_VALUE, f"must be a list of {list(SOURCE_KINDS)}",
                            "radiation.sources.kind")
    for key in ("position_world", "surface_world", "normal_world", "depth_m", "activity_mbq"):
        if len(src[key]) != len(kinds):
            raise ContractError(ErrorCode.BAD_SHAPE, "one entry per source",
                                f"radiation.sources.{key}")
    if not isinstance(value.get("counts"), bool):
        raise ContractError(ErrorCode.BAD_DTYPE, "must be true or false", "radiation.counts")


def check_summary_field(key: str, value: Any, field: Field) -> None:
    """Raise ContractError naming `key` unless `value` fits `field`."""
    if field.kind == "chunk":
        _chunk(key, value)
    elif field.kind == "text":
        if not isinstance(value, str) or len(value) > field.max_len:
            raise ContractError(ErrorCode.BAD_VALUE, f"must be text of <= {field.max_len}", key)
    elif field.kind in ("int", "number"):
        types = (int,) if field.kind == "int" else (int, float)
        if isinstance(value, bool) or not isinstance(value, types):
            raise ContractError(ErrorCode.BAD_DTYPE, f"must be an {field.kind}", key)
        check_range(key, [value], field.range)
    elif field.kind == "numbers":
        if not isinstance(value, list) or len(value) > field.max_len or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) for v in value
        ):
            raise ContractError(ErrorCode.BAD_SHAPE, f"must be a list of <= {field.max_len} "
                                "numbers", key)
        if value:
            check_range(key, value, field.range)
    elif field.kind == "points":
        if not isinstance(value, list) or not field.min_len <= len(value) <= field.max_len:
            raise ContractError(
                ErrorCode.BAD_SHAPE, f"must be a list of {field.min_len}-{field.max_len} points",
                key,
            )
        for p in value:
            if not isinstance(p, list) or len(p) != field.dim or any(
                isinstance(v, bool) or not isinstance(v, (int, float)) for v in p
            ):
                raise ContractError(
                    ErrorCode.BAD_SHAPE, f"every point must be {field.dim} numbers", key
                )
        if value:
            check_range(key, value, field.range)
    else:  # pragma: no cover - a schema error of ours
        raise AssertionError(f"unknown field kind {field.kind!r}")
