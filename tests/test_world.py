"""SimWorld: depth against ray casts, the target mask's area, ray casts, standoff and
the probe axis' hit, reachability."""

import numpy as np
import pytest
from scipy.ndimage import binary_erosion

from gammapilot.contract.pose import pose_to_matrix, quat_angle
from gammapilot.sim_harness.camera import Camera
from gammapilot.sim_harness.errors import WorldError
from gammapilot.sim_harness.scenes import N_BUILTIN, builtin_scene
from gammapilot.sim_harness.surface import tip_pose_over_surface
from gammapilot.sim_harness.world import MAX_RAYS_PER_CALL, SimWorld, WorldConfig


def _config(cache, **kw):
    return WorldConfig(cache_dir=str(cache), robot_cache_dir=str(cache), **kw)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("scenes")


@pytest.fixture(scope="module")
def world(cache):
    with SimWorld(builtin_scene(1, cache), _config(cache)) as w:
        yield w


def _rays_through_pixels(world, cam, pixels):
    origin, dirs = cam.pixel_rays_world()
    d = dirs[pixels]
    return world.raycast(np.broadcast_to(origin, d.shape), origin + d)


def test_back_projected_depth_lies_on_the_mesh_within_1mm_at_10cm(world):
    cam = Camera.look_at([0.06, 0.03, 0.09], [0.0, 0.0, 0.01])  # ~10 cm, oblique
    f = world.render(cam)
    assert f.rgb.dtype == np.uint8 and f.rgb.shape == (128, 128, 3)
    assert f.depth.dtype == np.float32 and f.depth.shape == (128, 128)
    seen = f.tissue & (f.depth > 0)
    assert 0.08 < np.median(f.depth[seen]) < 0.13
    hits = _rays_through_pixels(world, cam, seen)
    inner = binary_erosion(seen, iterations=1)[seen]  # silhouette pixels mix two surfaces
    assert hits.hit[inner].all() and hits.hit.mean() > 0.99
    err = np.linalg.norm(cam.back_project(f.depth)[seen] - hits.position, axis=1)
    assert np.nanmax(err[inner & hits.hit]) < 1e-3
    assert np.nanmedian(err) < 5e-5
    # Depth is along the optical axis (camera z), not the ray length.
    z_ray = cam.world_to_cam(hits.position)[:, 2]
    assert np.nanmedian(np.abs(z_ray - f.depth[seen])) < 5e-5


def test_pixels_without_a_return_read_zero_depth(world):
    cam = Camera.look_at([0.0, 0.0, 0.4], [0.3, 0.0, 0.0], up=(1, 0, 0))  # looks past the patch
    f = world.render(cam)
    none = ~f.tissue & (f.depth == 0)
    assert none.sum() > 100 and (f.depth >= 0).all()
    assert np.all(f.rgb[none] < 40)  # dark background


def test_target_mask_area_matches_the_polygon_area(world):
    import shapely

    poly = shapely.Polygon([(-0.025, -0.02), (0.02, -0.03), (0.03, 0.015), (-0.01, 0.03)])
    cam = Camera.look_at([0.01, 0.0, 0.16], [0.0, 0.0, 0.0], up=(1, 0, 0), width=256, height=256)
    world.set_joints(np.array([1.2, 0.3, 0, -1.5, 0, 0.5, 0]))  # arm out of the view
    f = world.render(cam, polygon_xy=poly)
    assert f.mask.dtype == np.uint8 and f.mask.shape == (256, 256)
    # World x-y area of each pixel's footprint: |det d(x, y)/d(u, v)| from back-projection.
    P = cam.back_project(f.depth)
    dxu, dyu = np.gradient(P[..., 0], axis=1), np.gradient(P[..., 1], axis=1)
    dxv, dyv = np.gradient(P[..., 0], axis=0), np.gradient(P[..., 1], axis=0)
    px_area = np.abs(dxu * dyv - dxv * dyu)
    area = np.nansum(px_area[f.mask.astype(bool)])
    assert area == pytest.approx(poly.area, rel=0.01)  # measured: 0.03 %
    assert f.mask[~f.tissue].sum() == 0
    world.set_joints(world.kin.home_q)


