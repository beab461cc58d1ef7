"""The audible click track: one click per count, each in its own tick, read back from the WAV;
the metrics client writes it beside the video only when asked."""

import wave

import numpy as np
import pytest

from gammapilot.client.click_track import (
    SAMPLE_RATE_HZ,
    click_samples,
    read_click_starts,
    write_click_track,
)
from gammapilot.contract.gamma import ProbeModel


def pass_over_node(activity_mbq, background_cps=2.0, seed=0):
    """Counts per tick (10 Hz) of the probe passing 3 cm over a node 1 cm deep in a flat
    tissue at 1 cm/s, from the response model."""
    x = np.arange(-0.04, 0.0401, 0.001)
    face = np.column_stack([x, np.zeros_like(x), np.full_like(x, 0.03)])
    axis = np.tile([0, 0, -1.0], (len(x), 1))
    node = np.array([[0.0, 0.0, -0.01]])
    r = np.linalg.norm(face - node, axis=1)
    path = 0.01 * r / 0.04
    rate = background_cps + activity_mbq * ProbeModel().unit_rate_cps(
        face, axis, node, path[:, None])[:, 0]
    return np.random.default_rng(seed).poisson(rate * 0.1)


def per_tick(starts, n_ticks, dt=0.1, rate=SAMPLE_RATE_HZ):
    return np.bincount(starts // round(dt * rate), minlength=n_ticks)


@pytest.mark.parametrize("activity", [0.02, 4.0])
def test_every_count_is_one_click_in_its_own_tick(activity):
    counts = pass_over_node(activity)
    assert counts.max() > (50 if activity > 1 else 0)
    starts = click_samples(counts, 0.1, np.random.default_rng(1))
    assert len(starts) == counts.sum()
    assert np.array_equal(per_tick(starts, len(counts)), counts)
    # reproducible from the generator, and a Poisson process within each tick: uniform times
    assert np.array_equal(starts, click_samples(counts, 0.1, np.random.default_rng(1)))
    if activity > 1:
        phase = (starts % 2205) / 2205
        assert abs(phase.mean() - 0.5) < 4 * np.sqrt(1 / 12 / len(phase))


def test_the_wav_holds_one_onset_per_count_at_a_low_rate(tmp_path):
    counts = pass_over_node(0.02)  # a weak node: a few counts per tick, clicks apart
    n = write_click_track(tmp_path / "e.wav", counts, 0.1, np.random.default_rng(2))
    assert n == counts.sum() > 10
    with wave.open(str(tmp_path / "e.wav"), "rb") as w:
        assert (w.getnchannels(), w.getsampwidth()) == (1, 2)
        assert w.getnframes() == len(counts) * 2205
    onsets, rate = read_click_starts(tmp_path / "e.wav")
    assert rate == SAMPLE_RATE_HZ and len(onsets) == counts.sum()
    assert np.array_equal(per_tick(onsets, len(counts)), counts)


def test_at_a_high_rate_the_track_is_louder_where_the_counts_are():
    from gammapilot.client.click_track import click_waveform

    counts = pass_over_node(4.0)
    starts = click_samples(counts, 0.1, np.random.default_rng(3))
    pcm = click_waveform(starts, len(counts) * 2205).astype(float)
    energy = (pcm.reshape(len(counts), 2205) ** 2).sum(1)
    assert np.corrcoef(energy, counts)[0, 1] > 0.95


def test_bad_counts_are_refused(tmp_path):
    rng = np.random.default_rng(0)
    for bad in ([1, -1], [0.5, 2], [[1, 2]], [1, float("nan")]):
        with pytest.raises(ValueError, match="counts"):
            write_click_track(tmp_path / "x.wav", np.array(bad), 0.1, rng)
    with pytest.raises(ValueError, match="dt"):
        write_click_track(tmp_path / "x.wav", np.array([1]), 0.0, rng)
    assert not (tmp_path / "x.wav").exists()


def _episode_with_counts(counts):
    from tests.test_metrics import steps_along, summary

    steps = steps_along(np.linspace(0, 0.04, len(counts)), 0.02)
    for s, c in zip(steps, counts, strict=True):
        s["counts"] = np.array([c], np.int64)
    return summary(ticks=len(steps)), steps


def test_the_metrics_client_writes_the_track_only_when_asked(tmp_path):
    from gammapilot.client.metrics_client import Collector, MetricsConfig

    counts = pass_over_node(0.02)[:41]
    summ, steps = _episode_with_counts(counts)
    for on in (False, True):
        out = tmp_path / str(on)
        c = Collector(MetricsConfig(out_dir=str(out), video=False, click_track=on))
        m = c._score(summ, steps)
        wav = out / "r-service-ep0.wav"
        assert wav.exists() == on and (m.get("click_track") == wav.name) == on
        if on:
            assert m["clicks"] == counts.sum() == len(read_click_starts(wav)[0])


def test_the_cli_has_the_flag():
    from gammapilot import build_parser

    args = build_parser().parse_args(["metrics", "--click-track"])
    assert args.click_track is True
    assert build_parser().parse_args(["metrics"]).click_track is False
