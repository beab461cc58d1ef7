"""The user-mesh flags of generate / rollout / dagger: a mesh in millimetres becomes a scene the
dataset records in full, rollout and DAgger's harness rebuild it, bad input is one line."""

import dataclasses
import json

import h5py
import numpy as np
import pytest
import trimesh

import gammapilot
from gammapilot.sim_harness.collect import GeneratorConfig
from gammapilot.sim_harness.scenes import UserMeshConfig


def write_bumps(path, width_mm: float = 120.0, n: int = 25):
    """A bumpy heightfield `width_mm` wide, in millimetres (two lobes on a gentle dome)."""
    s = np.linspace(-width_mm / 2, width_mm / 2, n)
    X, Y = np.meshgrid(s, s)
    Z = (8 * np.exp(-((X - 15) ** 2 + (Y + 10) ** 2) / 1250)
         + 5 * np.exp(-((X + 20) ** 2 + (Y - 20) ** 2) / 800) - 0.002 * (X**2 + Y**2))
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                            np.stack([a, d, c], -1).reshape(-1, 3)])
    verts = np.stack([X.ravel(), Y.ravel(), Z.ravel() - Z.min()], axis=1)
    trimesh.Trimesh(verts, faces).export(path)
    return path


@pytest.fixture(scope="module", autouse=True)
def workdir(tmp_path_factory):
    """Run in a folder of our own: the scene cache (runs/scenes) gets a folder per mesh path."""
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path_factory.mktemp("cwd"))
        yield


@pytest.fixture(scope="module")
def mesh_dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mesh")
    mesh = write_bumps(tmp / "bumps.ply")
    data = tmp / "demos.h5"
    rc = gammapilot.main(["generate", "--mesh", str(mesh), "--scale", "0.001", "--n-demos", "2",
                          "--image-size", "32", "--workers", "1", "--preview", "0",
                          "--out", str(data)])
    assert rc == 0
    return mesh, data


def test_generate_records_the_mesh_scene_in_full(mesh_dataset):
    mesh, data = mesh_dataset
    with h5py.File(data, "r") as f:
        gen = GeneratorConfig.from_json(f["data"].attrs["generator_config"])
        scenes = sorted({f["data"][n].attrs["scene"] for n in f["data"]})
        env = json.loads(f["data"].attrs["env_args"])
    (spec,) = gen.scenes  # --mesh alone: only the user's mesh
    assert isinstance(spec, UserMeshConfig) and spec.path == str(mesh.resolve())
    assert spec.scale == 0.001 and spec.rotate_deg == (0.0, 0.0, 0.0) and len(spec.sha256) == 64
    assert hash(spec) == hash(UserMeshConfig.from_dict(dataclasses.asdict(spec)))
    assert scenes == ["bumps"] and env["env_kwargs"]["scenes"][0]["scale"] == 0.001


def test_rollout_runs_the_expert_on_the_same_mesh(mesh_dataset, capsys):
    mesh, _ = mesh_dataset
    rc = gammapilot.main(["rollout", "--policy", "expert", "--no-references", "--episodes", "1",
                          "--mesh", str(mesh), "--scale", "0.001", "--image-size", "32",
                          "--connect", "", "--no-images"])
    assert rc == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["scene"] == "bumps" and line["end_reason"] == "done" and line["contacts"] == 0


def test_rollout_stream_valid_draws_other_episodes_than_the_held_out_ones(capsys):
    lines = {}
    for stream in ("held_out", "valid"):
        rc = gammapilot.main(["rollout", "--policy", "expert", "--no-references", "--episodes",
                              "1", "--stream", stream, "--image-size", "32", "--connect", "",
                              "--no-images"])
        assert rc == 0
        lines[stream] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert lines["valid"]["stream"] == "valid" and lines["held_out"]["stream"] == "held_out"
    assert lines["valid"]["ticks"] != lines["held_out"]["ticks"]  # another draw of scene 0
    assert lines["valid"]["end_reason"] == "done"


def test_dagger_episodes_rebuild_the_datasets_mesh(mesh_dataset):
    from gammapilot.dagger.loop import _episode_setup
    from gammapilot.sim_harness.rollout import Harness, RolloutConfig
    from gammapilot.training.dataset import dataset_attrs

    _, data = mesh_dataset
    gen_json, train_scenes = _episode_setup(
        json.dumps(dataset_attrs(data)["generator_config"]), None, None)
    harness = Harness(GeneratorConfig.from_json(gen_json), RolloutConfig(telemetry_images=False))
    try:
        world, ep = harness.draw(0, stream="train")  # what a DAgger worker does first
    finally:
        harness.close()
    assert world.scene.name == ep.info["scene"] == "bumps" and train_scenes is None
    assert np.ptp(world.scene.bounds[:, 0]) == pytest.approx(0.12, rel=1e-3)  # mm -> m


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["generate", "--mesh", "{tmp}/missing.ply"], "mesh file not found"),
        (["generate", "--mesh", "{mm}"], "--scale 0.001 for millimetres"),
        (["generate", "--mesh", "{mm}", "--fit-size", "-1"], "fit_size_m must be positive"),
        (["generate", "--scenes", "0,7"], "built-in scenes are 0..4, got 7"),
        (["generate", "--mesh", "{mm}", "--mesh", "{mm}", "--scale", "0.001"], "both named"),
        (["rollout", "--policy", "expert", "--scale", "0.001"], "--scale given without --mesh"),
        (["rollout", "--policy", "expert", "--scene", "2", "--mesh", "{mm}"], "not both"),
        (["rollout", "--policy", "expert", "--scene", "{mm}"], "--fit-size"),
        (["dagger", "{data}", "--init", "{tmp}", "--mesh", "{mm}"], "--scale 0.001"),
    ],
)
def test_bad_scene_input_fails_in_one_line(tmp_path, capsys, argv, expected):
    mm = write_bumps(tmp_path / "mm.ply")  # millimetres
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "data.h5").write_bytes(b"")
    subs = {"{tmp}": str(tmp_path), "{mm}": str(mm), "{data}": str(tmp_path / "data.h5")}
    for k, v in subs.items():
        argv = [a.replace(k, v) for a in argv]
    if argv[0] != "rollout":
        argv += ["--out", str(tmp_path / "out")]
    assert gammapilot.main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err


@pytest.mark.parametrize("command", [["scene", "show"], ["generate"], ["rollout"],
                                     ["dagger", "d.h5", "--init", "run"]])
def test_every_command_that_builds_worlds_takes_the_same_mesh_flags(command):
    placement = ["--scale", "2", "--fit-size", "0.1", "--rotate-deg", "0,0,90",
                 "--offset", "0,0,0.01", "--max-faces", "100"]
    args = gammapilot.build_parser().parse_args([*command, "--mesh", "m.stl", *placement])
    assert (args.scale, args.fit_size, args.rotate_deg, args.max_faces) == (
        2.0, 0.1, (0.0, 0.0, 90.0), 100)
    assert args.mesh in ("m.stl", ["m.stl"])
