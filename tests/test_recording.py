"""Rerun recordings: `gammapilot view` of a small generated dataset and `metrics --rrd` of a short
rollout, read back with Rerun's own reader (rerun.chunk.RrdReader): the entity paths, the number
of ticks of each, and values against the data they came from."""

from __future__ import annotations

import math
import sys
import warnings
from collections import defaultdict

import numpy as np
import pytest

import gammapilot
from tests.synthetic_h5 import write_synthetic

rr = pytest.importorskip("rerun", reason="the viz extra (rerun-sdk) is not installed")
pytestmark = pytest.mark.usefixtures("in_sim_cache_dir")  # scene caches under tmp, not runs/


class Recording:
    """An .rrd read back: per entity path its chunks; values by component, in tick order."""

    def __init__(self, path):
        from rerun.chunk import RrdReader

        self.reader = RrdReader(path)
        self.chunks = defaultdict(list)
        for chunk in self.reader.stream().to_chunks():
            self.chunks[chunk.entity_path].append(chunk)

    @property
    def paths(self) -> set[str]:
        return set(self.chunks)

    def is_static(self, path: str) -> bool:
        return all(c.is_static for c in self.chunks[path])

    def timelines(self) -> set[str]:
        return {t for cs in self.chunks.values() for c in cs for t in c.timeline_names}

    def values(self, path: str, component: str) -> dict[int, object]:
        """tick -> the component's value (a static one under tick -1)."""
        out = {}
        for c in self.chunks[path]:
            batch = c.to_record_batch()
            if component not in batch.schema.names:
                continue
            ticks = batch.column("tick").to_pylist() if not c.is_static else [-1] * len(batch)
            for t, v in zip(ticks, batch.column(component).to_pylist(), strict=True):
                if v is not None:
                    out[t] = v
        return out

    def scalars(self, path: str) -> np.ndarray:
        v = self.values(path, "Scalars:scalars")
        return np.array([v[t][0] for t in sorted(v)])


# --- demonstrations ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def generated(tmp_path_factory, in_sim_cache_dir):
    """Two real demonstrations (scenes 0 and 2) at 32 x 32 and the recording of both."""
    from sim_harness.collect import GeneratorConfig
    from sim_harness.generate import generate

    folder = tmp_path_factory.mktemp("view")
    h5 = folder / "demos.h5"
    generate(GeneratorConfig(n_demos=2, scenes=(0, 2), image_height=32, image_width=32), h5,
             progress=False)
    out = folder / "demos.rrd"
    assert gammapilot.main(["view", str(h5), "--demo", "0", "1", "--out", str(out)]) == 0
    return h5, Recording(out)


def test_a_demonstration_recording_holds_the_scene_probe_camera_and_series(generated):
    _, rec = generated
    for demo in ("demo_0", "demo_1"):
        static = {"world/tissue", "world/target", "world/planned_path", "world/tip/probe_axis"}
        ticking = {"world/tip", "world/executed_path/0000", "world/camera/image/rgb",
                   "world/camera/image/depth", "world/camera/image/mask", "world/motion/expert",
                   "series/standoff_cm", "series/tilt_deg", "series/covered_cm2",
                   "series/coverage_pct", "world/covered"}
        for sub in static | ticking | {"world/camera", "world/camera/image"}:
            assert f"/{demo}/{sub}" in rec.paths, sub
        assert all(rec.is_static(f"/{demo}/{s}") for s in static)
        assert not any(rec.is_static(f"/{demo}/{s}") for s in ticking)
    assert rec.timelines() == {"tick"}  # one timeline, at the control rate
    assert rec.reader.blueprints()  # the layout: a tab per demonstration


