"""`gammapilot dataset export|import|compare`: the demonstrations as a LeRobot v3.0 dataset.

Real demonstrations (the simulator's, with counts and sources) go out and come back: every array
and attribute equal but the camera's images, whose codec loss is measured; the layout is
LeRobot's (paths, info.json, episode ranges, stats). LeRobot's own reader is run on an export by
tests/test_lerobot_reader.py, in LeRobot's venv.
"""

from __future__ import annotations

import itertools
import json

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest

import gammapilot
from gammapilot.sim_harness.collect import GeneratorConfig
from gammapilot.sim_harness.generate import generate
from gammapilot.sim_harness.lerobot_format import (
    DEPTH,
    MASK,
    RGB,
    SIDECAR,
    ExportOptions,
    LeRobotFormatError,
    compare_datasets,
    export_lerobot,
    import_lerobot,
)
from tests.synthetic_h5 import write_synthetic

pytestmark = pytest.mark.usefixtures("in_sim_cache_dir")  # the sim's caches under tmp


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """Five real demonstrations at 64 x 64, counts and sources recorded."""
    out = tmp_path_factory.mktemp("lerobot") / "demos.h5"
    generate(GeneratorConfig(n_demos=5, scenes=(0, 3), image_height=64, image_width=64), out,
             workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def exported(demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot-out") / "probe_scan"
    summary = export_lerobot(demos, out)
    return out, summary


def test_the_round_trip_gives_every_array_back_but_the_camera_images_within_the_codec(
        demos, exported, tmp_path):
    out, summary = exported
    back = tmp_path / "back.h5"
    counts = import_lerobot(out, back)
    diffs, loss = compare_datasets(demos, back)
    assert diffs == []
    assert loss["psnr_db"] > 30  # AV1 at LeRobot's crf 30 on the simulator's tissue
    with h5py.File(demos) as a, h5py.File(back) as b:
        assert sum(counts.values()) == len(a["data"]) == summary.episodes
        name = sorted(a["data"])[0]
        assert np.array_equal(a["data"][name]["obs/counts"][()], b["data"][name]["obs/counts"][()])
        assert np.array_equal(a["data"][name]["sources/kind"][()],
                              b["data"][name]["sources/kind"][()])
        assert b["data"][name]["sources"].attrs["background_cps"] == \
            a["data"][name]["sources"].attrs["background_cps"]


def test_the_layout_is_lerobots_v3(demos, exported):
    out, summary = exported
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["total_frames"] == summary.frames and info["total_episodes"] == summary.episodes
    assert info["features"][RGB]["dtype"] == "video"
    assert info["features"][RGB]["info"]["video.codec"] == "av1"
    assert info["features"][MASK]["dtype"] == "image"
    assert info["features"][DEPTH]["shape"] == [1, 64, 64]
    assert (out / "data/chunk-000/file-000.parquet").is_file()
    assert (out / f"videos/{RGB}/chunk-000/file-000.mp4").is_file()
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    # episodes back to back: frames and video time contiguous, by split then index
    assert eps[0]["dataset_from_index"] == 0
    for a, b in itertools.pairwise(eps):
        assert b["dataset_from_index"] == a["dataset_to_index"]
        assert b[f"videos/{RGB}/from_timestamp"] == pytest.approx(a[f"videos/{RGB}/to_timestamp"])
    assert eps[-1]["dataset_to_index"] == summary.frames
    side = json.loads((out / SIDECAR).read_text())
    splits = [e["split"] for e in side["episodes"]]
    with h5py.File(demos) as f:
        for split, rng in info["splits"].items():
            lo, hi = map(int, rng.split(":"))
            assert set(splits[lo:hi]) == {split}
            assert hi - lo == len(f["mask"][split])
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    ts, fi = table.column("timestamp").to_numpy(), table.column("frame_index").to_numpy()
    assert np.allclose(ts, fi / 10.0)
    assert np.array_equal(table.column("index").to_numpy(), np.arange(summary.frames))


def test_stats_are_the_features_own(demos, exported):
    out, _ = exported
    stats = json.loads((out / "meta/stats.json").read_text())
    with h5py.File(demos) as f:
        groups = [f["data"][n] for n in f["data"]]
        pose = np.concatenate([g["obs/pose"][()] for g in groups]).astype(np.float64)
        rgb = np.concatenate([g["obs/rgb"][()] for g in groups]).astype(np.float64)
        depth = np.concatenate([g["obs/depth"][()] for g in groups]).astype(np.float64)
    assert np.allclose(stats["observation.state"]["mean"], pose.mean(axis=0), atol=1e-6)
    assert np.allclose(stats["observation.state"]["std"], pose.std(axis=0), atol=1e-6)
    assert np.allclose(stats["observation.state"]["min"], pose.min(axis=0))
    assert stats["observation.state"]["count"] == [len(pose)]
    # images per channel in [0, 1], shaped [C, 1, 1] as LeRobot's
    assert np.allclose(np.ravel(stats[RGB]["mean"]), rgb.mean(axis=(0, 1, 2)) / 255, atol=1e-6)
    assert np.shape(stats[RGB]["mean"]) == (3, 1, 1)
    assert np.allclose(np.ravel(stats[DEPTH]["max"]), depth.max())
    assert {"q01", "q10", "q50", "q90", "q99"} <= set(stats["action"])


@pytest.mark.parametrize("layout", ["tick+done", "delta+done"])
def test_an_action_with_the_stop_label_holds_the_chosen_delta_and_the_label_and_round_trips(
        demos, tmp_path, layout):
    from gammapilot.contract.pose import n_step_delta
    from gammapilot.contract.spec import DONE_WITHIN_M, remaining_path_m

    out = tmp_path / "lr"
    export_lerobot(demos, out, ExportOptions(action=layout))
    info = json.loads((out / "meta/info.json").read_text())
    assert info["features"]["action"]["shape"] == [8]
    assert info["features"]["action"]["names"][-1] == "done"
    assert ("action.delta" in info["features"]) == (layout == "tick+done")
    side = json.loads((out / SIDECAR).read_text())
    assert side["action"] == layout
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    action = np.stack(table.column("action").to_numpy(zero_copy_only=False))
    with h5py.File(demos) as f:
        g = f["data"][side["episodes"][0]["name"]]
        n, pose = len(g["obs/pose"]), g["obs/pose"][()].astype(np.float64)
        done = remaining_path_m(pose[:, :3]) < DONE_WITHIN_M
        want = (n_step_delta(pose, 1) if layout == "tick+done" else g["actions"][()])
    assert np.array_equal(action[:n, :7], np.float32(want))
    assert np.array_equal(action[:n, 7], done.astype(np.float32))
    assert 0 < action[:n, 7].sum() < n  # the scan's last stretch, not all of it
    assert np.array_equal(table.column("action.done").to_numpy()[:n], done.astype(np.float32))
    import_lerobot(out, tmp_path / "back.h5")
    assert compare_datasets(demos, tmp_path / "back.h5")[0] == []


def test_small_file_sizes_split_data_and_video_into_files_and_still_round_trip(demos, tmp_path):
    out = tmp_path / "many"
    export_lerobot(demos, out, ExportOptions(data_file_mb=0.05, video_file_mb=0.01))
    assert len(list((out / "data/chunk-000").glob("*.parquet"))) > 1
    assert len(list((out / f"videos/{RGB}/chunk-000").glob("*.mp4"))) > 1
    import_lerobot(out, tmp_path / "back.h5")
    assert compare_datasets(demos, tmp_path / "back.h5")[0] == []


def test_an_export_of_some_splits_holds_those_and_compares_as_a_subset(tmp_path):
    src = write_synthetic(tmp_path / "s.h5", n_demos=8, steps=6, size=32, seed=3)
    out = tmp_path / "valid"
    s = export_lerobot(src, out, ExportOptions(splits=("valid", "test")))
    assert list(s.splits) == ["valid", "test"]
    import_lerobot(out, tmp_path / "back.h5")
    diffs, _ = compare_datasets(src, tmp_path / "back.h5", subset=True)
    assert diffs == []
    assert compare_datasets(src, tmp_path / "back.h5")[0]  # ... and not the whole set


def test_compare_names_what_differs(tmp_path):
    a = write_synthetic(tmp_path / "a.h5", n_demos=4, steps=5, size=16, seed=4)
    b = write_synthetic(tmp_path / "b.h5", n_demos=4, steps=5, size=16, seed=4)
    assert compare_datasets(a, b)[0] == []
    with h5py.File(b, "r+") as f:
        f["data/demo_1/obs/depth"][0, 0, 0] += 1e-3
        f["data/demo_2"].attrs["scene"] = "elsewhere"
    paths = {d.path for d in compare_datasets(a, b)[0]}
    assert paths == {"data/demo_1/obs/depth", "data/demo_2@scene"}


def test_bad_input_is_refused_by_name_and_leaves_nothing(tmp_path):
    src = write_synthetic(tmp_path / "s.h5", n_demos=3, steps=4, size=16, seed=5)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("mine")
    with pytest.raises(LeRobotFormatError, match="exists and is not an empty folder"):
        export_lerobot(src, busy)
    assert [p.name for p in busy.iterdir()] == ["keep.txt"]
    with h5py.File(src, "r+") as f:
        f["data/demo_0/obs/mask"][0, 0, 0] = 7
    with pytest.raises(LeRobotFormatError, match="obs/mask holds values above 1"):
        export_lerobot(src, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    plain = tmp_path / "plain"
    export_lerobot(write_synthetic(tmp_path / "t.h5", n_demos=3, steps=4, size=16, seed=6),
                   plain)
    side = json.loads((plain / SIDECAR).read_text())
    (plain / SIDECAR).write_text(json.dumps({**side, "action": "joints"}))
    with pytest.raises(LeRobotFormatError, match="names the action 'joints'"):
        import_lerobot(plain, tmp_path / "x.h5")
    with pytest.raises(ValueError, match="action: one of delta, tick"):
        ExportOptions(action="joints")
    (plain / SIDECAR).unlink()
    with pytest.raises(LeRobotFormatError, match=r"meta/gammapilot\.json"):
        import_lerobot(plain, tmp_path / "x.h5")
    assert not (tmp_path / "x.h5").exists()


def test_cli_export_prints_sizes_and_the_round_trip(demos, tmp_path, capsys):
    code = gammapilot.main(["dataset", "export", str(demos), "--out", str(tmp_path / "d"),
                            "--quiet"])
    out = capsys.readouterr().out
    assert code == 0
    assert "against the HDF5's" in out and "PSNR" in out
    assert "every other array and attribute equal" in out
    assert gammapilot.main(["dataset", "import", str(tmp_path / "d"), "--out",
                            str(tmp_path / "b.h5"), "--quiet"]) == 0
    assert gammapilot.main(["dataset", "compare", str(demos), str(tmp_path / "b.h5")]) == 0


def test_a_dagger_set_without_joints_and_time_round_trips_with_its_own_arrays(tmp_path):
    src = write_synthetic(tmp_path / "d.h5", n_demos=4, steps=6, size=16, seed=7)
    with h5py.File(src, "r+") as f:  # as dagger.py aggregates: no joints or time, one split
        for name in f["data"]:
            g = f["data"][name]
            del g["obs/joints"], g["obs/time"]
            g.create_dataset("dones", data=np.arange(6) > 3)
            g.create_dataset("executed", data=np.array([b"policy", b"expert"] * 3, "S6"))
        del f["mask/valid"], f["mask/test"], f["mask/train"]
        f["mask/train"] = np.array([n.encode() for n in sorted(f["data"])], "S")
    out = tmp_path / "lr"
    export_lerobot(src, out)
    info = json.loads((out / "meta/info.json").read_text())
    assert "observation.joints" not in info["features"] and info["splits"] == {"train": "0:4"}
    done = pq.read_table(out / "data/chunk-000/file-000.parquet").column("action.done")
    assert np.array_equal(done.to_numpy()[:6], np.float32(np.arange(6) > 3))  # its own dones
    import_lerobot(out, tmp_path / "back.h5")
    assert compare_datasets(src, tmp_path / "back.h5")[0] == []
    with h5py.File(src, "r+") as f:  # one episode with joints, the others without: refused
        f["data/demo_2/obs/joints"] = np.zeros((6, 7))
    with pytest.raises(LeRobotFormatError, match="one feature set for every episode"):
        export_lerobot(src, tmp_path / "lr2")
