"""Rollout telemetry messages: round trip, and broken messages rejected with ContractError."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from contract.errors import ContractError, ErrorCode
from contract.telemetry import (
    STEP_FLAGS,
    decode_step,
    decode_summary,
    encode_step,
    encode_summary,
    flags_dict,
)


def step(tick=3):
    return {
        "tick": np.array([tick], np.int64),
        "time_s": np.array([0.3]),
        "tip_pose_world": np.array([0, 0, 0.03, 1, 0, 0, 0.0]),
        "tip_pose_cam": np.array([0, 0, 0.08, 1, 0, 0, 0.0]),
        "pred_delta": np.full(7, 0.001, np.float32),
        "expert_delta": np.zeros(7),
        "standoff_m": np.array([0.03]),
        "tilt_rad": np.array([0.01]),
        "hit_xy": np.array([0.01, -0.02]),
        "flags": np.array([0, 0, 0, 1, 0, 0, 0], np.uint8),
        "K": np.eye(3),
        "T_world_cam": np.eye(4),
    }


def test_step_round_trip_with_and_without_images():
    tensors, meta = decode_step(encode_step(step(), "run-1", 2, "expert"))
    assert meta["run"] == "run-1" and meta["episode"] == "2" and meta["policy"] == "expert"
    np.testing.assert_array_equal(tensors["hit_xy"], [0.01, -0.02])
    assert flags_dict(tensors["flags"]) == {f: f == "contact" for f in STEP_FLAGS}
    img = {**step(), "rgb": np.zeros((4, 4, 3), np.uint8), "mask": np.ones((4, 4), np.uint8)}
    tensors, _ = decode_step(encode_step(img, "r", 0, "zero"))
    assert tensors["rgb"].shape == (4, 4, 3)


def test_step_missing_or_unknown_tensor_is_refused():
    s = step()
    del s["standoff_m"]
    with pytest.raises(ContractError) as info:
        encode_step(s, "r", 0, "zero")
    assert info.value.field == "standoff_m"
    with pytest.raises(ContractError):
        encode_step({**step(), "weights": np.zeros(2)}, "r", 0, "zero")


def test_summary_round_trip_and_checks():
    body = decode_summary(encode_summary({"run": "r", "episode": 1, "policy": "service"}))
    assert body["episode"] == 1 and body["kind"] == "rollout_summary"
    with pytest.raises(ContractError) as info:
        decode_summary(b'{"kind": "rollout_summary", "protocol": "1", "run": "r"}')
    assert info.value.code == ErrorCode.MISSING_FIELD
    with pytest.raises(ContractError):
        decode_summary(b"\xff not json")


@given(st.binary(max_size=512))
@settings(max_examples=200, deadline=None)
def test_random_bytes_never_escape_as_other_exceptions(data):
    with pytest.raises(ContractError):
        decode_step(data)
    with pytest.raises(ContractError):
        decode_summary(data)


@pytest.mark.parametrize(
    ("key", "value", "code"),
    [
        ("tick", np.array(3, np.int64), ErrorCode.BAD_SHAPE),
        ("hit_xy", np.zeros(3), ErrorCode.BAD_SHAPE),
        ("flags", np.zeros(2, np.uint8), ErrorCode.BAD_SHAPE),
        ("pred_delta", np.zeros(7, np.float64), ErrorCode.BAD_DTYPE),
    ],
)
def test_well_formed_messages_with_wrong_shapes_or_dtypes_are_rejected(key, value, code):
    import safetensors.numpy

    tensors = {**step(), key: value}
    meta = {"protocol": "1", "kind": "rollout_step", "run": "r", "episode": "0", "policy": "x"}
    with pytest.raises(ContractError) as info:
        decode_step(safetensors.numpy.save(tensors, metadata=meta))
    assert info.value.code == code and info.value.field == key
