"""Rollout telemetry messages: round trip, and broken messages rejected with ContractError."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gammapilot.contract.errors import ContractError, ErrorCode
from gammapilot.contract.telemetry import (
    STEP_FLAGS,
    SUMMARY_SCHEMA,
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


def summary(**kw):
    """A summary holding every SUMMARY_SCHEMA field."""
    return {
        "run": "r", "episode": 1, "policy": "service", "scene": "s", "ticks": 3,
        "end_reason": "done", "polygon_xy": [[0, 0], [0.04, 0], [0.04, 0.04], [0, 0]],
        "planned_hits_xy": [[0.0, 0.02], [float("nan"), float("nan")]],
        "planned_tip_path_world": [[0.0, 0.02, 0.03]], "expert_path_length_m": 0.04,
        "standoff_target_m": 0.03, "swath_spacing_m": 0.02, "duration_s": 0.3,
        "time_limit_s": 8.0, "control_rate_hz": 10.0, **kw,
    }


def test_summary_round_trip_and_checks():
    body = decode_summary(encode_summary(summary()))
    assert body["episode"] == 1 and body["kind"] == "rollout_summary"
    assert set(SUMMARY_SCHEMA) <= set(body)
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


@pytest.mark.parametrize(
    ("field", "value", "code"),
    [
        ("episode", "x", ErrorCode.BAD_DTYPE),  # the message that used to kill the report
        ("episode", True, ErrorCode.BAD_DTYPE),
        ("episode", -1, ErrorCode.BAD_VALUE),
        ("ticks", 1.5, ErrorCode.BAD_DTYPE),
        ("run", "a/b", ErrorCode.BAD_VALUE),
        ("policy", 3, ErrorCode.BAD_VALUE),
        ("scene", None, ErrorCode.BAD_VALUE),
        ("polygon_xy", [[0, 0], [1, 1]], ErrorCode.BAD_SHAPE),
        ("polygon_xy", [[0, 0], [1, "1"], [1, 0]], ErrorCode.BAD_SHAPE),
        ("polygon_xy", [[0, 0], [1, float("nan")], [1, 0]], ErrorCode.NON_FINITE),
        ("planned_hits_xy", [[0, 10**400]], ErrorCode.BAD_VALUE),
        ("planned_tip_path_world", [[0, 0]], ErrorCode.BAD_SHAPE),
        ("swath_spacing_m", 0.0, ErrorCode.BAD_VALUE),
        ("standoff_target_m", float("inf"), ErrorCode.NON_FINITE),
        ("control_rate_hz", "10", ErrorCode.BAD_DTYPE),
        ("duration_s", -0.1, ErrorCode.BAD_VALUE),
        ("planned_raster_ticks", 2.5, ErrorCode.BAD_DTYPE),  # optional, checked where present
        ("planned_raster_ticks", -1, ErrorCode.BAD_VALUE),
    ],
)
def test_summary_fields_of_the_wrong_type_or_range_are_refused(field, value, code):
    with pytest.raises(ContractError) as info:
        decode_summary(encode_summary(summary(**{field: value})))
    assert (info.value.code, info.value.field) == (code, field)


def test_the_optional_summary_fields_may_be_left_out():
    from gammapilot.contract.telemetry import OPTIONAL_SUMMARY_SCHEMA

    body = summary()
    assert not set(OPTIONAL_SUMMARY_SCHEMA) & set(body)
    assert decode_summary(encode_summary(body))["run"] == body["run"]
    assert decode_summary(encode_summary({**body, "planned_raster_ticks": 3}))[
        "planned_raster_ticks"] == 3


@pytest.mark.parametrize("field", sorted(SUMMARY_SCHEMA))
def test_every_schema_field_of_a_summary_is_required(field):
    body = summary()
    del body[field]
    with pytest.raises(ContractError) as info:
        decode_summary(encode_summary(body))
    assert (info.value.code, info.value.field) == (ErrorCode.MISSING_FIELD, field)


def _raw_step(tensors, **meta):
    import safetensors.numpy

    base = {"protocol": "1", "kind": "rollout_step", "run": "r", "episode": "0", "policy": "x"}
    return safetensors.numpy.save(tensors, metadata={**base, **meta})


@pytest.mark.parametrize(
    ("key", "value", "code"),
    [
        ("tick", np.array([-1], np.int64), ErrorCode.BAD_VALUE),
        ("flags", np.array([0, 0, 2, 0, 0, 0, 0], np.uint8), ErrorCode.BAD_VALUE),
        ("tip_pose_world", np.array([np.nan, 0, 0, 1, 0, 0, 0]), ErrorCode.NON_FINITE),
        ("tilt_rad", np.array([4.0]), ErrorCode.BAD_VALUE),
        ("hit_xy", np.array([np.inf, 0]), ErrorCode.NON_FINITE),
        ("K", np.full((3, 3), 1e30), ErrorCode.BAD_VALUE),
    ],
)
def test_step_values_out_of_range_are_refused(key, value, code):
    with pytest.raises(ContractError) as info:
        decode_step(_raw_step({**step(), key: value}))
    assert (info.value.code, info.value.field) == (code, key)


def test_documented_nan_values_pass_and_step_metadata_is_checked():
    nan = {**step(), "standoff_m": np.array([np.nan]), "hit_xy": np.full(2, np.nan),
           "pred_delta": np.full(7, np.nan, np.float32)}
    tensors, _ = decode_step(_raw_step(nan))
    assert np.isnan(tensors["standoff_m"][0])
    for meta, field in (({"episode": "x"}, "episode"), ({"episode": "-1"}, "episode"),
                        ({"run": "a/b"}, "run"), ({"policy": ""}, "policy")):
        with pytest.raises(ContractError) as info:
            decode_step(_raw_step(step(), **meta))
        assert info.value.field == field
    with pytest.raises(ContractError) as info:
        decode_step(_raw_step({**step(), "rgb": np.zeros((4, 4, 3), np.uint8)}))
    assert info.value.field == "mask"
    with pytest.raises(ContractError) as info:
        decode_step(_raw_step({**step(), "rgb": np.zeros((4, 4, 3), np.uint8),
                               "mask": np.zeros((4, 5), np.uint8)}))
    assert info.value.code == ErrorCode.BAD_SHAPE


def radiation(**sources):
    """A version-2 summary's radiation object: one node and the injection site."""
    from gammapilot.client.gamma import ProbeModel

    src = {"position_world": [[0, 0, -0.01], [0.05, 0, -0.02]],
           "surface_world": [[0, 0, 0], [0.05, 0, 0]], "normal_world": [[0, 0, 1], [0, 0, 1]],
           "depth_m": [0.01, 0.02], "activity_mbq": [1.5, 140.0], "kind": ["node", "injection"],
           "background_mbq_per_m3": 50.0, "background_cps": 0.9, **sources}
    return {"sources": src, "probe": ProbeModel().to_dict(), "counts": True}