def test_mask_ignores_robot_pixels_over_the_polygon(world):
    poly = [(-0.05, -0.05), (0.05, -0.05), (0.05, 0.05), (-0.05, 0.05)]
    world.set_joints(world.kin.home_q)  # probe above the patch centre
    cam = Camera.look_at([0.0, 0.0, 0.25], [0.0, 0.0, 0.0], up=(1, 0, 0))
    f = world.render(cam, polygon_xy=poly)
    robot = (f.depth > 0) & ~f.tissue
    assert robot.sum() > 20  # the probe is in view, over the polygon
    assert f.mask[robot].sum() == 0


def test_raycast_batches_beyond_pybullets_limit_and_gives_smooth_upward_normals(world):
    rng = np.random.default_rng(0)
    n = MAX_RAYS_PER_CALL + 3000
    xy = rng.uniform(-0.07, 0.07, (n, 2))
    hits = world.project_to_surface(xy)
    assert hits.hit.all()
    assert hits.position[:, :2] == pytest.approx(xy, abs=1e-9)
    assert np.linalg.norm(hits.normal, axis=1) == pytest.approx(1.0)
    assert (hits.normal[:, 2] > 0.5).all()
    miss = world.project_to_surface(np.array([[0.5, 0.5]]))
    assert not miss.hit[0] and np.isnan(miss.position).all()
    pts, _, hit = world.project_down(xy[:10])
    assert hit.all() and pts == pytest.approx(hits.position[:10])


def test_rays_without_normals_hit_the_same_and_standoff_reads_the_axis_hit(world):
    """normals=False (the safety clamps' rays) changes nothing but the normals, which it
    leaves NaN; standoff() is axis_hit's standoff, bit for bit."""
    rng = np.random.default_rng(3)
    xy = np.concatenate([rng.uniform(-0.07, 0.07, (50, 2)), [[0.5, 0.5]]])
    full, bare = world.project_to_surface(xy), world.project_to_surface(xy, normals=False)
    assert np.array_equal(full.hit, bare.hit) and not bare.hit[-1]
    assert full.position.tobytes() == bare.position.tobytes()
    assert full.distance.tobytes() == bare.distance.tobytes()
    assert np.isnan(bare.normal).all() and np.isfinite(full.normal[full.hit]).all()
    pts, nrm, hit = world.project_down(xy, normals=False)
    assert pts.tobytes() == full.position.tobytes() and np.isnan(nrm).all()
    for p in xy[:10]:
        hit = world.project_to_surface(p[None])
        for standoff in (0.03, -0.004):
            pose = tip_pose_over_surface(hit.position[0], hit.normal[0], standoff)
            pose[3:] = pose[3:] + rng.normal(0, 0.1, 4)  # tilted, so the axis is not vertical
            pose[3:] /= np.linalg.norm(pose[3:])
            a = world.axis_hit(pose).standoff_m
            assert world.standoff(pose) == a or (np.isnan(a) and np.isnan(world.standoff(pose)))


def test_raycast_ignores_the_robot(world):
    world.set_joints(world.kin.home_q)
    tip = pose_to_matrix(world.tip_pose())[:3, 3]
    hits = world.raycast(np.array([[tip[0], tip[1], 0.5]]), np.array([[tip[0], tip[1], -0.5]]))
    assert hits.hit[0] and hits.position[0, 2] < tip[2] - 0.01  # through the probe, on tissue


