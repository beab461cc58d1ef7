"""The observation validator names the field and the problem for every kind of bad input."""

import json

import numpy as np
import pytest

from gammapilot.contract.errors import ContractError, ErrorCode
from gammapilot.contract.spec import (
    PolicySpec,
    example_observation,
    history_indices,
    validate_observation,
)


def good(batch=2, h=16, w=20):
    return example_observation(batch, h, w, seed=1)


def single(h=16, w=20):
    return {k: v[0] for k, v in good(1, h, w).items()}


def expect(obs, code, field, spec=None, match=None):
    with pytest.raises(ContractError) as info:
        validate_observation(obs, spec)
    assert info.value.code == code
    assert info.value.field == field
    if match:
        assert match in str(info.value)
    return info.value


def test_batched_and_single_observations_pass_and_come_back_batched():
    out = validate_observation(good(3))
    assert out["rgb"].shape == (3, 16, 20, 3) and out["pose"].shape == (3, 7)
    out1 = validate_observation(single())
    assert out1["depth"].shape == (1, 16, 20)


def test_spec_image_size_is_enforced():
    spec = PolicySpec(height=16, width=16)
    err = expect(good(), ErrorCode.BAD_SHAPE, "rgb", spec)
    assert "[2, 16, 16, 3]" in err.message and "[2, 16, 20, 3]" in err.message


@pytest.mark.parametrize("key", ["rgb", "depth", "mask", "pose"])
def test_missing_key(key):
    obs = good()
    del obs[key]
    expect(obs, ErrorCode.MISSING_FIELD, key)


def test_unknown_key():
    expect({**good(), "extra": np.zeros(3)}, ErrorCode.UNKNOWN_FIELD, "extra")


@pytest.mark.parametrize(
    ("key", "dtype"),
    [("rgb", np.float32), ("depth", np.float64), ("mask", np.bool_), ("pose", np.float64)],
)
def test_wrong_dtype(key, dtype):
    obs = good()
    obs[key] = obs[key].astype(dtype)
    expect(obs, ErrorCode.BAD_DTYPE, key, match=np.dtype(dtype).name)


def test_a_float32_of_the_other_byte_order_is_named_by_it():
    obs = good()
    obs["depth"] = obs["depth"].astype(">f4")
    expect(obs, ErrorCode.BAD_DTYPE, "depth",
           match="expected dtype float32 (little-endian), got float32 (big-endian)")


def test_inconsistent_shapes():
    obs = good()
    obs["mask"] = obs["mask"][:, :8]
    expect(obs, ErrorCode.BAD_SHAPE, "mask")
    obs = good()
    obs["rgb"] = obs["rgb"][..., :2]
    expect(obs, ErrorCode.BAD_SHAPE, "rgb")
    obs = good()
    obs["pose"] = obs["pose"][:, :6]
    expect(obs, ErrorCode.BAD_SHAPE, "pose")


