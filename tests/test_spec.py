"""The observation validator names the field and the problem for every kind of bad input."""

import numpy as np
import pytest

from contract.errors import ContractError, ErrorCode
from contract.spec import PolicySpec, example_observation, validate_observation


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
