"""Recipe files (configs/*.toml, training/config_file.py): they load through the same validation
as `--set`, give the same config hash as the flags they replace, and refuse what is misspelt;
the preset registry is what `--help` lists."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import gammapilot
from gammapilot.training.cli import apply_overrides
from gammapilot.training.config_file import load_config
from gammapilot.training.configuration_gamma import PRESETS, preset

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
# the pipeline recipes (scan.toml, scan-x4.toml) name members; the others are training recipes
PIPELINE_RECIPES = sorted(p for p in CONFIGS.glob("*.toml") if "[[members]]" in p.read_text())
TRAINING_RECIPES = sorted(set(CONFIGS.glob("*.toml")) - set(PIPELINE_RECIPES))


@pytest.mark.parametrize("path", PIPELINE_RECIPES, ids=lambda p: p.name)
def test_every_pipeline_recipe_loads_with_members_that_exist(path):
    from gammapilot.pipeline.recipe import load_recipe

    recipe = load_recipe(path)
    assert recipe.name == path.stem or path.name == "scan.toml"  # scan.toml builds scan-v1
    assert all(m.is_file() for m in recipe.members) and len(recipe.members) >= 2


@pytest.mark.parametrize("path", TRAINING_RECIPES, ids=lambda p: p.name)
def test_every_training_recipe_loads_and_is_named_after_its_file(path):
    cfg = load_config(str(path))
    assert cfg.name == path.stem
    assert cfg.policy.stop_head and cfg.policy.history_length > 0  # closed-loop policies


def test_the_shipped_members_are_the_documented_set_flags():
    flags = ["policy.stop_label=soft", "policy.tilt_input=true",
             "train.augment.pose_tilt_deg=25", "train.augment.pose_shift_m=0.003",
             "train.epochs=3"]
    for name, within in (("scan-stop3", 0.003), ("scan-stop6", 0.006)):
        by_flags = apply_overrides(preset("coverage"), [*flags, f"policy.stop_within_m={within}",
                                                        f"name={name}"])
        by_file = load_config(str(CONFIGS / f"{name}.toml"))
        assert by_file == by_flags
        assert by_file.sha256() == by_flags.sha256()


def test_the_two_members_differ_only_in_their_stop_label():
    a = load_config(str(CONFIGS / "scan-stop3.toml")).to_dict()
    b = load_config(str(CONFIGS / "scan-stop6.toml")).to_dict()
    diff = {k for k in a["policy"] if a["policy"][k] != b["policy"][k]}
    assert diff == {"stop_within_m"} and a["train"] == b["train"]


@pytest.mark.parametrize("text, message", [
    ('base = "coverage"\n[policy]\nstop_lable = "soft"\n', "policy.stop_lable: no such config"),
    ('base = "coverage"\n[train]\nepochs = "three"\n', "train.epochs: expected a number"),
    ('base = "coverage"\n[train]\nepochs = 2.5\n', "train.epochs: expected a whole number"),
    ('base = "coverag"\n', "base 'coverag' is not a preset"),
    ('base = "coverage"\n[polcy]\nx = 1\n', "polcy.x: 'polcy' is not a config section"),
    ('base = "coverage"\npolicy = 3\n', "policy: is a config section"),
    ('base = "coverage"\n[policy]\nstop_label = "graded"\n', "stop_label: one of window, soft"),
    ("base = [\n", "not valid TOML"),
])
def test_a_bad_recipe_is_refused_naming_the_file_and_field(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as e:
        load_config(str(path))
    assert str(path) in str(e.value)


def test_json_recipes_load_like_toml_and_missing_files_are_named(tmp_path):
    path = tmp_path / "mine.json"
    path.write_text(json.dumps({"base": "tiny", "train": {"epochs": 1}}))
    cfg = load_config(str(path))
    assert cfg.name == "mine" and cfg.train.epochs == 1 and cfg.policy == preset("tiny").policy
    with pytest.raises(ValueError, match="no such file"):
        load_config(str(tmp_path / "absent.toml"))
    with pytest.raises(ValueError, match="is a folder"):
        load_config(str(tmp_path) + "/")
    with pytest.raises(ValueError, match="--config: unknown preset 'nope'"):
        load_config("nope")


def test_train_help_lists_every_preset_of_the_registry(capsys):
    with pytest.raises(SystemExit):
        gammapilot.main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for p in PRESETS.values():
        assert f"{p.name} = {' '.join(p.summary.split())}" in text


def test_train_takes_a_recipe_file_and_names_the_run_after_it(small_h5, tmp_path, capsys,
                                                             monkeypatch):
    recipe = tmp_path / "little.toml"
    recipe.write_text('base = "tiny"\n[train]\nepochs = 1\n[train.augment]\nenabled = false\n')
    monkeypatch.chdir(tmp_path)
    assert gammapilot.main(["train", str(small_h5), "--config", str(recipe), "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["run_dir"] == "runs/train/little" and out["epoch"] == 1
    state = json.loads((tmp_path / "runs/train/little/checkpoints/epoch_0001/state.json")
                       .read_text())
    assert state["config_sha256"] == load_config(str(recipe)).sha256()
    assert gammapilot.main(["train", str(small_h5), "--config", str(tmp_path / "x.toml")]) == 1
    assert "x.toml: no such file" in capsys.readouterr().err


def test_the_training_docs_preset_table_lists_the_registry():
    text = (ROOT / "docs/training.md").read_text()
    section = text.split("## Presets", 1)[1].split("\n## ", 1)[0]
    names = [line.split("`")[1] for line in section.splitlines() if line.startswith("| `")]
    assert names == list(PRESETS)
