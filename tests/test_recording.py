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
    from gammapilot.sim_harness.collect import GeneratorConfig
    from gammapilot.sim_harness.generate import generate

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


def last_points(rec: Recording, root: str, component: str = "Points3D:positions"):
    """The count-rate map's dots at the last tick: every chunk entity's latest value."""
    chunks = sorted(p for p in rec.paths if p.startswith(f"{root}/world/count_rate/"))
    out = []
    for path in chunks:
        v = rec.values(path, component)
        out += list(v[max(v)])
    return np.array(out)


def test_a_demonstration_recording_holds_its_counts_count_rate_map_and_nodes(generated):
    import h5py

    from gammapilot.client.recording import INFERNO

    h5, rec = generated
    with h5py.File(h5) as f:
        g = f["data/demo_0"]
        counts = g["obs/counts"][()]
        rate_hz = float(f["data"].attrs["control_rate_hz"])
        kinds = [k.decode() for k in g["sources/kind"][()]]
        nodes = g["sources/position_world"][()][[k == "node" for k in kinds]]
    np.testing.assert_array_equal(rec.scalars("/demo_0/series/gamma_counts"), counts)
    np.testing.assert_allclose(rec.scalars("/demo_0/series/count_rate_cps"), counts * rate_hz)
    # the map grows by one dot a tick (where the axis met the tissue), its brightest dot the
    # highest rate: inferno's top colour
    colours = last_points(rec, "/demo_0", "Points3D:colors")
    positions = last_points(rec, "/demo_0")
    standoff = rec.scalars("/demo_0/series/standoff_cm")
    assert len(positions) == np.isfinite(standoff).sum() > 10
    r, g, b = INFERNO[-1].astype(int)
    assert (r << 24 | g << 16 | b << 8 | 255) in set(colours.tolist())  # packed RGBA
    assert len(rec.values("/demo_0/world/count_rate/0000", "Points3D:positions")) == min(
        len(counts), 256)
    got = rec.values("/demo_0/world/nodes/true", "Points3D:positions")[-1]
    np.testing.assert_allclose(np.array(got), nodes, atol=1e-6)
    assert rec.is_static("/demo_0/world/nodes/injection")
    assert rec.is_static("/demo_0/world/nodes/depth")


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


# --- ticks in batches ------------------------------------------------------------------------


def log_per_tick(rec, ep, tick, pose, rgb, depth, mask, expert, pred, series):
    """What EpisodeRecording.tick wrote before ticks were batched: one rr.log per entity and
    tick (the reference the batched messages are held to)."""
    from gammapilot.client.recording import COLOURS, PATH_CHUNK, SERIES

    rec.set_time("tick", sequence=tick)
    q = pose[3:7]
    rec.log(ep.path("tip"), rr.Transform3D(translation=pose[:3],
                                           quaternion=rr.Quaternion(xyzw=[q[1], q[2], q[3], q[0]])),
            rr.TransformAxes3D(0.01))
    ep._path.append(pose[:3].astype(np.float32))
    k = (len(ep._path) - 1) // PATH_CHUNK
    rec.log(f"{ep.path('executed_path')}/{k:04d}",
            rr.LineStrips3D([np.asarray(ep._path[max(k * PATH_CHUNK - 1, 0):])],
                            colors=[COLOURS["executed_path"]], radii=[0.0004]))
    rec.log(ep.path("rgb"), rr.Image(rgb))
    rec.log(ep.path("depth"), rr.DepthImage(depth, meter=1.0))
    rec.log(ep.path("mask"), rr.SegmentationImage(mask))
    for name, d in (("expert_motion", expert), ("predicted_motion", pred)):
        if not np.all(np.isfinite(d[:3])):
            rec.log(ep.path(name), rr.Clear(recursive=False))
            continue
        rec.log(ep.path(name), rr.Arrows3D(origins=[pose[:3]], vectors=[ep.T_world_cam[:3, :3]
                                                                        @ d[:3]],
                                           colors=[COLOURS[name]], radii=[0.0006]))
    for name, value in series.items():
        rec.log(ep.path(name), rr.Scalars(float(value) * SERIES[name]))


