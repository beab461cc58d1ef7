"""A LeRobot checkpoint as the scan's policy (sim_harness/lerobot_policy.py): what it refuses
before it starts LeRobot's process, and a checkpoint LeRobot cannot load reported by name. The
policy scanning in the env is tests/test_lerobot_reader.py's (it trains one)."""

import json
import sys

import numpy as np
import pytest

from gammapilot.sim_harness.lerobot_policy import (
    LeRobotPolicy,
    LeRobotPolicyError,
    _read_array,
    _write_array,
    export_action_layout,
)
from tests.test_lerobot_reader import PYTHON  # LeRobot's venv, as the reader's tests find it


def test_arrays_cross_a_stream_as_npy_without_pickles():
    import io

    buf = io.BytesIO()
    xs = [np.arange(12, dtype=np.uint8).reshape(2, 2, 3), np.float32([1.5, -2.0])]
    for x in xs:
        _write_array(buf, x)
    buf.seek(0)
    for x in xs:
        y = _read_array(buf)
        assert y.dtype == x.dtype and np.array_equal(y, x)
    with pytest.raises(EOFError, match="bytes short"):
        _read_array(buf)
    objects = np.array([{"a": 1}], dtype=object)  # an object array needs a pickle: refused
    with pytest.raises(ValueError, match="allow_pickle=False"):
        _write_array(io.BytesIO(), objects)
    pickled = io.BytesIO()
    np.save(pickled, objects, allow_pickle=True)
    stream = io.BytesIO(len(pickled.getvalue()).to_bytes(8, "little") + pickled.getvalue())
    with pytest.raises(ValueError, match="allow_pickle=False"):
        _read_array(stream)


def test_what_is_not_a_checkpoint_or_an_interpreter_or_a_layout_is_refused(tmp_path):
    with pytest.raises(LeRobotPolicyError, match="not a LeRobot checkpoint"):
        LeRobotPolicy(tmp_path)
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(LeRobotPolicyError, match="no such interpreter"):
        LeRobotPolicy(tmp_path, python=tmp_path / "nothing")
    # no training config to read the layout from
    assert export_action_layout(tmp_path) is None
    with pytest.raises(LeRobotPolicyError, match="the action layout is None"):
        LeRobotPolicy(tmp_path, python=sys.executable)
    with pytest.raises(LeRobotPolicyError, match="the action layout is 'joints'"):
        LeRobotPolicy(tmp_path, python=sys.executable, action="joints")


def test_the_layout_is_read_from_the_training_config_and_the_exports_sidecar(tmp_path):
    root = tmp_path / "export"
    (root / "meta").mkdir(parents=True)
    (root / "meta/gammapilot.json").write_text(json.dumps({"action": "tick+done"}))
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "train_config.json").write_text(json.dumps({"dataset": {"root": str(root)}}))
    assert export_action_layout(ckpt) == "tick+done"
    (root / "meta/gammapilot.json").write_text(json.dumps({}))  # an export before the option
    assert export_action_layout(ckpt) == "delta"


@pytest.mark.skipif(not PYTHON.is_file(), reason=f"no LeRobot venv at {PYTHON}")
def test_a_checkpoint_lerobot_cannot_load_is_reported_with_lerobots_reason(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"type": "no_such_policy"}))
    with pytest.raises(LeRobotPolicyError, match=r"failed at start: .*no_such_policy"):
        LeRobotPolicy(tmp_path, python=PYTHON, action="delta")
    with pytest.raises(LeRobotPolicyError, match="failed at start"):  # a torn config file
        (tmp_path / "config.json").write_text('{"type": "act", ')
        LeRobotPolicy(tmp_path, python=PYTHON, action="delta")
