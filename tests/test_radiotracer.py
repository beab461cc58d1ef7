"""The radiotracer and the probe's counts against the analytic cases: inverse square, the
half-value layer through a ray-cast flat tissue, the angular FWHM, a source behind the shield,
Poisson mean and variance; sources drawn within their ranges and reproducible from the seed."""

import math

import numpy as np
import pytest
from shapely.geometry import Polygon

from gammapilot.contract.gamma import ProbeModel, decay_factor, half_value_layer_m, probe_axis
from gammapilot.sim_harness.radiotracer import (
    INJECTION,
    NODE,
    ProbeCounter,
    RadiationConfig,
    SourceConfig,
    Sources,
    draw_sources,
    tissue_path_m,
)
from gammapilot.sim_harness.scenes import UserMeshConfig
from gammapilot.sim_harness.surface import tip_pose_over_surface

pytestmark = pytest.mark.usefixtures("in_sim_cache_dir")
PROBE = ProbeModel()
DOWN = np.array([[0.0, 0.0, -1.0]])


def test_rate_falls_with_the_inverse_square_of_the_distance_from_the_face():
    src = np.zeros((1, 3))
    faces = np.array([[0, 0, 0.02], [0, 0, 0.04], [0, 0, 0.08]])
    rate = PROBE.unit_rate_cps(faces, np.repeat(DOWN, 3, 0), src)[:, 0]
    assert rate[0] / rate[1] == pytest.approx(4.0, rel=1e-12)
    assert rate[1] / rate[2] == pytest.approx(4.0, rel=1e-12)
    # the sensitivity is the rate on the axis at the reference distance
    at_r0 = PROBE.unit_rate_cps([[0, 0, PROBE.reference_distance_m]], DOWN, src)[0, 0]
    assert at_r0 == pytest.approx(PROBE.sensitivity_cps_per_mbq)


def test_half_value_layer_of_tissue_halves_the_rate():
    hvl = half_value_layer_m(PROBE.mu_per_m)
    assert hvl == pytest.approx(0.0462, abs=2e-4)  # mu 0.15 /cm at 140 keV
    face, src = [[0, 0, 0.05]], np.zeros((1, 3))
    air = PROBE.unit_rate_cps(face, DOWN, src, 0.0)[0, 0]
    assert PROBE.unit_rate_cps(face, DOWN, src, hvl)[0, 0] / air == pytest.approx(0.5)
    assert PROBE.unit_rate_cps(face, DOWN, src, 2 * hvl)[0, 0] / air == pytest.approx(0.25)


def test_angular_response_is_half_at_half_the_fwhm_and_one_on_the_axis():
    half = math.radians(PROBE.fwhm_deg / 2)
    g = PROBE.angular_response(np.cos([0.0, half, -half, math.radians(PROBE.fwhm_deg)]))
    assert g[0] == pytest.approx(1.0)
    assert g[1] == pytest.approx(0.5) and g[2] == pytest.approx(0.5)
    assert g[3] == pytest.approx(1 / 16)  # Gaussian: exp(-4 ln 2) at the full width
    # the rate off the axis at the same distance follows it
    r = 0.05
    faces = np.array([[0, 0, r], [r * math.sin(half), 0, r * math.cos(half)]])
    rate = PROBE.unit_rate_cps(faces, np.repeat(DOWN, 2, 0), np.zeros((1, 3)))[:, 0]
    assert rate[1] / rate[0] == pytest.approx(0.5)


def test_a_distant_source_behind_the_shield_is_seen_only_through_its_transmission():
    src = np.zeros((1, 3))
    front = PROBE.unit_rate_cps([[0, 0, 0.3]], DOWN, src)[0, 0]
    behind = PROBE.unit_rate_cps([[0, 0, -0.3]], DOWN, src)[0, 0]  # the face looks away
    side = PROBE.unit_rate_cps([[0.3, 0, 0]], DOWN, src)[0, 0]  # 90 deg off the axis
    assert behind / front == pytest.approx(PROBE.shield_transmission)
    assert side / front == pytest.approx(PROBE.shield_transmission)


