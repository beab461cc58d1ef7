"""Tissue scenes: built-in patches (size, relief, folds, texture, determinism) and user meshes."""

import numpy as np
import pytest
import trimesh
from PIL import Image

from gammapilot.sim_harness.errors import SceneError
from gammapilot.sim_harness.scenes import (
    N_BUILTIN,
    TissueParams,
    UserMeshConfig,
    builtin_scene,
    load_scene,
    scene_from_json,
    scene_name,
    scene_to_json,
    tissue_mesh,
    user_scene,
)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    cache = tmp_path_factory.mktemp("scenes")
    return [builtin_scene(i, cache) for i in range(N_BUILTIN)]


def test_builtin_scenes_are_15cm_patches_with_1_to_3cm_relief(scenes):
    for s in scenes:
        ext = np.ptp(s.mesh.vertices, axis=0)
        assert ext[0] == pytest.approx(0.15) and ext[1] == pytest.approx(0.15)
        assert 0.01 <= ext[2] <= 0.03, (s.name, ext[2])
        assert s.bounds[0, 2] == pytest.approx(0.0, abs=1e-9)


def test_builtin_relief_has_hills_and_folds_beyond_a_smooth_dome(scenes):
    from scipy.ndimage import maximum_filter, minimum_filter

    for s in scenes:
        x, y, z = s.mesh.vertices.T
        # Remove the best-fitting quadric (a plane, a dome or a saddle): what remains are the
        # lobes and folds, which must be a sizeable part of the relief and not a single bump.
        A = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], 1)
        r = (z - A @ np.linalg.lstsq(A, z, rcond=None)[0]).reshape(96, 96)
        assert np.ptp(r) > 0.3 * np.ptp(z), s.name
        interior = (slice(3, -3), slice(3, -3))
        extrema = (r == maximum_filter(r, size=7)) | (r == minimum_filter(r, size=7))
        assert extrema[interior].sum() >= 3, s.name
        tilt = np.degrees(np.arccos(np.clip(s.mesh.vertex_normals[:, 2], -1, 1)))
        assert 10.0 < np.percentile(tilt, 95) < 45.0, s.name  # curved, but a probe can follow
        assert tilt.max() < 50.0, s.name


def test_builtin_scenes_differ_from_each_other(scenes):
    zs = [s.mesh.vertices[:, 2] for s in scenes]
    for i in range(len(zs)):
        for j in range(i + 1, len(zs)):
            assert np.abs(zs[i] - zs[j]).max() > 0.005


def test_scene_files_are_obj_mtl_png_and_the_mtl_names_the_texture(scenes):
    for s in scenes:
        mtl = s.obj_path.with_suffix(".mtl")
        assert s.obj_path.exists() and mtl.exists() and s.texture_path.exists()
        assert f"map_Kd {s.texture_path.name}" in mtl.read_text()
        assert "mtllib tissue.mtl" in s.obj_path.read_text()[:200]


def test_texture_has_tissue_tones_fat_and_vessels_not_a_flat_colour(scenes):
    for s in scenes:
        img = np.asarray(Image.open(s.texture_path).convert("RGB")).astype(float)
        r, g, b = img[..., 0], img[..., 1], img[..., 2]
        std = img.reshape(-1, 3).std(axis=0)
        assert std[:2].min() > 12 and std.min() > 6, std
        fat = (r > 190) & (g > 150) & (b < 150)  # yellowish
        vessel = (r < 140) & (g < 60)  # dark red / purple
        assert fat.mean() > 0.01, s.name
        assert vessel.mean() > 0.002, s.name
        assert ((r > g + 40) & ~vessel).mean() > 0.4, s.name  # mostly red tissue


def test_same_seed_gives_the_same_files_bytes(tmp_path, scenes):
    again = builtin_scene(2, tmp_path)
    assert again.obj_path.read_bytes() == scenes[2].obj_path.read_bytes()
    assert again.texture_path.read_bytes() == scenes[2].texture_path.read_bytes()
    other_seed, _ = tissue_mesh(TissueParams(seed=999, resolution=24, texture_px=64))
    first, _ = tissue_mesh(TissueParams(seed=998, resolution=24, texture_px=64))
    assert not np.allclose(other_seed.vertices, first.vertices)


def test_builtin_index_out_of_range_is_a_scene_error(tmp_path):
    with pytest.raises(SceneError, match=r"0\.\.4"):
        builtin_scene(5, tmp_path)


def _bowl(n_sub: int = 3):
    m = trimesh.creation.icosphere(subdivisions=n_sub, radius=50.0)  # millimetres
    return m.slice_plane([0, 0, 0], [0, 0, -1])  # lower half: a bowl-shaped open surface


@pytest.mark.parametrize("suffix", [".stl", ".ply", ".glb", ".obj"])
def test_user_mesh_loads_in_each_format_scaled_and_centred(tmp_path, suffix):
    path = tmp_path / f"bowl{suffix}"
    _bowl().export(path)
    s = user_scene(
        UserMeshConfig(path=str(path), scale=0.001, offset_m=(0.0, 0.0, 0.01)), tmp_path / "cache"
    )
    lo, hi = s.bounds
    assert hi[0] - lo[0] == pytest.approx(0.1, rel=0.01)
    assert (lo[:2] + hi[:2]) / 2 == pytest.approx([0, 0], abs=1e-6)
    assert lo[2] == pytest.approx(0.01, abs=1e-6)
    assert s.obj_path.suffix == ".obj" and s.obj_path.exists()


