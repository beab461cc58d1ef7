"""gammapilot generate end to end at a small size: layout, geometry of the recorded scans,
determinism across workers and shards, resumption."""

import dataclasses
import json

import h5py
import numpy as np
import pytest

import gammapilot
from gammapilot.contract.pose import change_frame, quat_angle, quat_rotate
from gammapilot.sim_harness.collect import GeneratorConfig, collect_demo
from gammapilot.sim_harness.dataset import demo_names, merge
from gammapilot.sim_harness.generate import format_stats, generate, part_path, stats_path

SMALL = GeneratorConfig(n_demos=3, scenes=(0, 2), image_height=32, image_width=32)
pytestmark = pytest.mark.usefixtures("in_sim_cache_dir")  # caches under tmp, not runs/


def contents(path):
    """Every dataset's bytes and every attribute, by name: the content, not the file bytes."""
    out = {}
    with h5py.File(path, "r") as f:

        def visit(name, obj):
            attrs = {
                k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in obj.attrs.items()
            }
            data = obj[()].tobytes() if isinstance(obj, h5py.Dataset) else None
            out[name] = (str(attrs), data)

        f.visititems(visit)
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen") / "demos.h5"
    stats = generate(SMALL, out, workers=1, progress=False)
    return out, stats


def test_layout_opens_with_plain_h5py(dataset):
    path, stats = dataset
    with h5py.File(path, "r") as f:
        assert f["data"].attrs["action_horizon"] == 10
        assert json.loads(f["data"].attrs["generator_config"])["n_demos"] == 3
        g = f["data/demo_0"]
        t = g.attrs["num_samples"]
        assert g["obs/rgb"].shape == (t, 32, 32, 3) and g["obs/rgb"].dtype == np.uint8
        assert g["obs/depth"].shape == (t, 32, 32) and g["obs/mask"].dtype == np.uint8
        assert g["actions"].shape == (t, 7) and g["camera/K"].shape == (3, 3)
        assert set(np.unique(g["obs/mask"][()])) <= {0, 1} and g["obs/mask"][()].any()
        assert sum(len(f["mask"][s]) for s in ("train", "valid", "test")) == 3
    assert stats["demonstrations"] == 3
    saved = json.loads(stats_path(path).read_text())
    assert saved["trajectory_length_cm"]["paper"] == [2.64, 4.82, 9.12]


def test_camera_frame_poses_agree_with_world_poses(dataset):
    path, _ = dataset
    with h5py.File(path, "r") as f:
        for name in f["data"]:
            g = f["data"][name]
            T_world_cam = g["camera/T_world_cam"][()]
            back = change_frame(g["obs/pose"][()].astype(np.float64), T_world_cam)
            world = g["obs/pose_world"][()]
            assert np.abs(back[:, :3] - world[:, :3]).max() < 1e-6
            assert quat_angle(back[:, 3:], world[:, 3:]).max() < 1e-3


def test_planned_tip_holds_3cm_and_is_perpendicular(dataset):
    from gammapilot.sim_harness.world import SimWorld

    path, _ = dataset
    with h5py.File(path, "r") as f:
        g = f["data/demo_0"]
        planned = g["planned_path_world"][()]
        executed = g["obs/pose_world"][()]
    with SimWorld(0) as world:
        axis = quat_rotate(planned[:, 3:], np.array([0.0, 0.0, 1.0]))
        hits = world.raycast(planned[:, :3], planned[:, :3] + 0.1 * axis)
        assert hits.hit.all()
        assert np.abs(hits.distance - 0.03).max() < 1e-3
        tilt = np.degrees(np.arccos(np.clip(np.sum(-axis * hits.normal, axis=1), -1, 1)))
        assert tilt.max() < 1.0, tilt.max()
    # The robot executed the plan (IK to 0.5 mm).
    assert np.linalg.norm(executed[:, :3] - planned[:, :3], axis=1).max() < 5e-4


def test_same_content_with_one_and_two_workers(dataset, tmp_path):
    path, _ = dataset
    two = tmp_path / "two.h5"
    generate(SMALL, two, workers=2, progress=False)
    assert contents(two) == contents(path)