def test_ticks_sent_in_batches_hold_what_logging_each_tick_held(tmp_path):
    """Ticks held and sent `batch_ticks` at a time (send_columns) against rr.log per tick:
    the same entities, each at the same ticks with the same values, across a path-chunk
    boundary, with cleared motions, NaN gaps, a series some ticks lack and images of two
    sizes; nothing is written before a batch is full or `flush` is called."""
    from gammapilot.client.recording import (
        PATH_CHUNK,
        EpisodeRecording,
        close_recording,
        open_recording,
    )

    rng = np.random.default_rng(3)
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3] = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]
    ticks = []
    for t in range(PATH_CHUNK + 14):
        side = 4 if t < 100 else 6  # the camera's size changes once
        pred = rng.normal(0, 1e-3, 7)
        if t % 9 == 4:
            pred[0] = np.nan  # the policy predicted nothing usable: its arrow is cleared
        series = {"standoff_cm": rng.normal(0.03, 1e-3), "tilt_deg": rng.normal(0.1, 0.01)}
        if t % 5 == 0:
            series["standoff_cm"] = np.nan  # the axis missed: a gap
        if t % 3 == 0:
            series["gamma_counts"] = float(rng.integers(0, 9))
        pose = np.concatenate([rng.normal(0, 0.05, 3), rng.normal(0, 1, 4)])
        pose[3:] /= np.linalg.norm(pose[3:])
        ticks.append((t, pose, rng.integers(0, 255, (side, side, 3), np.uint8),
                      rng.random((side, side)).astype(np.float32),
                      rng.integers(0, 2, (side, side), np.uint8),
                      rng.normal(0, 1e-3, 7), pred, series))
    paths = {}
    for mode in ("per tick", "batched"):
        paths[mode] = tmp_path / f"{mode.replace(' ', '_')}.rrd"
        rec = open_recording(paths[mode])
        ep = EpisodeRecording(rec, "ep", batch_ticks=16)
        ep.T_world_cam = T_world_cam
        for i, (t, pose, rgb, depth, mask, expert, pred, series) in enumerate(ticks):
            if mode == "per tick":
                log_per_tick(rec, ep, t, pose, rgb, depth, mask, expert, pred, series)
                continue
            ep.tick(t, pose, rgb=rgb, depth=depth, mask=mask, expert_delta_cam=expert,
                    pred_delta_cam=pred, series=series)
            assert ep.held == (i + 1) % 16  # sent as each batch fills
        ep.flush()
        assert ep.held == 0
        close_recording(rec)
    want, got = Recording(paths["per tick"]), Recording(paths["batched"])
    entities = {p for p in want.paths if not p.startswith("/__")}
    assert entities == {p for p in got.paths if not p.startswith("/__")}
    assert "/ep/world/executed_path/0001" in entities  # the path ran into its second chunk
    compared = 0
    for path in entities:
        components = {n for c in want.chunks[path] for n in c.to_record_batch().schema.names
                      if ":" in n}
        assert components == {n for c in got.chunks[path] for n in c.to_record_batch().schema.names
                              if ":" in n}, path
        for component in components:
            np.testing.assert_equal(got.values(path, component), want.values(path, component),
                                    f"{path} {component}")  # NaN equals NaN here
            compared += 1
    assert compared > 20
    cleared = got.values("/ep/world/motion/predicted", "Clear:is_recursive")
    assert sorted(cleared) == [t for t in range(len(ticks)) if t % 9 == 4]


def test_the_metrics_clients_recording_sends_held_ticks_when_idle(tmp_path, monkeypatch):
    """TelemetryRecording holds ticks until a batch fills, FLUSH_S passes or `poll` (the
    metrics client found no message): before poll a reader of the open file sees none of
    them, after it all."""
    import gammapilot.client.telemetry_recording as telemetry_recording
    from gammapilot.contract.telemetry import decode_step, encode_step
    from tests.test_metrics_client import real_episode

    monkeypatch.setattr(telemetry_recording, "FLUSH_S", 1e9)  # only a full batch or poll
    steps, _ = real_episode("idle", 0, ticks=5)
    recording = telemetry_recording.TelemetryRecording(tmp_path / "idle.rrd",
                                                       scene_dir=tmp_path)

    def tip_ticks() -> list[int]:
        recording.rec.flush()
        with warnings.catch_warnings():  # a file still being written has no footer yet
            warnings.filterwarnings("ignore", "RRD file has no footer")
            live = Recording(tmp_path / "idle.rrd")
        return sorted(live.values("/idle/service/ep0/world/tip", "Transform3D:translation"))

    for s in steps:
        recording.on_step(("idle", "service", 0), decode_step(encode_step(
            s, "idle", 0, "service"))[0])
    assert recording.episodes[("idle", "service", 0)].held == 5
    assert tip_ticks() == []
    recording.poll()
    assert recording.episodes[("idle", "service", 0)].held == 0
    assert tip_ticks() == [int(s["tick"][0]) for s in steps]
    recording.close()


# --- a rollout through the metrics client -----------------------------------------------------


@pytest.fixture(scope="module")
def rollout(tmp_path_factory, in_sim_cache_dir):
    """One expert episode of the closed loop, its telemetry fed to a metrics Collector that
    records it; the recording is read once while still open (live), then after closing."""
    from gammapilot.client.metrics_client import Collector, MetricsConfig
    from gammapilot.client.telemetry_recording import TelemetryRecording
    from gammapilot.contract.telemetry import decode_step, encode_step, encode_summary
    from gammapilot.sim_harness.collect import GeneratorConfig
    from gammapilot.sim_harness.rollout import ExpertPolicy, Harness, RolloutConfig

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
            recording.flush()  # the ticks it holds (sent in batches), then Rerun's own buffer
            recording.rec.flush()
            with warnings.catch_warnings():  # a file still being written has no footer yet
                warnings.filterwarnings("ignore", "RRD file has no footer")
                live["rec"] = Recording(out)  # before the summary: what arrived so far
            data = encode_summary(payload)
        collector.on_message(kind, data)

    harness = Harness(gen, RolloutConfig(telemetry_depth=True), publish)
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