@pytest.mark.parametrize("key", ["depth", "pose"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite(key, bad):
    obs = good()
    obs[key].flat[3] = bad
    expect(obs, ErrorCode.NON_FINITE, key)


def test_mask_outside_zero_one():
    obs = good()
    obs["mask"][0, 0, 0] = 255
    expect(obs, ErrorCode.BAD_VALUE, "mask", match="255")


def test_negative_depth_and_depth_in_millimetres():
    obs = good()
    obs["depth"][0, 1, 1] = -0.01
    expect(obs, ErrorCode.BAD_VALUE, "depth", match=">= 0")
    obs = good()
    obs["depth"] *= 1000.0
    expect(obs, ErrorCode.BAD_VALUE, "depth", match="metres")


def test_zero_depth_means_no_return_and_is_allowed():
    obs = good()
    obs["depth"][:, :4] = 0.0
    validate_observation(obs)


def test_quaternion_norm_far_from_one():
    obs = good()
    obs["pose"][1, 3:] *= 1.5
    expect(obs, ErrorCode.BAD_VALUE, "pose", match="norm")


def test_empty_batch():
    obs = {k: v[:0] for k, v in good().items()}
    expect(obs, ErrorCode.BAD_SHAPE, "pose", match="empty")


def test_spec_json_round_trip_and_description():
    spec = PolicySpec(height=64, width=96, action_horizon=5)
    d = spec.to_dict()
    assert d["observation"]["rgb"] == {"dtype": "uint8", "shape": ["B", 64, 96, 3]}
    assert d["pose_layout"] == ["x", "y", "z", "qw", "qx", "qy", "qz"]
    assert PolicySpec.from_dict(d) == spec


def test_spec_rejects_nonsense():
    with pytest.raises(ValueError, match="height"):
        PolicySpec(height=0)
    with pytest.raises(ValueError, match="action_horizon"):
        PolicySpec(action_horizon=1.5)


# --- scan memory ------------------------------------------------------------------------------

MEMORY = PolicySpec(height=16, width=20, history_length=4, history_stride=5, stop_output=True)


def hgood(batch=2, length=4):
    return example_observation(batch, 16, 20, seed=1, history_length=length)


def test_history_is_required_exactly_when_the_spec_has_memory():
    out = validate_observation(hgood(), MEMORY)
    assert out["history"].shape == (2, 4, 7)
    expect(good(), ErrorCode.MISSING_FIELD, "history", MEMORY)
    expect(hgood(), ErrorCode.UNKNOWN_FIELD, "history", PolicySpec(16, 20))
    assert "history" not in validate_observation(good())  # without a spec: optional
    assert validate_observation(hgood(length=3))["history"].shape == (2, 3, 7)


def test_history_shape_dtype_and_values():
    expect(hgood(length=3), ErrorCode.BAD_SHAPE, "history", MEMORY, match="[2, 4, 7]")
    obs = hgood()
    obs["history"] = obs["history"].astype(np.float64)
    expect(obs, ErrorCode.BAD_DTYPE, "history", MEMORY)
    obs = hgood()
    obs["history"][0, 1, 2] = np.inf
    expect(obs, ErrorCode.NON_FINITE, "history", MEMORY)
    obs = hgood()
    obs["history"][1, 3, 3:] = 0.0
    expect(obs, ErrorCode.BAD_VALUE, "history", MEMORY, match="norm")
    one = {k: v[0] for k, v in hgood(1).items()}
    assert validate_observation(one, MEMORY)["history"].shape == (1, 4, 7)


def test_history_indices_worked_example():
    """The docs/wire.md example: L = 4, stride 5."""
    np.testing.assert_array_equal(history_indices(0, 4, 5), [0, 0, 0, 0])
    np.testing.assert_array_equal(history_indices(7, 4, 5), [0, 0, 0, 2])
    np.testing.assert_array_equal(history_indices(30, 4, 5), [10, 15, 20, 25])
    np.testing.assert_array_equal(history_indices(np.array([0, 30]), 4, 5)[1], [10, 15, 20, 25])


def test_memory_spec_keys_and_json_round_trip():
    K = ((50.0, 0.0, 10.0), (0.0, 50.0, 8.0), (0.0, 0.0, 1.0))
    spec = PolicySpec(history_length=4, history_stride=5, stop_output=True, camera_K=K,
                      standoff_m=0.03)
    assert spec.obs_keys == ("rgb", "depth", "mask", "pose", "history")
    assert spec.action_keys == ("delta", "std", "done")
    d = spec.to_dict()
    assert d["action"]["done"] == {"dtype": "float32", "shape": ["B"]}
    assert d["camera_K"][0] == [50.0, 0.0, 10.0]
    assert PolicySpec.from_dict(json.loads(spec.to_json())) == spec
    assert PolicySpec().obs_keys == ("rgb", "depth", "mask", "pose")


def _variants(spec):
    """Observations on and just past every limit, single and batched, with and without
    history: what the fast path (`_plainly_valid`) must accept or leave to the full check."""
    h, w = (spec.height, spec.width) if spec is not None else (16, 20)
    length = spec.history_length if spec is not None else 3
    for batch in (1, 3):
        base = example_observation(batch, h, w, seed=batch, history_length=length)
        yield base
        yield {k: v[0] for k, v in base.items()} if batch == 1 else base
        for key, change in [
            ("depth", lambda a: a.__setitem__((0, 0, 0), 5.0)),  # on the limit: valid
            ("depth", lambda a: a.__setitem__((0, 0, 0), np.nextafter(np.float32(5), 6))),
            ("depth", lambda a: a.__setitem__((0, 1, 1), -0.0)),
            ("depth", lambda a: a.__setitem__((0, 1, 1), np.nan)),
            ("depth", lambda a: a.__setitem__((0, 1, 1), np.inf)),
            ("mask", lambda a: a.__setitem__((0, 2, 2), 2)),
            ("pose", lambda a: a.__setitem__((0, 0), np.nan)),
            ("pose", lambda a: a.__setitem__((0, 1), np.inf)),
            ("pose", lambda a: a.__setitem__((0, 3), a[0, 3] * 1.06)),
            ("pose", lambda a: a.__setitem__((0, slice(3, 7)), [1.05, 0, 0, 0])),  # the limit
            ("pose", lambda a: a.__setitem__((0, slice(3, 7)), [0.95, 0, 0, 0])),
            ("history", lambda a: a.__setitem__((0, 0, 2), np.nan)),
            ("history", lambda a: a.__setitem__((0, 0, slice(3, 7)), [2.0, 0, 0, 0])),
        ]:
            obs = {k: v.copy() for k, v in base.items()}
            if key in obs:
                change(obs[key])
                yield obs
                yield {k: v[0] for k, v in obs.items()} if batch == 1 else obs
        yield {**base, "depth": base["depth"].astype(">f4")}  # big-endian: not the dtype
        yield {**base, "rgb": np.asfortranarray(base["rgb"])}  # not contiguous: valid
        yield {**base, "pose": base["pose"].tolist()}  # not an array: valid
        yield {**base, "extra": base["pose"]}
        yield {k: v for k, v in base.items() if k != "mask"}
        yield {**base, "mask": base["mask"][..., :-1]}


@pytest.mark.parametrize("spec", [None, PolicySpec(height=16, width=20),
                                  PolicySpec(height=16, width=20, max_depth_m=0.11),
                                  PolicySpec(height=8, width=8, history_length=4)])
def test_the_fast_path_accepts_only_what_the_full_check_accepts_and_returns_the_same(spec):
    from gammapilot.contract.spec import _check_observation, _plainly_valid

    taken = 0
    for obs in _variants(spec):
        fast = _plainly_valid(obs, spec)
        taken += fast is not None
        try:
            full = _check_observation(obs, spec)
        except ContractError:
            assert fast is None
            continue
        if fast is not None:
            assert list(fast) == list(full)
            for k in full:
                assert fast[k].dtype == full[k].dtype and np.array_equal(fast[k], full[k])
    assert taken >= 6  # the plain observations did take it


def test_a_new_spec_brings_its_own_shapes_to_the_fast_path():
    small, large = PolicySpec(height=16, width=20), PolicySpec(height=32, width=20)
    validate_observation(single(16, 20), small)
    expect(single(16, 20), ErrorCode.BAD_SHAPE, "rgb", large, match="[32, 20, 3]")
    validate_observation(single(32, 20), large)
    expect(single(32, 20), ErrorCode.BAD_SHAPE, "rgb", small, match="[16, 20, 3]")