def test_every_tick_of_a_demonstration_is_recorded_with_its_pose_and_images(generated):
    import h5py

    h5, rec = generated
    with h5py.File(h5) as f:
        g = f["data/demo_1"]
        T = int(g.attrs["num_samples"])
        pose = g["obs/pose_world"][()]
        rgb = g["obs/rgb"][7]
    tip = rec.values("/demo_1/world/tip", "Transform3D:translation")
    assert sorted(tip) == list(range(T))
    np.testing.assert_allclose(tip[7][0], pose[7, :3], atol=1e-6)
    q = rec.values("/demo_1/world/tip", "Transform3D:quaternion")[7][0]  # x, y, z, w
    np.testing.assert_allclose(q, pose[7, [4, 5, 6, 3]], atol=1e-6)
    images = rec.values("/demo_1/world/camera/image/rgb", "Image:buffer")
    assert len(images) == T
    assert bytes(images[7][0]) == rgb.tobytes()
    assert len(rec.values("/demo_1/world/camera/image/depth", "DepthImage:buffer")) == T
    assert len(rec.values("/demo_1/world/camera/image/mask", "SegmentationImage:buffer")) == T
    assert len(rec.values("/demo_1/world/motion/expert", "Arrows3D:vectors")) == T
    mesh = rec.values("/demo_1/world/tissue", "Mesh3D:vertex_positions")[-1]
    assert len(mesh) > 1000  # the textured tissue patch
    assert rec.values("/demo_1/world/tissue", "Mesh3D:albedo_texture_buffer")


def test_the_expert_holds_3_cm_and_covers_its_target(generated):
    _, rec = generated
    standoff = rec.scalars("/demo_0/series/standoff_cm")
    tilt = rec.scalars("/demo_0/series/tilt_deg")
    assert np.nanmedian(standoff) == pytest.approx(3.0, abs=0.1)
    assert np.nanmedian(tilt) < 5.0
    covered = rec.scalars("/demo_0/series/covered_cm2")
    share = rec.scalars("/demo_0/series/coverage_pct")
    assert np.all(np.diff(covered) >= -1e-9) and covered[-1] > 1.0  # grows, cm²
    assert 50.0 < share[-1] <= 100.0


def test_a_dataset_without_its_scene_is_recorded_without_the_tissue(tmp_path):
    h5 = write_synthetic(tmp_path / "s.h5", n_demos=3, steps=6, size=16)
    out = tmp_path / "s.rrd"
    assert gammapilot.main(["view", str(h5), "--out", str(out)]) == 0
    rec = Recording(out)
    assert "/demo_0/world/tip" in rec.paths and "/demo_1/world/tip" not in rec.paths
    assert "/demo_0/world/tissue" not in rec.paths
    assert len(rec.values("/demo_0/world/tip", "Transform3D:translation")) == 6
    assert rec.values("/demo_0/notes", "TextLog:text")


def test_view_refuses_a_demonstration_the_dataset_lacks(tmp_path, capsys):
    h5 = write_synthetic(tmp_path / "s.h5", n_demos=3, steps=4, size=16)
    assert gammapilot.main(["view", str(h5), "--demo", "7", "--out", str(tmp_path / "x.rrd")]) == 1
    assert "no demo_7" in capsys.readouterr().err
    assert not (tmp_path / "x.rrd").exists()


def test_without_rerun_the_commands_say_which_extra_to_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun now raises ImportError
    h5 = write_synthetic(tmp_path / "s.h5", n_demos=3, steps=4, size=16)
    assert gammapilot.main(["view", str(h5), "--out", str(tmp_path / "x.rrd")]) == 1
    assert "gammapilot[viz]" in capsys.readouterr().err
    assert gammapilot.main(["metrics", "--rrd", str(tmp_path / "m.rrd"), "--timeout-s", "1"]) == 1
    assert "gammapilot[viz]" in capsys.readouterr().err


# --- a rollout through the metrics client -----------------------------------------------------