def test_a_rollout_recording_holds_the_depth_images_the_harness_sent(rollout):
    summary, _, sent, _, rec = rollout
    depth = rec.values(f"{ROOT}/world/camera/image/depth", "DepthImage:buffer")
    assert sorted(depth) == list(range(summary["ticks"]))
    assert bytes(depth[5][0]) == sent[5]["depth"].astype(np.float32).tobytes()
    assert sent[5]["depth"].max() > 0.05  # a real depth image: tissue some cm away


def test_a_rollout_recording_holds_the_count_rate_map_and_the_nodes(rollout):
    summary, m, sent, _, rec = rollout
    rate = rec.scalars(f"{ROOT}/series/count_rate_cps")
    np.testing.assert_allclose(rate, [summary["control_rate_hz"] * float(s["counts"][0])
                                      for s in sent])
    assert rate.max() > 0
    hits = sum(np.isfinite(s["standoff_m"][0]) for s in sent)
    assert len(last_points(rec, ROOT)) == hits > 10
    src = summary["radiation"]["sources"]
    nodes = [p for p, k in zip(src["position_world"], src["kind"], strict=True) if k == "node"]
    got = rec.values(f"{ROOT}/world/nodes/true", "Points3D:positions")[-1]
    np.testing.assert_allclose(np.array(got), nodes, atol=1e-6)
    found = rec.values(f"{ROOT}/world/nodes/found", "Points3D:positions")
    if m["found_world"]:  # what localisation found is drawn where it found it
        np.testing.assert_allclose(np.array(found[-1]), m["found_world"], atol=1e-6)
    else:
        assert not found


def test_a_reader_follows_the_recording_while_the_metrics_client_writes_it(tmp_path):
    """`gammapilot metrics --rrd` in its own process, telemetry published over loopback Zenoh
    in three parts: after each, the still-open file is read back (polled, no footer yet) until
    it holds every tick sent so far; it grows part by part, and the summary's scene comes
    last."""
    import os
    import subprocess

    from gammapilot.contract.telemetry import encode_step, encode_summary
    from tests.service_fixtures import REPO, end_process, endpoint, free_port, wait_until
    from tests.test_metrics_client import Publisher, real_episode

    port = free_port()
    rrd = tmp_path / "live.rrd"
    proc = subprocess.Popen(
        [sys.executable, "-m", "gammapilot", "metrics", "--listen", endpoint(port), "--connect",
         "", "--out-dir", str(tmp_path / "report"), "--no-video", "--expect", "1",
         "--timeout-s", "300", "--rrd", str(rrd), "--scene-dir", str(tmp_path)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )

    def live() -> Recording | None:
        """The file as it is now, still open (None while it cannot be read yet)."""
        assert proc.poll() is None, proc.stderr.read()[-2000:]
        try:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", "RRD file has no footer")
                return Recording(rrd)
        except Exception:  # not there yet, or its last message half written
            return None

    seen: dict[str, Recording] = {}

    def holds(ticks: int) -> bool:
        """Whether the file holds `ticks` ticks of the tip (the read kept in `seen`)."""
        rec = live()
        if rec is None:
            return False
        seen["rec"] = rec
        return len(rec.values(f"{LIVE}/world/tip", "Transform3D:translation")) >= ticks

    LIVE = "/live/service/ep0"
    steps, body = real_episode("live", 0, ticks=60)
    body = {**body, "policy": "service"}
    pub = None
    grown = []
    try:
        pub = Publisher(port, "live")
        for end in (20, 40, 60):
            for s in steps[end - 20:end]:
                pub.step.put(encode_step(s, "live", 0, "service"))
            wait_until(lambda end=end: holds(end), f"{end} ticks in the live file", 60)
            rec = seen["rec"]
            grown.append((len(rec.values(f"{LIVE}/world/tip", "Transform3D:translation")),
                          rrd.stat().st_size))
            assert f"{LIVE}/world/target" not in rec.paths  # no summary yet
        pub.summary.put(encode_summary(body))
        proc.wait(timeout=120)
    finally:
        end_process(proc, pub)
    assert proc.returncode == 0, proc.stderr.read()[-2000:]
    assert [t for t, _ in grown] == [20, 40, 60]
    assert grown[0][1] < grown[1][1] < grown[2][1]
    final = Recording(rrd)
    assert f"{LIVE}/world/target" in final.paths
    tip = final.values(f"{LIVE}/world/tip", "Transform3D:translation")
    np.testing.assert_allclose(tip[30][0], steps[30]["tip_pose_world"][:3], atol=1e-9)
