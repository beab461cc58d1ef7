"""The shipped scan policy (models/scan-v1.onnx) is what its card says: the file the card hashes,
made from the recipe files the card names (their config hashes are the ones in the graph's
metadata), with the interface the service expects, and it answers real rendered observations
with finite deltas and done probabilities that point where the expert went."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gammapilot.models import SHIPPED_NAME, shipped_card, shipped_model
from gammapilot.pipeline.recipe import load_recipe
from gammapilot.service.model import PolicyModel
from gammapilot.training.config_file import load_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def model() -> PolicyModel:
    return PolicyModel(shipped_model(), intra_threads=1)


def test_the_card_hashes_the_shipped_file_and_names_files_that_exist():
    card = shipped_card()
    data = shipped_model().read_bytes()
    assert card["name"] == SHIPPED_NAME
    assert card["model_sha256"] == hashlib.sha256(data).hexdigest()
    assert card["size_bytes"] == len(data)
    assert (ROOT / card["recipe"]["file"]).is_file()
    # the recipe file as it is now is the recipe that built the model
    assert load_recipe(ROOT / card["recipe"]["file"]).sha256() == card["recipe"]["sha256"]
    for m in card["members"]:
        assert (ROOT / m["config"]).is_file()
        cfg = load_config(str(ROOT / m["config"]))
        cfg.train.seed = m.get("seed", cfg.train.seed)  # a member's own seed, when it gave one
        assert cfg.sha256() == m["config_sha256"]
    assert len(card["commit"].split("+")[0]) == 40
    for stream in ("seed-0", "seed-1"):
        rows = card["closed_loop"][stream]
        assert rows[SHIPPED_NAME]["episodes"] == 50 and rows["expert"]["success_rate"] == 1.0


def test_the_graph_metadata_names_the_members_the_card_names(model):
    meta = model.metadata
    members = json.loads(meta["gammapilot.members"])
    card = shipped_card()
    assert sorted(m["config_sha256"] for m in members) == sorted(
        m["config_sha256"] for m in card["members"])
    assert meta["gammapilot.dataset_sha256"] == card["dataset"]["sha256"]


def test_the_interface_is_the_members_configs(model):
    cfg = load_config(str(ROOT / shipped_card()["members"][0]["config"])).policy
    spec = model.spec
    assert (spec.history_length, spec.history_stride) == (cfg.history_length,
                                                          cfg.history_stride)
    assert spec.stop_output and (spec.height, spec.width) == (128, 128)
    assert set(spec.obs_keys) == {"rgb", "depth", "mask", "pose", "history"}


@pytest.mark.slow
def test_it_answers_rendered_observations_like_the_expert(model, tmp_path):
    # two fresh demonstrations of another seed: frames the model never saw, rendered by the sim
    data = tmp_path / "demos.h5"
    subprocess.run([sys.executable, "-m", "gammapilot", "generate", "--n-demos", "3",
                    "--seed", "11", "--out", str(data), "--preview", "0"], cwd=tmp_path,
                   check=True, capture_output=True, timeout=600)
    from gammapilot.training.dataset import read_wire_samples

    spec = model.spec
    obs = read_wire_samples(data, "train", 32, seed=0,
                            history=(spec.history_length, spec.history_stride))
    delta, std, done = model.run({k: obs[k] for k in spec.obs_keys})
    assert np.isfinite(delta).all() and np.isfinite(std).all() and np.isfinite(done).all()
    assert ((done >= 0) & (done <= 1)).all()
    err = np.linalg.norm(delta[:, :3] - obs["action"][:, :3], axis=1).mean()
    zero = np.linalg.norm(obs["action"][:, :3], axis=1).mean()
    assert err < 0.8 * zero, (err, zero)  # well under a probe that never moves


def test_serve_without_a_model_serves_the_shipped_one_and_says_so(model):
    import os
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "gammapilot", "serve", "--listen",
                             f"tcp/127.0.0.1:{port}", "--metrics-port", "0"],
                            stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    records = []
    try:
        for line in proc.stderr:  # JSON log lines, until the service says it started
            records.append(json.loads(line))
            if records[-1]["msg"] in ("service started", "service failed to start") \
                    or len(records) > 20:
                break
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    assert records[0]["model_name"] == SHIPPED_NAME and "shipped" in records[0]["msg"]
    assert records[-1]["msg"] == "service started"
    assert records[-1]["model_version"] == model.model_version
