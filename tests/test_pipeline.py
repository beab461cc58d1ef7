"""`gammapilot pipeline` and `gammapilot closed-loop`: the recipe's checks, the model spec, and
the whole pipeline at a tiny size — every step made once, then reused, the same ONNX file from
a second run of the same recipe, a changed member refused by name, the card naming the recipe,
the dataset and the closed-loop figures."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from gammapilot.pipeline.closed_loop import parse_model
from gammapilot.pipeline.recipe import load_recipe
from gammapilot.pipeline.run import CARD_COLUMNS

ROOT = Path(__file__).resolve().parents[1]

MEMBER = """base = "tiny"
name = "{name}"
[policy]
history_length = 4
stop_head = true
stop_label = "soft"
stop_within_m = {within}
[train]
epochs = 1
"""
RECIPE = """name = "tinyscan"
[generate]
n_demos = 6
workers = 1
[[members]]
config = "a.toml"
[[members]]
config = "b.toml"
[train]
threads = 1
[evaluate]
episodes = 1
seeds = [0]
"""


def write_recipe(folder: Path, recipe: str = RECIPE) -> Path:
    (folder / "a.toml").write_text(MEMBER.format(name="a", within=0.003))
    (folder / "b.toml").write_text(MEMBER.format(name="b", within=0.006))
    (folder / "r.toml").write_text(recipe)
    return folder / "r.toml"


def test_the_shipped_recipe_loads_with_its_two_members():
    r = load_recipe(ROOT / "configs/scan.toml")
    assert r.name == "scan-v1" and [m.name for m in r.members] == ["scan-stop3.toml",
                                                                   "scan-stop6.toml"]
    assert r.generate["n_demos"] == 1000 and r.evaluate.seeds == [0, 1]
    assert load_recipe(ROOT / "configs/scan.toml", ["train.seed=2"]).train.seed == 2


def test_the_count_aware_recipe_reads_the_counts_and_scores_against_the_count_aware_expert():
    from gammapilot.pipeline.run import Pipeline
    from gammapilot.training.config_file import load_config

    r = load_recipe(ROOT / "configs/scan-count.toml")
    assert r.generate["refine"] == "gain" and r.evaluate.refine == "gain"
    assert r.evaluate.done_threshold == 0.2  # chosen on the validation stream
    for m in r.members:
        assert load_config(str(m)).policy.count_input
    assert "--refine" in Pipeline(r, ROOT / "runs" / "unused").generate_args()
    # the default leaves the recipe's hash as it was before the field existed
    shipped = load_recipe(ROOT / "configs/scan.toml")
    assert not {"refine", "done_threshold"} & set(shipped.to_dict()["evaluate"])
    assert "refine" in load_recipe(ROOT / "configs/scan.toml",
                                   ["evaluate.refine=\"gain\""]).to_dict()["evaluate"]


@pytest.mark.parametrize("change, message", [
    (("[train]\nthreads = 1\n", "[train]\nthread = 1\n"), r"\[train\]: unknown field\(s\) thread"),
    (("[evaluate]\n", "[evaluation]\n"), r"unknown section\(s\) evaluation"),
    (("seeds = [0]", "seeds = []"), "evaluate.seeds must be a list"),
    (("episodes = 1", "episodes = 0"), "evaluate.episodes must be an integer >= 1"),
    (('config = "b.toml"', 'config = "c.toml"'), "member config .*c.toml does not exist"),
    (("[[members]]\nconfig = \"a.toml\"\n[[members]]\nconfig = \"b.toml\"\n", ""),
     r"\[\[members\]\]: one or more tables"),
    (('config = "b.toml"', 'config = "b.toml"\nseed = -1'), r"seed = N \(its training seed"),
    (('config = "b.toml"', 'config = "b.toml"\nsed = 1'), r"\[\[members\]\]: one or more"),
    (("episodes = 1", 'episodes = 1\nrefine = "twice"'), "evaluate.refine must be one of none"),
    (("episodes = 1", "episodes = 1\ndone_threshold = 2"), r"evaluate.done_threshold must be a"),
    (("episodes = 1", "episodes = 1\nhandoff = true"), "evaluate.handoff needs evaluate.refine"),
    (("episodes = 1", 'episodes = 1\nhandoff = "yes"'), "evaluate.handoff must be true or false"),
])
def test_a_bad_recipe_is_refused_naming_the_field(tmp_path, change, message):
    path = write_recipe(tmp_path, RECIPE.replace(*change))
    with pytest.raises(ValueError, match=message):
        load_recipe(path)


def test_members_with_their_own_seeds_are_runs_of_their_own(tmp_path):
    from gammapilot.pipeline.run import Pipeline
    from gammapilot.training.config_file import load_config

    four = RECIPE.replace('[[members]]\nconfig = "b.toml"\n', '[[members]]\nconfig = "b.toml"\n'
                          '[[members]]\nconfig = "a.toml"\nseed = 1\n')
    p = Pipeline(load_recipe(write_recipe(tmp_path, four)), tmp_path / "out")
    assert [(m.name, m.seed) for m in p.members] == [("a", 0), ("b", 0), ("a-seed1", 1)]
    seeded = load_config(str(tmp_path / "a.toml"))
    seeded.train.seed = 1
    assert p.members[2].config_sha256 == seeded.sha256() != p.members[0].config_sha256
    assert p.train_args(p.members[2], False)[-2:] == ["--seed", "1"]
    assert "a.toml (seed 1)" in p.recipe.to_dict()["members"][2]
    assert load_recipe(ROOT / "configs/scan-x4.toml").member_seeds == [0, 0, 1, 1]


def test_set_changes_a_field_and_refuses_an_unknown_section(tmp_path):
    path = write_recipe(tmp_path)
    assert load_recipe(path, ["evaluate.episodes=3"]).evaluate.episodes == 3
    with pytest.raises(ValueError, match="no section 'trian'"):
        load_recipe(path, ["trian.seed=1"])
    with pytest.raises(ValueError, match=r"expected SECTION\.FIELD=VALUE"):
        load_recipe(path, ["seed=1"])
    with pytest.raises(ValueError, match="is a folder"):
        load_recipe(tmp_path)


def test_a_model_spec_names_label_rule_and_client_flags(tmp_path):
    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")
    m = parse_model(f"tuned={model}:done:limit12:0.35:3")
    assert (m.label, m.stop_rule, m.orientation) == ("tuned", "done", "limit")
    assert m.rollout_args == ("--tilt-limit-deg", "12", "--done-threshold", "0.35",
                              "--done-ticks", "3")
    assert parse_model(str(model)).label == "m"
    for text, message in ((f"x={model}:never", "stop rule must be one of"),
                          (f"expert={model}", "reference policy's name"),
                          (f"x={tmp_path}", "is a folder"),
                          (f"x={tmp_path / 'no.onnx'}", "does not exist"),
                          (f"x={model}:done:policy:1.5", r"threshold must be a number in \(0, 1\]"),
                          (f"bad label={model}", "a label is 1-64")):
        with pytest.raises(ValueError, match=message):
            parse_model(text)


def run_pipeline(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gammapilot", "pipeline", *args, "--quiet"],
                          cwd=cwd, capture_output=True, text=True, timeout=1200)


@pytest.mark.slow
def test_the_pipeline_builds_then_reuses_every_step_and_ships_a_card(tmp_path):
    recipe = write_recipe(tmp_path)
    out = tmp_path / "out"
    first = run_pipeline(str(recipe), "--out", str(out), "--steps", "generate", cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    assert (out / "demos.h5").is_file() and not (out / "train").exists()
    full = run_pipeline(str(recipe), "--out", str(out), "--ship",
                        str(tmp_path / "ship/tiny.onnx"), cwd=tmp_path)
    assert full.returncode == 0, full.stdout + full.stderr
    assert "pipeline: generate: reused" in full.stdout  # the first run's dataset
    for step in ("train: trained a, b", "export: wrote", "evaluate: seed 0:", "report: wrote"):
        assert f"pipeline: {step}" in full.stdout, full.stdout
    card = json.loads((out / "card.json").read_text())
    assert [m["name"] for m in card["members"]] == ["a", "b"]
    assert card["dataset"]["generator_config"]["n_demos"] == 6
    rows = card["closed_loop"]["seed-0"]
    assert set(rows) == {"tinyscan", "expert", "zero"} and rows["expert"]["success_rate"] == 1.0
    assert rows["tinyscan"]["episodes"] == 1
    assert set(card["step_wall_s"]) == {"generate", "train", "export", "evaluate"}
    assert (tmp_path / "ship/tiny.onnx").read_bytes() == (out / "model.onnx").read_bytes()
    assert json.loads((tmp_path / "ship/tiny.card.json").read_text()) == card
    assert "| seed-0 | tinyscan | 1 |" in (tmp_path / "ship/tiny.md").read_text()

    again = run_pipeline(str(recipe), "--out", str(out), cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    for step in ("generate", "train", "export"):
        assert f"pipeline: {step}: reused" in again.stdout, again.stdout
    assert "pipeline: evaluate: seed 0 reused" in again.stdout
    assert json.loads((out / "card.json").read_text())["step_wall_s"] == card["step_wall_s"]

    # the same recipe, seed and thread count from the same dataset: the same ONNX file
    twin = tmp_path / "twin"
    twin.mkdir()
    (twin / "demos.h5").write_bytes((out / "demos.h5").read_bytes())
    rerun = run_pipeline(str(recipe), "--out", str(twin), "--steps", "generate,train,export",
                         cwd=tmp_path)
    assert rerun.returncode == 0, rerun.stderr
    assert (twin / "model.onnx").read_bytes() == (out / "model.onnx").read_bytes()

    # two seeds side by side: seed 0's rows are those of the evaluation that ran alone
    both = run_pipeline(str(recipe), "--out", str(twin), "--steps", "evaluate", "--set",
                        "evaluate.seeds=[1, 0]", "--set", "evaluate.parallel=2", cwd=tmp_path)
    assert both.returncode == 0, both.stdout + both.stderr
    assert "pipeline: evaluate seeds 1, 0 side by side (2 at once)" in both.stdout, both.stdout
    assert "pipeline: evaluate: seed 1:" in both.stdout and ("; seed 0:" in both.stdout)

    def figures(folder: Path) -> str:
        rows = json.loads((folder / "closed_loop/seed-0/table.json").read_text())["rows"]
        return json.dumps([{k: r[k] for k in CARD_COLUMNS} for r in rows])

    assert figures(twin) == figures(out)

    (tmp_path / "b.toml").write_text(MEMBER.format(name="b", within=0.009))
    changed = run_pipeline(str(recipe), "--out", str(out), cwd=tmp_path)
    assert changed.returncode == 1
    assert "train/b: trained with another config than" in changed.stderr
    assert "b.toml" in changed.stderr and "Traceback" not in changed.stderr


def test_closed_loop_passes_the_scene_and_mesh_flags_on_to_the_rollout():
    import argparse

    from gammapilot.pipeline.cli import _scene_args, register

    sub = argparse.ArgumentParser().add_subparsers()
    register(sub)
    args = sub.choices["closed-loop"].parse_args(
        ["--model", "m.onnx", "--mesh", "organ.ply", "--scale", "0.001", "--rotate-deg",
         "90,0,0", "--max-faces", "5000"])
    assert _scene_args(args) == ("--mesh", "organ.ply", "--scale", "0.001", "--rotate-deg",
                                     "90,0,0", "--max-faces", "5000")
    args = sub.choices["closed-loop"].parse_args(["--model", "m.onnx", "--scene", "3"])
    assert _scene_args(args) == ("--scene", "3")