def test_standoff_is_3cm_when_placed_and_negative_inside_the_tissue(world):
    hit = world.project_to_surface(np.array([[0.01, -0.02]]))
    target = tip_pose_over_surface(hit.position[0], hit.normal[0], 0.03)
    r = world.kin.solve_ik(target).raise_for_status()
    world.set_joints(r.q)
    assert world.standoff() == pytest.approx(0.03, abs=5e-4)
    assert world.tissue_distance() > 0.01
    inside = tip_pose_over_surface(hit.position[0], hit.normal[0], -0.004)
    assert world.standoff(inside) == pytest.approx(-0.004, abs=5e-4)
    away = inside.copy()
    away[3:] = [1.0, 0.0, 0.0, 0.0]  # tip z along world +z: pointing up, away from the tissue
    away[2] = 0.3
    assert np.isnan(world.standoff(away))


def test_axis_hit_reads_standoff_hit_point_and_tilt_without_the_robot(world):
    hit = world.project_to_surface(np.array([[0.01, -0.02]]))
    over = tip_pose_over_surface(hit.position[0], hit.normal[0], 0.03)
    a = world.axis_hit(over)
    assert a.standoff_m == pytest.approx(0.03, abs=5e-4) and a.tilt_rad < np.radians(1)
    assert np.linalg.norm(a.position - hit.position[0]) < 1e-3
    away = over.copy()
    away[3:], away[2] = [1.0, 0.0, 0.0, 0.0], 0.3
    miss = world.axis_hit(away)
    assert np.isnan(miss.standoff_m) and np.isnan(miss.tilt_rad) and np.isnan(miss.position).all()


def test_tip_pose_in_pybullet_matches_pinocchio(world):
    rng = np.random.default_rng(3)
    for q in world.kin.random_configurations(20, rng):
        world.set_joints(q)
        assert world.joints() == pytest.approx(q)
        a, b = world.tip_pose(), world.kin.tip_pose(q)
        assert np.linalg.norm(a[:3] - b[:3]) < 1e-6 and quat_angle(a[3:], b[3:]) < 1e-5
    world.set_joints(world.kin.home_q)


def test_whole_patch_is_reachable_perpendicular_at_3cm_in_every_scene(cache):
    g = np.linspace(-0.073, 0.073, 7)  # corners and edges of the 15 x 15 cm patch included
    xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    rng = np.random.default_rng(5)
    xy = np.concatenate([xy, rng.uniform(-0.075, 0.075, (15, 2))])
    for i in range(N_BUILTIN):
        with SimWorld(builtin_scene(i, cache), _config(cache)) as w:
            pts, normals, hit = w.project_down(xy)
            assert hit.all()
            targets = tip_pose_over_surface(pts, normals, 0.03)
            failed = [tuple(xy[k]) for k, t in enumerate(targets) if not w.kin.solve_ik(t).ok]
            assert not failed, (i, failed)


def test_render_options_and_errors(world, cache):
    cam = world.default_camera()
    a = world.render(cam)
    b = world.render(cam, tint_rgb=(0.7, 0.7, 0.7))
    world.render(cam, tint_rgb=(1.0, 1.0, 1.0))
    t = a.tissue & b.tissue
    assert b.rgb[t].mean() < a.rgb[t].mean() - 10
    assert a.rgb[a.tissue].std() > 8  # textured, not a flat colour
    with pytest.raises(WorldError):
        world.set_joints(np.zeros(6))
    w = SimWorld(builtin_scene(0, cache), _config(cache))
    w.close()
    w.close()
    with pytest.raises(WorldError, match="closed"):
        w.joints()
    with pytest.raises(WorldError, match="renderer"):
        SimWorld(builtin_scene(0, cache), _config(cache, renderer="fancy"))