def test_user_mesh_fit_size_and_rotation(tmp_path):
    path = tmp_path / "box.stl"
    trimesh.creation.box(extents=(2.0, 1.0, 0.5)).export(path)
    s = user_scene(
        UserMeshConfig(path=str(path), fit_size_m=0.15, rotate_deg=(0, 0, 90)), tmp_path / "c"
    )
    ext = np.ptp(s.mesh.vertices, axis=0)
    assert ext == pytest.approx([0.075, 0.15, 0.0375], rel=1e-6)


def test_user_mesh_texture_is_kept(tmp_path):
    mesh, _ = tissue_mesh(TissueParams(seed=3, resolution=16, texture_px=32))
    src = tmp_path / "src"
    src.mkdir()
    mesh.export(src / "patch.obj")
    s = user_scene(UserMeshConfig(path=str(src / "patch.obj")), tmp_path / "c")
    assert s.texture_path is not None and s.texture_path.exists()
    assert Image.open(s.texture_path).size == (32, 32)


def test_huge_user_mesh_is_simplified_to_the_face_budget(tmp_path):
    path = tmp_path / "dense.ply"
    _bowl(n_sub=6).export(path)  # ~41k faces
    s = user_scene(UserMeshConfig(path=str(path), scale=0.001, max_faces=5000), tmp_path / "c")
    assert 2000 < len(s.mesh.faces) <= 5000
    assert np.ptp(s.mesh.vertices[:, 0]) == pytest.approx(0.1, rel=0.02)


def test_bad_user_meshes_are_clear_scene_errors(tmp_path):
    with pytest.raises(SceneError, match="not found"):
        user_scene(UserMeshConfig(path=str(tmp_path / "missing.obj")), tmp_path)
    (tmp_path / "mesh.xyz").write_text("1 2 3\n")
    with pytest.raises(SceneError, match="unsupported"):
        user_scene(UserMeshConfig(path=str(tmp_path / "mesh.xyz")), tmp_path)
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(SceneError, match=r"no faces|no triangle"):
        user_scene(UserMeshConfig(path=str(tmp_path / "points.obj")), tmp_path)
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 0.1 0\nf 1 2 3\n")
    with pytest.raises(SceneError, match="NaN"):
        user_scene(UserMeshConfig(path=str(tmp_path / "nan.obj")), tmp_path)
    big = tmp_path / "big.stl"
    _bowl(1).export(big)  # 100 "m" across in the file's units
    with pytest.raises(SceneError, match="scale"):
        user_scene(UserMeshConfig(path=str(big)), tmp_path)
    (tmp_path / "garbage.glb").write_bytes(b"not a mesh at all")
    with pytest.raises(SceneError):
        user_scene(UserMeshConfig(path=str(tmp_path / "garbage.glb")), tmp_path)


def test_load_scene_takes_an_index_or_a_path(tmp_path, scenes):
    assert load_scene("1", tmp_path).name == "tissue_1"
    path = tmp_path / "bowl.stl"
    _bowl(2).export(path)
    with pytest.raises(SceneError, match="scale"):
        load_scene(str(path), tmp_path)  # millimetres without a scale: too large


def test_user_mesh_vertex_colours_become_its_base_colour(tmp_path):
    mesh = _bowl(2)
    mesh.visual.vertex_colors = np.tile([200, 100, 50, 255], (len(mesh.vertices), 1))
    path = tmp_path / "coloured.ply"
    mesh.export(path)
    cfg = UserMeshConfig(path=str(path), scale=0.001)
    s = user_scene(cfg, tmp_path / "c")
    assert s.texture_path is None
    assert s.base_rgba == pytest.approx((200 / 255, 100 / 255, 50 / 255, 1.0), abs=1e-3)
    again = user_scene(cfg, tmp_path / "c")  # from the cache
    assert again.base_rgba == s.base_rgba



def test_a_placed_mesh_goes_through_json_and_is_named_after_its_file():
    import json

    cfg = UserMeshConfig(path="/data/liver.ply", scale=0.001, rotate_deg=(90.0, 0.0, 0.0))
    back = scene_from_json(json.loads(json.dumps(scene_to_json(cfg))))
    assert back == cfg and hash(back) == hash(cfg) and isinstance(back.rotate_deg, tuple)
    assert scene_from_json(3) == 3 and scene_to_json(3) == 3
    assert [scene_name(s) for s in (cfg, 3, "2")] == ["liver", "tissue_3", "tissue_2"]


def test_a_recorded_mesh_that_changed_since_is_refused(tmp_path):
    import hashlib

    path = tmp_path / "bowl.stl"
    _bowl(2).export(path)
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    cfg = UserMeshConfig(path=str(path), scale=0.001, sha256=sha)
    assert user_scene(cfg, tmp_path / "c").name == "bowl"
    _bowl(3).export(path)
    with pytest.raises(SceneError, match="changed since"):
        user_scene(cfg, tmp_path / "c")
