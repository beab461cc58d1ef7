"""The probe's audible click track: a WAV with one click per count.

A gamma probe's loudspeaker sounds it so (surgeons find the node by ear: the click rate rises
over it).

Each tick's counts (telemetry version 2) are placed at uniform random times within that tick:
given the number of events of a Poisson process in an interval, their times are uniform in it,
so the track is a Poisson process at the probe's count rate, tick by tick, and holds exactly as
many clicks as the episode's counts. A click is a 1 ms pulse decaying with a 0.15 ms time
constant (always positive, so overlapping clicks add and never cancel; the sum is clipped to 16
bits). Standard library `wave` only.
"""

from __future__ import annotations

import wave
from pathlib import Path

import numpy as np

from gammapilot.common.atomic import atomic_path

SAMPLE_RATE_HZ = 22_050
CLICK_S = 0.001  # one click's length [s]
CLICK_DECAY_S = 0.00015  # its decay time constant [s]
CLICK_AMPLITUDE = 0.5  # of full scale; several overlapping clicks clip
ONSET_LEVEL = CLICK_AMPLITUDE / 4  # read_click_starts: a click starts where the track rises past


def click_samples(counts: np.ndarray, dt: float, rng: np.random.Generator,
                  sample_rate_hz: int = SAMPLE_RATE_HZ) -> np.ndarray:
    """Return the sample index [sum(counts)] (sorted) where each click starts.

    counts [T] per tick of dt [s]; each tick's clicks are uniform within it.
    """
    counts = np.asarray(counts)
    if counts.ndim != 1:
        raise ValueError(f"counts: need one value per tick [T], got shape {counts.shape}")
    if len(counts) and (not np.all(np.isfinite(counts)) or counts.min() < 0
                        or np.any(counts != np.round(counts))):
        raise ValueError("counts: need non-negative whole numbers")
    if not dt > 0:
        raise ValueError(f"dt: must be > 0, got {dt}")
    n = counts.astype(np.int64)
    tick = np.repeat(np.arange(len(n)), n)
    t = (tick + rng.uniform(0.0, 1.0, len(tick))) * dt
    return np.sort(np.minimum((t * sample_rate_hz).astype(np.int64),
                              max(round(len(n) * dt * sample_rate_hz) - 1, 0)))


def click_waveform(starts: np.ndarray, n_samples: int,
                   sample_rate_hz: int = SAMPLE_RATE_HZ) -> np.ndarray:
    """Return int16 samples [n_samples] with a click at each start index.

    A click is a decaying pulse, its first sample at the full click amplitude; overlapping
    clicks are summed and clipped.
    """
    k = max(1, round(CLICK_S * sample_rate_hz))
    click = CLICK_AMPLITUDE * np.exp(-np.arange(k) / (CLICK_DECAY_S * sample_rate_hz))
    x = np.zeros(n_samples + k)
    if len(starts):
        idx = np.asarray(starts, np.int64)[:, None] + np.arange(k)[None]
        np.add.at(x, idx.ravel(), np.broadcast_to(click, idx.shape).ravel())
    return (np.clip(x[:n_samples], -1.0, 1.0) * 32767).astype(np.int16)


def write_click_track(path: str | Path, counts: np.ndarray, dt: float,
                      rng: np.random.Generator,
                      sample_rate_hz: int = SAMPLE_RATE_HZ) -> int:
    """Write the click track of counts [T] per tick of dt [s] to a mono 16-bit WAV (atomic).

    The track is as long as the episode; returns the number of clicks (= sum(counts)).
    """
    starts = click_samples(counts, dt, rng, sample_rate_hz)
    pcm = click_waveform(starts, round(len(counts) * dt * sample_rate_hz), sample_rate_hz)
    with atomic_path(path) as tmp, wave.open(str(tmp), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(sample_rate_hz)
        w.writeframes(pcm.astype("<i2").tobytes())
    return len(starts)


def read_click_starts(path: str | Path) -> tuple[np.ndarray, int]:
    """Read click onsets back from a WAV written here: (sample indices, sample rate).

    An onset is where the track rises past ONSET_LEVEL. A click stays above it for
    CLICK_DECAY_S * ln 4 (0.2 ms): a second click starting within that of the first merges with
    it.
    """
    with wave.open(str(path), "rb") as w:
        rate = w.getframerate()
        x = np.frombuffer(w.readframes(w.getnframes()), "<i2").astype(float) / 32767
    above = x > ONSET_LEVEL
    return np.flatnonzero(above & ~np.concatenate([[False], above[:-1]])), rate
