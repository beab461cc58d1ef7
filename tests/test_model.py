"""service.model: the ONNX policy is loaded once and its interface checked against the spec."""

from __future__ import annotations

import numpy as np
import pytest

from contract.spec import PolicySpec
from service.model import ModelLoadError, PolicyModel
from tests.onnx_fixtures import MODEL_VERSION, reference_outputs, write_policy_model
from tests.service_fixtures import batch


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return write_policy_model(tmp_path_factory.mktemp("m") / "policy.onnx")


def test_run_matches_the_fixture_reference_for_a_batch(model_path):
    model = PolicyModel(model_path, intra_threads=1)
    obs = batch(4, seed=3)
    delta, std = model.run(obs)
    ref_delta, ref_std = reference_outputs(obs)
    assert delta.shape == (4, 7) and std.shape == (4, 7)
    np.testing.assert_allclose(delta, ref_delta, atol=1e-6)
    np.testing.assert_allclose(std, ref_std, atol=1e-7)


def test_spec_and_version_come_from_the_metadata(model_path):
    model = PolicyModel(model_path)
    assert model.spec == PolicySpec()
    assert model.model_version == MODEL_VERSION
    card = model.card()
    assert card["spec"]["height"] == 128
    assert card["metadata"]["gammapilot.package_version"] == "0.1.0"
    assert set(card["inputs"]) == {"rgb", "depth", "mask", "pose"}


def test_missing_file_is_a_load_error_naming_the_path(tmp_path):
    with pytest.raises(ModelLoadError, match="does not exist"):
        PolicyModel(tmp_path / "nope.onnx")


def test_corrupt_file_is_a_load_error(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07this is not a protobuf" * 10)
    with pytest.raises(ModelLoadError, match="not a loadable ONNX model"):
        PolicyModel(bad)


def test_wrong_input_names_are_refused(tmp_path):
    p = write_policy_model(tmp_path / "m.onnx", input_names=("image", "depth", "mask", "pose"))
    with pytest.raises(ModelLoadError, match="inputs are"):
        PolicyModel(p)


def test_wrong_input_dtype_is_refused(tmp_path):
    p = write_policy_model(tmp_path / "m.onnx", depth_dtype=np.uint8)
    with pytest.raises(ModelLoadError, match="input 'depth' is tensor\\(uint8\\)"):
        PolicyModel(p)


def test_image_size_disagreeing_with_the_spec_is_refused(tmp_path):
    p = write_policy_model(tmp_path / "m.onnx", image_size=(96, 96))
    with pytest.raises(ModelLoadError, match="input 'rgb' has shape"):
        PolicyModel(p)


def test_model_without_spec_metadata_is_refused(tmp_path):
    p = write_policy_model(tmp_path / "m.onnx", metadata={"gammapilot.model_version": "x"})
    with pytest.raises(ModelLoadError, match=r"no 'gammapilot\.spec' metadata"):
        PolicyModel(p)


def test_missing_version_falls_back_to_the_file_hash(tmp_path):
    p = write_policy_model(
        tmp_path / "m.onnx", metadata={"gammapilot.spec": PolicySpec().to_json()}
    )
    version = PolicyModel(p).model_version
    assert len(version) == 12 and int(version, 16) >= 0