def test_shards_merged_equal_the_single_run(dataset, tmp_path):
    path, _ = dataset
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    generate(SMALL, a, shard=(0, 2), progress=False)
    generate(SMALL, b, shard=(1, 2), progress=False)
    assert demo_names(a) == ["demo_0", "demo_2"] and demo_names(b) == ["demo_1"]
    merged = tmp_path / "merged.h5"
    merge([a, b], merged)
    assert contents(merged) == contents(path)


def test_splits_make_the_same_demonstrations_of_those_splits_and_no_others(dataset, tmp_path):
    path, _ = dataset
    cfg = dataclasses.replace(SMALL, splits=("train", "valid"))
    some = tmp_path / "some.h5"
    stats = generate(cfg, some, progress=False)
    assert stats["splits"] == {"train": 1, "valid": 1, "test": 0}
    full = {n: split for split in ("train", "valid", "test") for n in demo_names(path, split)}
    kept = demo_names(some)
    assert sorted(full[n] for n in kept) == ["train", "valid"] and demo_names(some, "test") == []
    mine, theirs = contents(some), contents(path)
    for name in kept:  # each kept demonstration bit for bit the full draw's
        prefix = f"data/{name}"
        assert {k: v for k, v in mine.items() if k.startswith(prefix)} == {
            k: v for k, v in theirs.items() if k.startswith(prefix)}
    with h5py.File(some) as f:
        assert json.loads(f["data"].attrs["generator_config"])["splits"] == ["train", "valid"]
    with h5py.File(path) as f:  # a config of every split records none (older datasets' text)
        assert "splits" not in json.loads(f["data"].attrs["generator_config"])
    assert GeneratorConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError, match="splits: distinct names from train, valid, test"):
        GeneratorConfig(splits=("train", "tset"))


def test_a_killed_run_resumes_from_the_demonstrations_it_finished(dataset, tmp_path):
    path, _ = dataset
    out = tmp_path / "resumed.h5"
    cfg_file = part_path(out, 0).parent / "generator_config.json"
    # What a kill after one demonstration leaves: one whole part and the config.
    generate(SMALL, out, keep_parts=True, progress=False)
    for i in (1, 2):
        part_path(out, i).unlink()
    out.unlink()
    mtime = part_path(out, 0).stat().st_mtime_ns
    assert cfg_file.exists()
    generate(SMALL, out, keep_parts=True, progress=False)
    assert part_path(out, 0).stat().st_mtime_ns == mtime  # reused, not made again
    assert contents(out) == contents(path)
    generate(SMALL, out, progress=False)  # everything there: merge only, then tidy up
    assert not part_path(out, 0).parent.exists()


def test_resuming_with_another_config_is_refused(tmp_path):
    out = tmp_path / "x.h5"
    part_path(out, 0).parent.mkdir(parents=True)
    (part_path(out, 0).parent / "generator_config.json").write_text("{}")
    part_path(out, 0).write_bytes(b"a demonstration of that other config")
    with pytest.raises(ValueError, match="holds 1 demonstrations of another config"):
        generate(SMALL, out, progress=False)


def test_a_parts_folder_without_demonstrations_does_not_block_another_config(tmp_path):
    out = tmp_path / "x.h5"
    part_path(out, 0).parent.mkdir(parents=True)
    (part_path(out, 0).parent / "generator_config.json").write_text("{}")
    stats = generate(dataclasses.replace(SMALL, n_demos=1), out, progress=False)
    assert stats["demonstrations"] == 1 and not part_path(out, 0).parent.exists()


def test_a_generate_that_fails_before_any_demonstration_leaves_no_parts(tmp_path):
    out = tmp_path / "x.h5"
    with pytest.raises(ValueError, match="image size"):
        generate(dataclasses.replace(SMALL, image_height=0, image_width=0), out, progress=False)
    assert not part_path(out, 0).parent.exists() and not out.exists()


