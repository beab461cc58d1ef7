"""The HDF5 dataset: robomimic layout, per-demo files merged into one, deterministic splits."""

import h5py
import numpy as np
import pytest

from gammapilot.contract.pose import n_step_delta
from gammapilot.sim_harness.dataset import (
    SPLITS,
    Demo,
    demo_names,
    merge,
    split_of,
    write_demo_file,
)

ROOT = {
    "generator_config": "{}",
    "seed": 5,
    "version": "1",
    "action_horizon": 3,
    "control_rate_hz": 10.0,
    "image_height": 8,
    "image_width": 10,
    "env_args": "{}",
}


def fake_demo(index, t=6, split="train"):
    rng = np.random.default_rng(index)
    q = np.tile([1.0, 0, 0, 0], (t, 1))
    q[::2] *= -1  # sign flips the writer must make continuous
    pose = np.concatenate([np.linspace(0, 0.01 * t, t)[:, None] * [1, 0, 0] + [0, 0, 0.1], q], 1)
    return Demo(
        index=index,
        scene="scene_0",
        rgb=rng.integers(0, 255, (t, 8, 10, 3), dtype=np.uint8),
        depth=rng.random((t, 8, 10)).astype(np.float32),
        mask=(rng.random((t, 8, 10)) > 0.5).astype(np.uint8),
        pose_cam=pose,
        pose_world=pose,
        joints=np.zeros((t, 7)),
        time_s=np.arange(t) / 10.0,
        K=np.eye(3),
        T_world_cam=np.eye(4),
        target_polygon=np.zeros((4, 2)),
        target_polygon_world=np.zeros((4, 3)),
        planned_path_world=pose,
        demo_config={"split": split, "tilt_deg": 3.0},
    )


def test_demo_file_has_the_robomimic_layout(tmp_path):
    path = tmp_path / "d.h5"
    write_demo_file(path, fake_demo(4), ROOT, n=3)
    with h5py.File(path, "r") as f:
        g = f["data/demo_4"]
        assert g.attrs["num_samples"] == 6 and g.attrs["split"] == "train"
        for key, dtype in (
            ("rgb", np.uint8),
            ("depth", np.float32),
            ("mask", np.uint8),
            ("pose", np.float32),
        ):
            assert g["obs"][key].dtype == dtype
        assert g["obs/rgb"].chunks == (1, 8, 10, 3) and g["obs/rgb"].compression == "gzip"
        pose = g["obs/pose"][()]
        assert np.all(pose[:, 3] > 0)  # made sign-continuous
        np.testing.assert_allclose(g["actions"][()], n_step_delta(pose, 3), atol=1e-7)
        assert g["actions"].attrs["action_horizon"] == 3
        assert f["data"].attrs["seed"] == 5
        assert [n.decode() for n in f["mask/train"][()]] == ["demo_4"]


def test_merge_joins_files_and_rebuilds_the_split_masks(tmp_path):
    parts = []
    for i, split in enumerate(["train", "test", "valid", "train"]):
        parts.append(tmp_path / f"p{i}.h5")
        write_demo_file(parts[-1], fake_demo(i, split=split), ROOT, n=3)
    counts = merge(parts, tmp_path / "all.h5")
    assert counts == {"train": 2, "valid": 1, "test": 1}
    assert demo_names(tmp_path / "all.h5", "train") == ["demo_0", "demo_3"]
    assert demo_names(tmp_path / "all.h5") == ["demo_0", "demo_1", "demo_2", "demo_3"]
    with h5py.File(tmp_path / "all.h5", "r") as f:
        assert f["data"].attrs["total"] == 24
        np.testing.assert_array_equal(f["data/demo_2/obs/rgb"][()], fake_demo(2).rgb)


def test_merge_refuses_duplicates_and_other_configs_and_writes_nothing(tmp_path):
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    write_demo_file(a, fake_demo(0), ROOT, n=3)
    write_demo_file(b, fake_demo(0), ROOT, n=3)
    out = tmp_path / "out.h5"
    with pytest.raises(ValueError, match="more than one input"):
        merge([a, b], out)
    assert not out.exists() and not list(tmp_path.glob(".out.h5*"))
    write_demo_file(b, fake_demo(1), {**ROOT, "seed": 6}, n=3)
    with pytest.raises(ValueError, match="another config"):
        merge([a, b], out)
    with pytest.raises(FileNotFoundError):
        merge([a, tmp_path / "missing.h5"], out)


def test_split_depends_only_on_seed_total_and_index_and_has_the_paper_proportions():
    splits = [split_of(i, 250, seed=1) for i in range(250)]
    assert [splits.count(s) for s in SPLITS] == [120, 40, 90]
    assert splits == [split_of(i, 250, seed=1) for i in range(250)]
    assert splits != [split_of(i, 250, seed=2) for i in range(250)]
    small = [split_of(i, 5, seed=0) for i in range(5)]
    assert all(s in small for s in SPLITS)