def test_background_of_a_uniform_half_space_does_not_depend_on_the_standoff():
    b = PROBE.background_cps(100.0)  # 100 MBq/m^3
    omega = PROBE.effective_solid_angle_sr()
    sigma = math.radians(PROBE.fwhm_deg) / math.sqrt(8 * math.log(2))
    assert omega == pytest.approx(2 * math.pi * sigma**2, rel=0.05)  # small-angle Gaussian
    # a sum over rings (rho, depth) of the half-space below faces at 1 and 3 cm: the same
    step = 0.002
    rho, depth = np.meshgrid(np.arange(0, 0.6, step) + step / 2,
                             np.arange(0, 0.5, step) + step / 2, indexing="ij")
    vox = np.stack([rho.ravel(), np.zeros(rho.size), -depth.ravel()], 1)
    volume = 2 * math.pi * rho.ravel() * step**2
    for h in (0.01, 0.03):
        face = np.array([[0, 0, h]])
        r = np.linalg.norm(vox - face, axis=1)
        tissue = depth.ravel() * r / (h + depth.ravel())  # the line's stretch below z = 0
        unit = PROBE.unit_rate_cps(face, DOWN, vox, tissue[None])[0]
        assert (unit * volume).sum() * 100.0 == pytest.approx(b, rel=0.03)


def test_decay_halves_the_activity_in_one_half_life():
    assert decay_factor(6.01 * 3600) == pytest.approx(0.5)


def test_probe_axis_of_a_perpendicular_pose_is_the_inward_normal():
    n = np.array([0.3, -0.2, 0.9])
    n /= np.linalg.norm(n)
    pose = tip_pose_over_surface(np.zeros(3), n, 0.03)
    assert np.allclose(probe_axis(pose), -n)


@pytest.fixture(scope="module")
def flat_world(in_sim_cache_dir):
    """A flat 20 x 20 cm tissue at z = 0 (a user mesh)."""
    from gammapilot.sim_harness.world import SimWorld

    path = in_sim_cache_dir / "flat.obj"
    path.write_text("v -0.1 -0.1 0\nv 0.1 -0.1 0\nv 0.1 0.1 0\nv -0.1 0.1 0\nf 1 2 3\nf 1 3 4\n")
    with SimWorld(UserMeshConfig(path=str(path), center=False)) as w:
        yield w


def test_the_tissue_path_is_ray_cast_through_the_mesh(flat_world):
    src = np.array([[0.0, 0.0, -0.02], [0.01, 0.0, -0.01]])
    faces = np.array([[0.0, 0.0, 0.03], [0.03, 0.0, 0.03], [0.0, 0.0, -0.005]])
    path = tissue_path_m(flat_world, src, faces)
    assert path[0, 0] == pytest.approx(0.02, abs=1e-6)  # straight up: the depth
    slant = np.hypot(0.03, 0.05) * 0.02 / 0.05  # oblique: depth / cos
    assert path[1, 0] == pytest.approx(slant, abs=1e-6)
    assert path[2, 0] == pytest.approx(0.015, abs=1e-6)  # a point inside: all of it
    # a half-value layer deeper halves the counted rate (same face-source distance)
    hvl = half_value_layer_m(PROBE.mu_per_m)
    face = np.array([[0.0, 0.0, 0.06]])
    pair = np.array([[0.0, 0.0, -0.01], [0.0, 0.0, -0.01 - hvl]])
    sources = _sources(pair, [1.0, 1.0])
    counter = ProbeCounter(flat_world, sources, PROBE, 10.0, np.random.default_rng(0))
    unit = PROBE.unit_rate_cps(face, DOWN, pair, tissue_path_m(flat_world, pair, face))[0]
    geometric = ((0.07) / (0.07 + hvl)) ** 2
    assert unit[1] / unit[0] == pytest.approx(0.5 * geometric, rel=1e-5)
    pose = tip_pose_over_surface(np.zeros(3), np.array([0, 0, 1.0]), 0.06)
    assert counter.expected_cps(pose)[0] == pytest.approx(unit.sum())


