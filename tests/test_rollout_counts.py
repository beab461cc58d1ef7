"""The rollout simulates the probe's counts by default and publishes them per tick (telemetry
version 2), reproducibly from the seed; the summary carries the episode's sources; a flag turns
the counts off."""

import dataclasses

import numpy as np
import pytest

from gammapilot.contract.telemetry import decode_step, decode_summary, encode_step, encode_summary
from gammapilot.sim_harness.collect import GeneratorConfig
from gammapilot.sim_harness.rollout import Harness, RolloutConfig, ZeroPolicy

GEN = GeneratorConfig(image_height=16, image_width=16)
QUIET = RolloutConfig(telemetry_images=False)
pytestmark = pytest.mark.usefixtures("in_sim_cache_dir")


@pytest.fixture(scope="module")
def harness(in_sim_cache_dir):
    h = Harness(GEN, QUIET)  # one world for the module's episodes
    yield h
    h.close()


def run(h, gen=GEN, episode=0):
    steps, recs = [], []
    h.gen = gen
    h.publish = lambda kind, p, e: steps.append(p) if kind == "step" else None
    s = h.run_episode(ZeroPolicy(), episode, run="test", recorder=recs.append)
    return s, steps, recs


def test_counts_are_published_every_tick_and_reproducible_from_the_seed(harness):
    s, steps, recs = run(harness)
    assert s["ticks"] == len(steps) > 0
    counts = [int(st["counts"][0]) for st in steps]
    assert all(c >= 0 for c in counts) and counts == [r.counts for r in recs]
    again = [int(st["counts"][0]) for st in run(harness)[1]]
    assert again == counts
    # through the wire: the step and the summary decode under the schema
    tensors, meta = decode_step(encode_step(steps[0], "test", 0, "zero"))
    assert meta["protocol"] == "2" and int(tensors["counts"][0]) == counts[0]
    body = decode_summary(encode_summary(s))
    rad = body["radiation"]
    assert rad["counts"] is True and len(rad["sources"]["kind"]) == len(
        rad["sources"]["activity_mbq"])
    assert "counts" in s["timing_ms_per_tick"]


def test_the_counts_follow_the_expected_rate_at_the_held_pose(harness):
    # the zero policy holds the first pose: the counts' mean is the rate there times dt
    from gammapilot.contract.gamma import ProbeModel
    from gammapilot.sim_harness.radiotracer import ProbeCounter, Sources

    s, _, recs = run(harness)
    src = s["radiation"]["sources"]
    world, _ = harness.draw(0)
    sources = Sources(*(np.asarray(src[k], float) for k in (
        "position_world", "surface_world", "normal_world", "depth_m", "activity_mbq")),
        tuple(src["kind"]), src["background_mbq_per_m3"], src["background_cps"])
    counter = ProbeCounter(world, sources, ProbeModel(), 10.0, np.random.default_rng(0))
    rate = counter.expected_cps(recs[0].tip_pose_world)[0]
    n = np.array([r.counts for r in recs], float)
    mean = rate * 0.1
    assert abs(n.mean() - mean) <= 4 * np.sqrt(mean / len(n)) + 0.05


def test_no_counts_flag_turns_them_off_and_keeps_the_sources(harness):
    gen = dataclasses.replace(GEN, radiation=dataclasses.replace(GEN.radiation, counts=False))
    s, steps, recs = run(harness, gen)
    assert all("counts" not in st for st in steps) and all(r.counts is None for r in recs)
    assert s["radiation"]["counts"] is False
    assert s["radiation"]["sources"] == run(harness)[0]["radiation"]["sources"]