def test_merge_of_shards_refuses_a_missing_shard_by_name(tmp_path):
    shards = []
    for i in (0, 2):
        shards.append(tmp_path / f"s{i}.h5")
        generate(SMALL, shards[-1], shard=(i, 3), progress=False)
    out = tmp_path / "partial.h5"
    with pytest.raises(ValueError, match=r"incomplete: shard 1/3 missing \(1 of 3 demo"):
        merge(shards, out)
    assert not out.exists()


def test_a_demonstration_records_the_same_frames_whatever_its_worker_made_before():
    # pybullet's renderer remembers its last call: without SimWorld.reset_renderer a scan's
    # pixels could differ by one level after another scan of the same scene (a pool's workers
    # take demonstrations in no fixed order)
    # (demonstration 28 of the shipped recipe's draw after 23, both of scene 3: 70 of its
    # frames had a pixel one level off without the reset)
    cfg = GeneratorConfig(n_demos=1000)
    alone, _ = collect_demo(28, cfg, {})
    cache = {}
    collect_demo(23, cfg, cache)
    after, _ = collect_demo(28, cfg, cache)
    assert np.array_equal(alone.pose_world, after.pose_world)
    assert np.array_equal(alone.rgb, after.rgb)


def test_with_refine_the_expert_looks_again_after_its_raster_and_records_it():
    from gammapilot.sim_harness.refine import RefineConfig

    plain = GeneratorConfig(n_demos=20, image_height=32, image_width=32)
    assert "refine" not in plain.to_json()  # the datasets made before it keep their config
    cfg = dataclasses.replace(plain, refine=RefineConfig(move="cross"))
    assert GeneratorConfig.from_json(cfg.to_json()) == cfg
    assert "reaches_m" not in cfg.to_json()  # the gain planner's settings: only with it
    gain = dataclasses.replace(plain, refine=RefineConfig(move="gain", reaches_m=(0.02, 0.03)))
    assert GeneratorConfig.from_json(gain.to_json()) == gain
    raster, _ = collect_demo(2, plain, {})
    demo, info = collect_demo(2, cfg, {})
    assert info["refine"] == "planned" and info["refine_moves"] == 1
    n = info["raster_ticks"]
    assert n == len(raster.time_s) < len(demo.time_s) == len(demo.rgb) == len(demo.counts)
    # the raster is the plain demonstration's, tick for tick; then the pass over the tissue
    assert np.array_equal(demo.pose_world[:n], raster.pose_world)
    assert np.array_equal(demo.rgb[:n], raster.rgb)
    assert np.all(np.diff(demo.time_s) > 0)
    assert np.ptp(demo.planned_path_world[n:, :2], axis=0).max() > 0.02


def test_unexecutable_draws_are_rejected_and_counted():
    # Large areas near the patch edge: many draws leave the tissue and are drawn again.
    cfg = dataclasses.replace(
        SMALL,
        edge_margin_m=0.01,
        target=dataclasses.replace(SMALL.target, sigma_m=0.03),
    )
    rejected = {}
    for i in range(3):
        _, info = collect_demo(i, cfg, {})
        for k, v in info["rejected"].items():
            rejected[k] = rejected.get(k, 0) + v
    assert rejected.get("off_tissue", 0) > 0


def test_cli_generate_then_merge(tmp_path, capsys):
    a = tmp_path / "s0.h5"
    b = tmp_path / "s1.h5"
    common = ["--n-demos", "2", "--scenes", "1", "--image-size", "24", "--preview", "1"]
    assert gammapilot.main(["generate", *common, "--shard", "0/2", "--out", str(a)]) == 0
    assert (tmp_path / "s0.preview.png").stat().st_size > 1000
    assert gammapilot.main(["generate", *common, "--shard", "1/2", "--out", str(b)]) == 0
    out = capsys.readouterr().out
    assert "trajectory length [cm] paper" in out
    assert (
        gammapilot.main(["generate", "merge", str(a), str(b), "--out", str(tmp_path / "m.h5")]) == 0
    )
    assert demo_names(tmp_path / "m.h5") == ["demo_0", "demo_1"]


def test_cli_rejects_a_bad_shard():
    assert gammapilot.main(["generate", "--shard", "3/2"]) == 1