EGL_CHECK = """
import json, sys
import numpy as np
from gammapilot.sim_harness.camera import Camera
from gammapilot.sim_harness.errors import WorldError
from gammapilot.sim_harness.scenes import builtin_scene
from gammapilot.sim_harness.world import SimWorld, WorldConfig
cache = sys.argv[1]
try:
    w = SimWorld(builtin_scene(1, cache), WorldConfig(cache_dir=cache, robot_cache_dir=cache,
                                                      renderer="egl"))
except WorldError as e:
    print(json.dumps({"unavailable": str(e)}))
    raise SystemExit(0)
cam = Camera.look_at([0.06, 0.03, 0.09], [0.0, 0.0, 0.01])
f = w.render(cam)
o, d = cam.pixel_rays_world()
h = w.raycast(np.broadcast_to(o, (int(f.tissue.sum()), 3)), o + d[f.tissue])
e = np.linalg.norm(cam.back_project(f.depth)[f.tissue] - h.position, axis=1)
print(json.dumps({"tissue": float(f.tissue.mean()), "median": float(np.nanmedian(e)),
                  "p99": float(np.nanpercentile(e, 99))}))
"""


def test_the_rendered_tissue_is_coarser_and_the_same_picture(cache, world):
    from gammapilot.sim_harness.scenes import render_mesh

    scene = world.scene
    shown = render_mesh(scene, world.config.tissue_render_faces)
    assert shown != scene.obj_path and render_mesh(scene, None) == scene.obj_path
    import trimesh

    coarse = trimesh.load(shown, force="mesh", process=False)
    assert len(coarse.faces) <= world.config.tissue_render_faces < len(scene.mesh.faces)
    assert coarse.visual.uv is not None  # the texture still maps
    cam = Camera.look_at([0.06, 0.03, 0.09], [0.0, 0.0, 0.01])
    with SimWorld(scene, _config(cache, tissue_render_faces=None)) as full:
        a, b = world.render(cam), full.render(cam)
        both = a.tissue & b.tissue
        assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).mean() < 1.0  # of 255 levels
        assert np.abs(a.depth[both] - b.depth[both]).mean() < 1e-4  # 0.1 mm
        assert (a.tissue != b.tissue).mean() < 0.002
        # rays see the full mesh in both
        ray = (np.array([[0.0, 0.0, 0.2]]), np.array([[0.0, 0.0, -0.2]]))
        np.testing.assert_array_equal(world.raycast(*ray).position, full.raycast(*ray).position)


def test_a_users_mesh_renders_decimated_with_its_uvs(tmp_path):
    import trimesh

    from gammapilot.sim_harness.scenes import (
        UserMeshConfig,
        builtin_params,
        load_scene,
        render_mesh,
        tissue_mesh,
    )

    mesh, _ = tissue_mesh(builtin_params(0))
    path = tmp_path / "user.obj"
    mesh.export(path)
    scene = load_scene(UserMeshConfig(str(path)), tmp_path / "cache")
    shown = render_mesh(scene, 3000)
    coarse = trimesh.load(shown, force="mesh", process=False)
    assert len(coarse.faces) <= 3000 and coarse.visual.uv is not None
    assert render_mesh(scene, 3000) == shown  # written once, then reused


def test_egl_renderer_where_available_gives_the_same_geometry(cache):
    # A subprocess: a broken GL driver must not take the test session down with it.
    import json
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", EGL_CHECK, str(cache)], capture_output=True, text=True, timeout=120
    )
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    if out.returncode != 0 or not lines:
        pytest.skip(f"EGL check did not run (rc {out.returncode})")
    res = json.loads(lines[-1])
    if "unavailable" in res:
        pytest.skip(res["unavailable"])
    assert res["tissue"] > 0.5
    assert res["median"] < 5e-5 and res["p99"] < 1e-3


def test_frame_observation_passes_the_contract_validator(world):
    from gammapilot.contract.spec import PolicySpec, validate_observation

    world.set_joints(world.kin.home_q)
    cam = world.default_camera()
    f = world.render(cam, polygon_xy=[(-0.02, -0.02), (0.02, -0.02), (0.0, 0.02)])
    obs = f.observation(world.tip_pose())
    batched = validate_observation(obs, PolicySpec())
    assert batched["rgb"].shape == (1, 128, 128, 3)
    back = cam.pose_in_world(obs["pose"].astype(np.float64))
    assert np.linalg.norm(back[:3] - world.tip_pose()[:3]) < 1e-6  # float32 round trip
