"""LeRobot's own reader (LeRobotDataset, lerobot 0.4.4) loads `gammapilot dataset export`'s
folder offline and gives back our demonstrations' frames.

LeRobot pins torch < 2.11 and needs torchvision, which clash with this project's torch, so it
lives in a venv of its own, .venv-lerobot, built by tests/lerobot/build-venv.sh (`make test`
builds it first; GAMMAPILOT_LEROBOT_PYTHON names another interpreter). The export here is split
over several data and video files, so LeRobot's file lookup and its seek into a shared video
are both exercised.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest

from gammapilot.sim_harness.collect import GeneratorConfig
from gammapilot.sim_harness.generate import generate
from gammapilot.sim_harness.lerobot_format import (
    DEPTH,
    MASK,
    RGB,
    SIDECAR,
    TASK,
    ExportOptions,
    export_lerobot,
)

ROOT = Path(__file__).resolve().parents[1]
PYTHON = Path(os.environ.get("GAMMAPILOT_LEROBOT_PYTHON", ROOT / ".venv-lerobot/bin/python"))
pytestmark = [
    pytest.mark.usefixtures("in_sim_cache_dir"),
    pytest.mark.skipif(not PYTHON.is_file(), reason=f"no LeRobot venv at {PYTHON}: "
                       "bash tests/lerobot/build-venv.sh (make test builds it)"),
]


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    work = tmp_path_factory.mktemp("lerobot-reader")
    demos = work / "demos.h5"
    generate(GeneratorConfig(n_demos=4, scenes=(1, 4), image_height=64, image_width=64), demos,
             workers=1, progress=False)
    out = work / "probe_scan"
    export_lerobot(demos, out, ExportOptions(data_file_mb=0.2, video_file_mb=0.03))
    return demos, out, work


def lerobot(script: str, args: list[str], work: Path) -> subprocess.CompletedProcess:
    """Run tests/lerobot/SCRIPT in LeRobot's venv, offline, its caches under `work`."""
    env = {**os.environ, "HF_HOME": str(work / "hf"), "HF_HUB_OFFLINE": "1",
           "HF_DATASETS_OFFLINE": "1"}
    env.pop("PYTHONPATH", None)
    return subprocess.run([str(PYTHON), str(ROOT / "tests/lerobot" / script), *args],
                          capture_output=True, text=True, env=env, cwd=work, timeout=600)


def read(out: Path, work: Path, frames: list[int]) -> dict:
    run = lerobot("read_with_lerobot.py", [str(out), *map(str, frames)], work)
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.splitlines()[-1])


def test_lerobot_reads_the_export_and_gives_our_frames_back(export):
    demos, out, work = export
    info = json.loads((out / "meta/info.json").read_text())
    side = json.loads((out / SIDECAR).read_text())
    assert len(list((out / f"videos/{RGB}/chunk-000").glob("*.mp4"))) > 1
    assert len(list((out / "data/chunk-000").glob("*.parquet"))) > 1
    lengths = [int(e["attrs"]["num_samples"]) for e in side["episodes"]]
    starts = np.cumsum([0, *lengths[:-1]])
    # the first frame, one inside the second episode (past its start, so two frames of
    # history), one at the third episode's start (history padded) and the last frame
    probe = [0, int(starts[1]) + 5, int(starts[2]), int(sum(lengths)) - 1]
    got = read(out, work, probe)
    assert got["len"] == info["total_frames"] == sum(lengths)
    assert got["episodes"] == len(lengths) and got["fps"] == 10
    assert got["tasks"] == [TASK]
    assert got["splits"] == info["splits"]
    assert got["video_keys"] == [RGB] and got["image_keys"] == [MASK]
    assert {"observation.state", "action", RGB, DEPTH} <= set(got["stats_keys"])
    with h5py.File(demos) as f:
        for i in probe:
            ep = int(np.searchsorted(starts, i, side="right") - 1)
            t = i - int(starts[ep])
            g = f["data"][side["episodes"][ep]["name"]]
            row = got["frames"][str(i)]
            assert row["episode_index"] == ep and row["frame_index"] == t
            assert row["task"] == TASK
            assert np.array_equal(np.float32(row["observation.state"]), g["obs/pose"][t])
            assert np.array_equal(np.float32(row["action"]), g["actions"][t])
            assert np.array_equal(np.float32(row[DEPTH])[0], g["obs/depth"][t])
            assert np.array_equal(np.asarray(row[MASK])[0], g["obs/mask"][t].astype(np.float32))
            assert row["observation.counts"] == int(g["obs/counts"][t])
            rgb = np.asarray(row[RGB]).transpose(1, 2, 0) * 255
            assert np.abs(rgb - g["obs/rgb"][t]).mean() < 6  # the codec's loss, in levels
            # two frames back through LeRobot's delta_timestamps: the same episode's frames,
            # padded before its start
            pads = row["rgb_history_is_pad"]
            assert pads == [t < 2, t < 1, False]
            for k, back in enumerate((2, 1, 0)):
                if not pads[k]:
                    past = np.asarray(row["rgb_history"][k]).transpose(1, 2, 0) * 255
                    assert np.abs(past - g["obs/rgb"][t - back]).mean() < 6