def test_version_2_carries_counts_and_radiation_and_version_1_is_still_read():
    tensors, meta = decode_step(encode_step({**step(), "counts": np.array([17])}, "r", 0, "x"))
    assert meta["protocol"] == "2" and tensors["counts"].dtype == np.int64
    assert int(tensors["counts"][0]) == 17
    body = decode_summary(encode_summary(summary(radiation=radiation())))
    assert body["radiation"]["sources"]["kind"] == ["node", "injection"]
    old = decode_step(_raw_step(step()))  # protocol "1", no counts
    assert old[1]["protocol"] == "1" and "counts" not in old[0]
    with pytest.raises(ContractError) as info:
        decode_step(_raw_step({**step(), "counts": np.array([3], np.int64)}))
    assert info.value.code == ErrorCode.UNKNOWN_FIELD and info.value.field == "counts"
    with pytest.raises(ContractError) as info:
        decode_step(_raw_step({**step(), "counts": np.array([-1], np.int64)}, protocol="2"))
    assert info.value.field == "counts"


def test_version_3_carries_depth_and_a_step_without_it_is_still_version_2():
    depth = np.linspace(0.0, 0.2, 12, dtype=np.float32).reshape(3, 4)
    images = {"rgb": np.zeros((3, 4, 3), np.uint8), "mask": np.ones((3, 4), np.uint8)}
    tensors, meta = decode_step(encode_step({**step(), **images, "depth": depth}, "r", 0, "x"))
    assert meta["protocol"] == "3" and tensors["depth"].dtype == np.float32
    np.testing.assert_array_equal(tensors["depth"], depth)
    # depth alone (no rgb and mask) is a version-3 message too
    assert decode_step(encode_step({**step(), "depth": depth}, "r", 0, "x"))[1]["protocol"] == "3"
    # without depth nothing changes: version 2, what a harness wrote before depth existed
    tensors, meta = decode_step(encode_step({**step(), **images, "counts": np.array([4])},
                                            "r", 0, "x"))
    assert meta == {"protocol": "2", "kind": "rollout_step", "run": "r", "episode": "0",
                    "policy": "x"}
    assert set(tensors) == set(step()) | {"rgb", "mask", "counts"}