def test_a_fold_between_source_and_probe_counts_both_stretches_of_tissue(in_sim_cache_dir):
    from gammapilot.sim_harness.world import SimWorld

    # two flat sheets, z = 0 and z = 0.02: the upper one is a second layer of tissue; a
    # closed box of tissue between z = 0.03 and 0.04 lies on the way
    path = in_sim_cache_dir / "box.obj"
    lo, hi = 0.03, 0.04
    v = [(x, y, z) for z in (lo, hi) for y in (-0.05, 0.05) for x in (-0.05, 0.05)]
    faces = ["1 2 4 3", "5 7 8 6", "1 5 6 2", "3 4 8 7", "1 3 7 5", "2 6 8 4"]
    text = "".join(f"v {x} {y} {z}\n" for x, y, z in v)
    text += "v -0.1 -0.1 0\nv 0.1 -0.1 0\nv 0.1 0.1 0\nv -0.1 0.1 0\n"
    text += "".join(f"f {' '.join(f.split()[:3])}\nf {f.split()[0]} {' '.join(f.split()[2:])}\n"
                    for f in faces)
    text += "f 9 10 11\nf 9 11 12\n"
    path.write_text(text)
    with SimWorld(UserMeshConfig(path=str(path), center=False)) as w:
        p = tissue_path_m(w, np.array([[0.0, 0.0, -0.01]]), np.array([[0.0, 0.0, 0.06]]))
    assert p[0, 0] == pytest.approx(0.01 + (hi - lo), abs=1e-5)


def _sources(pos, act, kind=NODE) -> Sources:
    pos = np.asarray(pos, float)
    n = len(pos)
    return Sources(pos, pos * [1, 1, 0], np.tile([0, 0, 1.0], (n, 1)), -pos[:, 2],
                   np.asarray(act, float), (kind,) * n, 0.0, 0.0)


def test_counts_are_poisson_with_the_expected_mean_and_variance(flat_world):
    sources = _sources([[0.0, 0.0, -0.01]], [1.0])
    sources.background_cps = 5.0
    counter = ProbeCounter(flat_world, sources, PROBE, 10.0, np.random.default_rng(3))
    pose = tip_pose_over_surface(np.zeros(3), np.array([0, 0, 1.0]), 0.03)
    poses = np.repeat(pose[None], 4000, 0)
    mean = counter.expected_cps(pose)[0] * 0.1
    n = counter.counts(poses)
    assert n.dtype == np.int64
    assert n.mean() == pytest.approx(mean, rel=0.02)
    assert n.var() == pytest.approx(mean, rel=0.08)  # Poisson: variance = mean
    again = ProbeCounter(flat_world, sources, PROBE, 10.0, np.random.default_rng(3))
    assert np.array_equal(again.counts(poses), n)  # reproducible from the seed


def test_sources_are_drawn_in_their_ranges_and_reproducibly(flat_world):
    poly = Polygon([(-0.02, -0.02), (0.02, -0.02), (0.02, 0.02), (-0.02, 0.02)])
    cfg = RadiationConfig(sources=SourceConfig(n_nodes=(3, 3)))
    s = draw_sources(flat_world, poly, np.random.default_rng(5), cfg)
    again = draw_sources(flat_world, poly, np.random.default_rng(5), cfg)
    assert s.to_dict() == again.to_dict()
    other = draw_sources(flat_world, poly, np.random.default_rng(6), cfg)
    assert s.to_dict() != other.to_dict()
    nodes = s.nodes
    assert len(nodes) == 3 and s.kind.count(INJECTION) == 1
    src = cfg.sources
    for i in nodes:
        assert poly.contains(__import__("shapely").Point(*s.position_world[i, :2]))
        assert src.depth_m[0] <= s.depth_m[i] <= src.depth_m[1]
        assert src.node_activity_mbq[0] <= s.activity_mbq[i] <= src.node_activity_mbq[1]
        # along the inward normal below the surface point (flat: straight down)
        assert np.allclose(s.position_world[i], s.surface_world[i] - s.depth_m[i] * np.array(
            [0, 0, 1.0]), atol=1e-9)
    pairs = [np.linalg.norm(s.position_world[a] - s.position_world[b])
             for a in nodes for b in nodes if a < b]
    assert min(pairs) >= src.node_spacing_m
    inj = s.kind.index(INJECTION)
    assert poly.distance(__import__("shapely").Point(*s.position_world[inj, :2])) >= 0.02
    assert src.injection_activity_mbq[0] <= s.activity_mbq[inj] <= src.injection_activity_mbq[1]
    assert s.background_cps == pytest.approx(PROBE.background_cps(s.background_mbq_per_m3))


def test_zero_to_three_nodes_are_drawn(flat_world):
    poly = Polygon([(-0.02, -0.02), (0.02, -0.02), (0.02, 0.02), (-0.02, 0.02)])
    n = {len(draw_sources(flat_world, poly, np.random.default_rng(k)).nodes) for k in range(40)}
    assert n == {0, 1, 2, 3}