@pytest.fixture(scope="module")
def trained(export):
    """ACT trained 2 steps by LeRobot's own script on an export whose action is tick+done."""
    demos, _out, work = export
    out = work / "probe_scan_tick_done"
    export_lerobot(demos, out, ExportOptions(action="tick+done"))
    run_dir = work / "act"
    run = lerobot("train_with_lerobot.py", [
        "--dataset.repo_id=local/probe_scan", f"--dataset.root={out}",
        "--dataset.video_backend=pyav", "--policy.type=act", "--policy.device=cpu",
        "--policy.push_to_hub=false", "--policy.pretrained_backbone_weights=null",
        "--policy.chunk_size=10", "--policy.n_action_steps=10", "--policy.dim_model=64",
        "--policy.dim_feedforward=128", "--batch_size=2", "--steps=2", "--num_workers=0",
        "--log_freq=1", "--save_freq=2", "--eval_freq=0", "--wandb.enable=false",
        f"--output_dir={run_dir}"], work)
    return run, run_dir


def test_lerobots_own_training_script_trains_act_on_the_export(trained):
    run, run_dir = trained
    assert run.returncode == 0, run.stderr[-3000:]
    losses = [float(m) for m in re.findall(r" loss:([0-9.]+)", run.stdout + run.stderr)]
    assert len(losses) == 2 and all(np.isfinite(losses))
    config = json.loads((run_dir / "checkpoints/last/pretrained_model/config.json").read_text())
    assert {RGB, MASK, "observation.state"} <= set(config["input_features"])
    assert config["output_features"]["action"]["shape"] == [8]  # the per-tick delta and done
    assert (run_dir / "checkpoints/last/pretrained_model/model.safetensors").stat().st_size > 0


def test_the_trained_policy_scans_in_the_gymnasium_env_through_lerobots_own_inference(trained):
    import gymnasium as gym

    from gammapilot.sim_harness import gym_env
    from gammapilot.sim_harness.lerobot_policy import LeRobotPolicy

    run, run_dir = trained
    assert run.returncode == 0, run.stderr[-3000:]
    with LeRobotPolicy(run_dir / "checkpoints/last/pretrained_model", PYTHON) as policy:
        # the export's layout read back through the checkpoint's training config
        assert policy.layout == "tick+done" and policy.env_action == "step"
        assert policy.info["type"] == "act" and policy.info["action_dim"] == 8
        env = gym.make(gym_env.ENV_ID, image_size=64, action=policy.env_action, metrics=True)
        try:
            obs, _ = env.reset(seed=0)
            policy.reset()
            first = policy.act(obs)
            policy.reset()  # the queue emptied: the same observation gives the same action
            assert np.array_equal(policy.act(obs)["delta"], first["delta"])
            assert env.action_space.contains(first)
            ticks = 0
            while True:
                obs, _r, terminated, truncated, info = env.step(policy.act(obs))
                ticks += 1
                if terminated or truncated:
                    break
        finally:
            env.close()
    assert ticks == info["summary"]["ticks"] and info["end_reason"] in ("done", "time_limit")
    assert info["metrics"]["contacts"] == 0  # the safety filter, whatever two steps learnt
    assert 0 <= info["metrics"]["coverage_vs_expert"] <= 1.2
