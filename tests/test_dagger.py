"""DAgger: states collected on the training stream with expert labels, stored as tagged
demonstrations (train split only), fine-tuning on the aggregate, scoring, resuming."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from gammapilot.dagger.loop import DaggerConfig, dagger_scenes, run_dagger
from gammapilot.sim_harness.collect import GeneratorConfig
from gammapilot.sim_harness.generate import generate
from gammapilot.training.configuration_gamma import preset
from gammapilot.training.dataset import read_split, split_demos
from gammapilot.training.train import train

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dagger")
    data = tmp / "demos.h5"
    generate(GeneratorConfig(n_demos=5, scenes=(0,), image_height=32, image_width=32), data,
             workers=1, progress=False)
    cfg = preset("tiny")
    cfg.train.epochs = 1
    cfg.policy.history_length, cfg.policy.stop_head = 4, True
    train(data, tmp / "run", cfg, device="cpu", progress=False)
    cfg = DaggerConfig(iterations=1, episodes=2, val_episodes=1, epochs=1, workers=1)
    state = run_dagger(data, tmp / "run", tmp / "out", cfg, progress=False, log=lambda s: None)
    return {"tmp": tmp, "data": data, "cfg": cfg, "state": state}


def test_collected_states_are_tagged_demonstrations_with_expert_labels(trained):
    it = trained["state"]["iterations"][1]
    assert it["beta"] == 0.5 and it["states"] > 0
    with h5py.File(it["data"], "r") as f:
        assert list(f["mask"]) == ["train"]  # valid and test stay the original file's
        names = sorted(f["data"])
        assert len(names) == 2 and f["data"].attrs["total"] == it["states"]
        for n in names:
            g = f[f"data/{n}"]
            assert g.attrs["source"] == "dagger" and g.attrs["iteration"] == 1
            # the learner's own stop does not end a collection episode
            assert g.attrs["stream"] == "train"
            assert g.attrs["end_reason"] in ("expert_done", "time_limit")
            t = g["obs/pose"].shape[0]
            assert g["actions"].shape == (t, 7) and g["obs/rgb"].shape == (t, 32, 32, 3)
            assert g["obs/counts"].shape == (t,)  # what a count-aware learner reads
            done = g["dones"][()].astype(bool)
            assert not done[0]
            if g.attrs["end_reason"] == "expert_done":  # once done held 10 ticks
                assert done[-10:].all()
            executed = set(g["executed"][()].tolist())
            assert executed <= {b"policy", b"expert"}
    # the aggregate reads back with the stored labels, the learner's own past as history
    agg = read_split(it["data"], "train", 10, (32, 32), history=(4, 3))
    assert agg.source == ["dagger", "dagger"] and len(agg) == it["states"]
    with h5py.File(it["data"], "r") as f:
        np.testing.assert_allclose(agg.action[: f["data/demo_0/actions"].shape[0]].numpy(),
                                   f["data/demo_0/actions"][()], atol=1e-7)
    rated = read_split(it["data"], "train", 10, (32, 32), history=(4, 3), counts=True)
    assert rated.count_rate.shape == (it["states"], 4)
    # the training file is untouched
    assert len(split_demos(trained["data"], "train")) == len(read_split(
        trained["data"], "train", 10, (32, 32)).demos)


def test_each_iteration_is_fine_tuned_on_the_aggregate_and_scored(trained):
    state = trained["state"]
    assert [it["iteration"] for it in state["iterations"]] == [0, 1]
    run = json.loads((trained["tmp"] / "out" / "iter_1" / "train" / "checkpoints" / "last.json")
                     .read_text())
    assert run["epoch"] == 1
    for it in state["iterations"]:
        s = it["score"]
        assert s["episodes"] == 1 and 0.0 <= s["coverage_vs_expert"] <= 1.5
        assert sum(s["end_reasons"].values()) == 1
    assert state["best"]["iteration"] in (0, 1)
    assert (trained["tmp"] / "out" / "success.png").stat().st_size > 1000


def test_a_rerun_resumes_without_collecting_or_training_again(trained):
    out = trained["tmp"] / "out"
    parts = sorted((out / "iter_1" / "parts").glob("*.h5"))
    stamp = {p: p.stat().st_mtime_ns for p in parts}
    before = json.loads((out / "dagger.json").read_text())
    # a run killed after collecting: the iteration's training and score are gone, and the
    # result file was never written
    import shutil

    shutil.rmtree(out / "iter_1" / "train")
    (out / "iter_1" / "score.json").unlink()
    (out / "dagger.json").unlink()
    state = json.loads((out / "state.json").read_text())
    state["iterations"] = state["iterations"][:1]
    (out / "state.json").write_text(json.dumps(state))
    again = run_dagger(trained["data"], trained["tmp"] / "run", out, trained["cfg"],
                       progress=False, log=lambda s: None)
    assert {p: p.stat().st_mtime_ns for p in parts} == stamp  # nothing collected twice
    assert again["iterations"][1]["states"] == before["iterations"][1]["states"]
    assert (out / "iter_1" / "score.json").is_file()
    assert json.loads((out / "dagger.json").read_text())["best"] == again["best"]


def test_other_arguments_in_the_same_folder_are_refused(trained):
    other = DaggerConfig(iterations=1, episodes=3, val_episodes=1, epochs=1, workers=1)
    with pytest.raises(ValueError, match="other arguments"):
        run_dagger(trained["data"], trained["tmp"] / "run", trained["tmp"] / "out", other,
                   progress=False)
    plan = DaggerConfig(iterations=1, episodes=2, val_episodes=1, epochs=1, workers=1,
                        expert="plan")  # another labelling expert is another run too
    with pytest.raises(ValueError, match="other arguments"):
        run_dagger(trained["data"], trained["tmp"] / "run", trained["tmp"] / "out", plan,
                   progress=False)
    with pytest.raises(ValueError, match="expert: 'plan' or 'revisit'"):
        DaggerConfig(expert="oracle")


def test_export_of_a_dagger_folder_takes_its_best_iteration(trained, tmp_path):
    from gammapilot.export.onnx_export import export_checkpoint

    res = export_checkpoint(trained["tmp"] / "out", tmp_path / "p.onnx")
    best = trained["state"]["best"]["run"]
    meta = json.loads(json.dumps(res))
    assert meta["delta_max_abs_diff"] < 1e-4 and "done_max_abs_diff" in meta
    from gammapilot.training.checkpoint import read_state, resolve

    want = read_state(resolve(best, "best"))
    import onnx

    props = {p.key: p.value for p in onnx.load(str(tmp_path / "p.onnx")).metadata_props}
    assert props["gammapilot.config_sha256"] == want["config_sha256"]


def test_episodes_keep_a_held_out_scene_held_out_and_fine_tuning_keeps_the_filter():
    from gammapilot.sim_harness.scenes import UserMeshConfig

    liver = UserMeshConfig(path="/data/liver.ply", scale=0.001)
    assert dagger_scenes((0, 1, 2), None) == ((0, 1, 2), None)
    # a run trained with train --exclude-scenes 2: no episode on scene 2, nor its demos
    assert dagger_scenes((0, 1, 2), ["tissue_0", "tissue_1"]) == ((0, 1),
                                                                  ["tissue_0", "tissue_1"])
    # episodes on the user's own mesh widen the filter so its states are trained on
    assert dagger_scenes((0, 1, 2), ["tissue_0"], (liver,)) == ((liver,), ["liver", "tissue_0"])
    with pytest.raises(ValueError, match="none of the dataset's"):
        dagger_scenes((3,), ["tissue_0"])

