"""service.model: the ONNX policy is loaded once and its interface checked against the spec."""

from __future__ import annotations

import numpy as np
import pytest

from gammapilot.contract.spec import PolicySpec, example_observation
from gammapilot.service.model import ModelLoadError, PolicyModel
from tests.onnx_fixtures import (
    MODEL_VERSION,
    reference_done,
    reference_outputs,
    write_policy_model,
)
from tests.service_fixtures import batch

MEMORY = PolicySpec(height=32, width=32, history_length=4, history_stride=5, stop_output=True)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return write_policy_model(tmp_path_factory.mktemp("m") / "policy.onnx")


def test_run_matches_the_fixture_reference_for_a_batch(model_path):
    model = PolicyModel(model_path, intra_threads=1)
    obs = batch(4, seed=3)
    delta, std, done = model.run(obs)
    ref_delta, ref_std = reference_outputs(obs)
    assert done is None  # no learned stop
    assert delta.shape == (4, 7) and std.shape == (4, 7)
    np.testing.assert_allclose(delta, ref_delta, atol=1e-6)
    np.testing.assert_allclose(std, ref_std, atol=1e-7)


@pytest.mark.parametrize("spin", [False, True])
def test_threads_spin_between_runs_only_when_asked(model_path, spin):
    model = PolicyModel(model_path, spin=spin)
    opts = model.session.get_session_options()
    assert opts.get_session_config_entry("session.intra_op.allow_spinning") == str(int(spin))
    delta, _, _ = model.run(batch(2, seed=1))  # and it runs either way
    np.testing.assert_allclose(delta, reference_outputs(batch(2, seed=1))[0], atol=1e-6)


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


def test_memory_model_takes_history_and_returns_done(tmp_path):
    model = PolicyModel(write_policy_model(tmp_path / "m.onnx", spec=MEMORY), intra_threads=1)
    assert model.spec == MEMORY
    assert set(model.card()["inputs"]) == {"rgb", "depth", "mask", "pose", "history"}
    obs = example_observation(3, 32, 32, seed=2, history_length=4)
    delta, _std, done = model.run(obs)
    np.testing.assert_allclose(delta, reference_outputs(obs)[0], atol=1e-6)
    np.testing.assert_allclose(done, reference_done(obs), atol=1e-6)
    assert done.shape == (3,) and done.dtype == np.float32
    # the example history came from 2 mm per entry to the left: pose - mean = 5 mm in x
    still = {**obs, "history": np.repeat(obs["pose"][:, None], 4, axis=1)}
    delta0, _, done0 = model.run(still)
    np.testing.assert_allclose(delta - delta0, [[0.0025, 0, 0, 0, 0, 0, 0]] * 3, atol=1e-6)
    np.testing.assert_allclose(done0, 0.5, atol=1e-6)
    np.testing.assert_allclose(done, 1 / (1 + np.exp(-1.0)), atol=1e-6)


def test_stop_only_model_returns_done_without_history(tmp_path):
    spec = PolicySpec(height=32, width=32, stop_output=True)
    model = PolicyModel(write_policy_model(tmp_path / "m.onnx", spec=spec))
    _, _, done = model.run(example_observation(2, 32, 32))
    np.testing.assert_allclose(done, [0.5, 0.5], atol=1e-6)


def test_spec_with_memory_but_a_graph_without_history_is_refused(tmp_path):
    p = write_policy_model(tmp_path / "m.onnx", spec=MEMORY,
                           graph_spec=PolicySpec(height=32, width=32, stop_output=True))
    with pytest.raises(ModelLoadError, match=r"inputs are .* history_length 4: with scan memory"):
        PolicyModel(p)


def test_graph_with_history_but_a_memoryless_spec_is_refused(tmp_path):
    p = write_policy_model(tmp_path / "m.onnx", spec=PolicySpec(height=32, width=32),
                           graph_spec=MEMORY)
    with pytest.raises(ModelLoadError, match="history_length 0: no scan memory"):
        PolicyModel(p)


def test_history_of_another_length_in_the_graph_is_refused(tmp_path):
    graph = PolicySpec(height=32, width=32, history_length=3, stop_output=True)
    p = write_policy_model(tmp_path / "m.onnx", spec=MEMORY, graph_spec=graph)
    with pytest.raises(ModelLoadError, match=r"input 'history' has shape .* \[B, 4, 7\]"):
        PolicyModel(p)


def test_stop_output_without_a_done_output_is_refused(tmp_path):
    graph = PolicySpec(height=32, width=32, history_length=4)
    p = write_policy_model(tmp_path / "m.onnx", spec=MEMORY, graph_spec=graph)
    with pytest.raises(ModelLoadError, match=r"no output 'done'.*stop_output"):
        PolicyModel(p)


def test_a_done_output_beyond_the_spec_is_ignored(tmp_path):
    spec = PolicySpec(height=32, width=32)
    p = write_policy_model(tmp_path / "m.onnx", spec=spec,
                           graph_spec=PolicySpec(height=32, width=32, stop_output=True))
    _, _, done = PolicyModel(p).run(example_observation(1, 32, 32))
    assert done is None