@pytest.mark.parametrize(
    ("tensors", "protocol", "code"),
    [
        ({"depth": np.zeros((3, 4), np.float32)}, "2", ErrorCode.UNKNOWN_FIELD),  # not in v2
        ({"depth": np.zeros((3, 4), np.float64)}, "3", ErrorCode.BAD_DTYPE),
        ({"depth": np.zeros((3, 4, 1), np.float32)}, "3", ErrorCode.BAD_SHAPE),
        ({"depth": np.full((3, 4), -0.1, np.float32)}, "3", ErrorCode.BAD_VALUE),
        ({"depth": np.full((3, 4), np.nan, np.float32)}, "3", ErrorCode.NON_FINITE),
        ({"depth": np.zeros((3, 5), np.float32), "rgb": np.zeros((3, 4, 3), np.uint8),
          "mask": np.zeros((3, 4), np.uint8)}, "3", ErrorCode.BAD_SHAPE),
        ({"depth": np.zeros((0, 4), np.float32)}, "3", ErrorCode.BAD_SHAPE),
    ],
)
def test_a_broken_depth_image_is_refused_by_name(tensors, protocol, code):
    with pytest.raises(ContractError) as info:
        decode_step(_raw_step({**step(), **tensors}, protocol=protocol))
    assert (info.value.code, info.value.field) == (code, "depth")


def test_a_version_3_summary_is_read():
    body = decode_summary(encode_summary(summary(radiation=radiation())).replace(
        b'"protocol": "2"', b'"protocol": "3"'))
    assert body["protocol"] == "3" and body["radiation"]["counts"] is True


@pytest.mark.parametrize(
    ("rad", "field"),
    [
        ("not an object", "radiation"),
        ({"probe": {}, "counts": True}, "radiation.sources"),
        (radiation(kind=["node", "tumour"]), "radiation.sources.kind"),
        (radiation(depth_m=[0.01]), "radiation.sources.depth_m"),
        (radiation(activity_mbq=[1.0, float("nan")]), "radiation.sources.activity_mbq"),
        ({**radiation(), "counts": 1}, "radiation.counts"),
        ({**radiation(), "probe": {"fwhm_deg": 40.0}}, "radiation.probe.sensitivity_cps_per_mbq"),
    ],
)
def test_a_broken_radiation_object_is_refused_by_name(rad, field):
    with pytest.raises(ContractError) as info:
        decode_summary(encode_summary(summary(radiation=rad)))
    assert info.value.field == field