def test_visible_target_estimate_matches_the_rendered_mask_when_nothing_is_in_front():
    from gammapilot.sim_harness.collect import sample_episode, visible_pixels, world_for

    gen = dataclasses.replace(SMALL, image_height=96, image_width=96)
    world = world_for(0, {})
    ep = sample_episode(world, np.random.default_rng([0, 3]), gen)
    world.set_joints(world.kin.home_q)  # the arm folded away, far from the target area
    frame = world.render(ep.camera, ep.polygon, ep.light, ep.tint_rgb)
    assert frame.mask.sum() == pytest.approx(visible_pixels(ep), rel=0.15)


def test_the_quartile_table_has_its_columns_aligned():
    q = {"ours": [1.234, 2.5, 10.0], "paper": [2.64, 4.82, 9.12]}
    table = format_stats({"demonstrations": 2, "ticks": 9, "rejected": {},
                          "trajectory_length_cm": q, "coverage_area_cm2": q})
    header, *rows = table.splitlines()[1:]
    assert len(rows) == 4 and {len(r) for r in rows} == {len(header)}
    assert [r.index("2.50") for r in rows[::2]] == [header.index("median") + 2] * 2


def test_demonstrations_record_their_sources_and_counts(dataset):
    path, _ = dataset
    with h5py.File(path, "r") as f:
        for name in f["data"]:
            g = f["data"][name]
            counts = g["obs/counts"][()]
            assert counts.dtype == np.int64 and counts.shape == (g.attrs["num_samples"],)
            assert counts.min() >= 0 and counts.sum() > 0  # the background alone counts
            src = g["sources"]
            kinds = [k.decode() for k in src["kind"][()]]
            assert kinds.count("injection") <= 1 and kinds.count("node") <= 3
            assert src["position_world"].shape == (len(kinds), 3)
            recorded = json.loads(g.attrs["demo_config"])["sources"]
            assert np.allclose(recorded["position_world"], src["position_world"][()], atol=1e-6)


def test_with_posterior_each_tick_records_what_the_counts_so_far_say(tmp_path):
    from gammapilot.sim_harness.radiotracer import RadiationConfig

    plain = GeneratorConfig(n_demos=4, scenes=(1,), image_height=24, image_width=24)
    assert "posterior" not in plain.to_json()  # the datasets made before it keep their config
    cfg = dataclasses.replace(plain, posterior=True)
    assert GeneratorConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError, match="posterior: it is made from the counts"):
        dataclasses.replace(plain, posterior=True, radiation=RadiationConfig(counts=False))
    out = tmp_path / "p.h5"
    assert gammapilot.main(["generate", "--n-demos", "4", "--scenes", "1", "--image-size", "24",
                            "--preview", "0", "--posterior", "--out", str(out)]) == 0
    checked = 0
    with h5py.File(out, "r") as f:
        for name in demo_names(out):
            obs = f[f"data/{name}/obs"]
            t = len(obs["counts"])
            p, mean, spread = (obs[k][()] for k in ("posterior_p", "posterior_mean_world",
                                                    "posterior_spread_m"))
            assert p.shape == (t,) and mean.shape == (t, 3) and spread.shape == (t,)
            assert np.all((p >= 0) & (p <= 1)) and np.all(spread >= 0)
            src = f[f"data/{name}/sources"]
            kinds = [k.decode() for k in src["kind"][()]]
            nodes = [i for i, k in enumerate(kinds) if k == "node"]
            bright = [i for i in nodes if src["activity_mbq"][i] >= 1.0
                      and src["depth_m"][i] <= 0.02]
            if bright:  # a detectable node under the area: the posterior finds it by the end
                assert p[-1] > 0.95
                d = np.linalg.norm(src["position_world"][()][bright, :2] - mean[-1, :2], axis=1)
                assert d.min() < 0.01, d
                checked += 1
    assert checked >= 1  # demo_2 holds a 1.4 MBq node 0.7 cm deep
    assert gammapilot.main(["generate", "--n-demos", "1", "--posterior", "--no-counts",
                            "--out", str(tmp_path / "q.h5")]) == 1