@pytest.fixture(scope="module")
def rollout(tmp_path_factory, in_sim_cache_dir):
    """One expert episode of the closed loop, its telemetry fed to a metrics Collector that
    records it; the recording is read once while still open (live), then after closing."""
    from client.metrics_client import Collector, MetricsConfig
    from client.telemetry_recording import TelemetryRecording
    from contract.telemetry import decode_step, encode_step, encode_summary
    from sim_harness.collect import GeneratorConfig
    from sim_harness.rollout import ExpertPolicy, Harness, RolloutConfig

    folder = tmp_path_factory.mktemp("rollout")
    out = folder / "rollout.rrd"
    gen = GeneratorConfig(image_height=32, image_width=32)
    recording = TelemetryRecording(out, scene_dir="runs/scenes")
    collector = Collector(MetricsConfig(out_dir=str(folder), video=False), recording)
    sent = []
    live = {}

    def publish(kind, payload, episode):
        if kind == "step":
            data = encode_step(payload, "test", episode, "expert")
            sent.append(decode_step(data)[0])
        else:
            recording.rec.flush()
            with warnings.catch_warnings():  # a file still being written has no footer yet
                warnings.filterwarnings("ignore", "RRD file has no footer")
                live["rec"] = Recording(out)  # before the summary: what arrived so far
            data = encode_summary(payload)
        collector.on_message(kind, data)

    harness = Harness(gen, RolloutConfig(), publish)
    try:
        summary = harness.run_episode(ExpertPolicy(gen.action_horizon), 0, run="test")
    finally:
        harness.close()
    (m,) = collector.flush(force=True)
    recording.close()
    assert collector.recording_errors == 0
    return summary, m, sent, live["rec"], Recording(out)


ROOT = "/test/expert/ep0"


def test_a_rollout_recording_is_written_as_the_telemetry_arrives(rollout):
    summary, _, sent, live, _ = rollout
    tip = live.values(f"{ROOT}/world/tip", "Transform3D:translation")
    assert len(tip) == summary["ticks"] == len(sent)
    assert f"{ROOT}/world/target" not in live.paths  # comes with the summary


def test_a_rollout_recording_holds_every_tick_with_the_errors(rollout):
    summary, m, sent, _, rec = rollout
    ticks = summary["ticks"]
    for sub in ("world/tip", "world/camera/image/rgb", "world/camera/image/mask",
                "world/motion/expert", "world/motion/predicted", "series/standoff_cm",
                "series/tilt_deg", "series/distance_error_cm", "series/angle_error_deg",
                "series/covered_cm2"):
        assert f"{ROOT}/{sub}" in rec.paths, sub
    for sub in ("world/tissue", "world/target", "world/planned_path"):
        assert rec.is_static(f"{ROOT}/{sub}"), sub
    tip = rec.values(f"{ROOT}/world/tip", "Transform3D:translation")
    assert sorted(tip) == list(range(ticks))
    np.testing.assert_allclose(tip[3][0], sent[3]["tip_pose_world"][:3], atol=1e-6)
    standoff = rec.scalars(f"{ROOT}/series/standoff_cm")
    np.testing.assert_allclose(standoff, [100 * s["standoff_m"][0] for s in sent], atol=1e-4)
    # the probe's counts, tick by tick as published (telemetry version 2)
    counts = rec.scalars(f"{ROOT}/series/gamma_counts")
    np.testing.assert_array_equal(counts, [float(s["counts"][0]) for s in sent])
    # the expert predicts its own motion: no distance error; the mean is the report's
    dist = rec.scalars(f"{ROOT}/series/distance_error_cm")
    assert len(dist) == ticks and np.mean(dist) == pytest.approx(
        100 * m["distance_error_m"], abs=1e-6)


def test_a_rollout_recording_ends_with_the_reports_coverage(rollout):
    summary, m, _, _, rec = rollout
    share = rec.scalars(f"{ROOT}/series/coverage_pct")
    assert len(share) == summary["ticks"]
    assert share[-1] == pytest.approx(100 * m["coverage"], abs=0.2)
    assert math.isfinite(share[-1]) and share[-1] > 50


def test_the_tissue_mesh_comes_from_the_harnesss_scene_cache(rollout):
    *_, rec = rollout
    (positions,) = rec.values(f"{ROOT}/world/tissue", "Mesh3D:vertex_positions").values()
    assert len(positions) > 1000
