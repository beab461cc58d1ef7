"""`gammapilot export` from the command line."""

from __future__ import annotations

import json

import pytest

import gammapilot
from gammapilot.training.configuration_gamma import preset
from gammapilot.training.train import train


@pytest.fixture(scope="module")
def run(small_h5, tmp_path_factory):
    """A tiny model trained for one epoch."""
    cfg = preset("tiny")
    cfg.train.epochs = 1
    out = tmp_path_factory.mktemp("export-cli") / "run"
    train(small_h5, out, cfg, device="cpu", progress=False)
    return out


def test_export_writes_a_parity_checked_onnx_file(run, tmp_path, capsys):
    out = tmp_path / "p.onnx"
    assert gammapilot.main(["export", str(run), "--out", str(out), "--samples", "4"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out.is_file() and res["opset"] >= 18
    assert res["delta_max_abs_diff"] <= 1e-4
    assert "test split" in res["parity_samples"]


def test_export_of_a_missing_checkpoint_fails_cleanly(tmp_path, capsys):
    assert (
        gammapilot.main(["export", str(tmp_path / "nothing"), "--out", str(tmp_path / "p.onnx")])
        == 1
    )
    assert "not a checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "p.onnx").exists()


FOLDER = object()  # a folder where the file belongs


@pytest.mark.parametrize(
    ("content", "expected"),
    [(None, "not found"), ("{not json", "is not JSON"), ("[1, 2]", "holds no JSON object"),
     (FOLDER, "is a folder, not a JSON file")],
)
def test_a_bad_eval_json_is_named_and_nothing_is_written(run, tmp_path, capsys, content,
                                                         expected):
    bad = tmp_path / "eval.json"
    if content is FOLDER:
        bad.mkdir()
    elif content is not None:
        bad.write_text(content)
    out = tmp_path / "p.onnx"
    assert gammapilot.main(["export", str(run), "--out", str(out), "--eval-json", str(bad)]) == 1
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"gammapilot export: error: --eval-json: {bad} {expected}")
    assert not out.exists()


def test_the_model_card_and_info_carry_no_path_of_the_training_machine(run, small_h5,
                                                                        tmp_path):
    """A fine-tuned run (weights from another run, a second training file, evaluated) is
    exported: its card, and the service's `info` built on it, name the files and their hashes
    and never the folders they were in."""
    import shutil

    from gammapilot.export.onnx_export import export_checkpoint
    from gammapilot.service.model import PolicyModel
    from gammapilot.training.evaluate import evaluate

    extra = tmp_path / "machine" / "dagger" / "extra.h5"
    extra.parent.mkdir(parents=True)
    shutil.copy(small_h5, extra)
    cfg = preset("tiny")
    cfg.train.epochs = 1
    ft = tmp_path / "machine" / "runs" / "ft"
    train(small_h5, ft, cfg, device="cpu", progress=False, add_train=[extra], init_from=run)
    evaluate(ft, small_h5, ft / "eval", max_demos=2, progress=False)
    out = tmp_path / "policy.onnx"
    export_checkpoint(ft, out, samples=2)
    model = PolicyModel(out)
    roots = [str(p) for p in (small_h5.parent, run.parent, tmp_path / "machine", tmp_path)]
    leaked = {k: v for k, v in model.metadata.items() if any(r in v for r in roots)}
    assert leaked == {}
    assert not any(r in json.dumps(model.card()) for r in roots)
    dataset = json.loads(model.metadata["gammapilot.dataset"])
    assert (dataset["path"], dataset["add_train"], dataset["init_from"]) == (
        small_h5.name, ["extra.h5"], run.name)
    assert model.metadata["gammapilot.dataset_sha256"] == dataset["sha256"]
    assert len(dataset["sha256"]) == 64
