"""`gammapilot metrics`: score rollout telemetry per episode and write the report.

It subscribes to rollout telemetry (possibly from another machine) and computes the
closed-loop metrics per episode.

Anyone on the Zenoh network can publish on the telemetry keys, so nothing a message holds may
stop the client: every message is checked against contract/telemetry.py's schema, a bad one is
counted (by error code) and logged, and an episode whose scoring still fails is counted too.
The report is rewritten (atomically) each time episodes are scored and once more on exit,
SIGINT and SIGTERM included, so a stopped client keeps everything it had scored. With `rrd`,
every accepted step also goes into a Rerun recording as it arrives
(client/telemetry_recording.py); a failure there is logged and counted, never fatal.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import queue
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from gammapilot.client.cli import PICTURES
from gammapilot.client.metrics import CoverageRule, covered_area, episode_metrics, policy_rows
from gammapilot.contract import keys
from gammapilot.contract.errors import ContractError
from gammapilot.contract.telemetry import decode_step, decode_summary

log = logging.getLogger("gammapilot.metrics")
_LOG_FIRST = 20  # bad messages logged one by one; after that every _LOG_EVERY-th
_LOG_EVERY = 1000


@dataclasses.dataclass
class MetricsConfig:
    """Where to listen and what to wait for.

    expect: episode summaries to wait for (0: until timeout_s); idle_s: stop this long after the
    last message once one has arrived.
    """

    connect: Sequence[str] = ("tcp/127.0.0.1:7447",)
    listen: Sequence[str] = ()
    # the session's settings (common.zenoh_config: --zenoh-config, TLS); their endpoints,
    # where given, replace connect and listen
    zenoh_settings: Any = None
    namespace: str = keys.DEFAULT_NAMESPACE
    run: str | None = None  # only this run (default: every run)
    expect: int = 0
    timeout_s: float = 600.0
    idle_s: float = 0.0
    out_dir: str = "runs/report"
    video: bool = True
    # the episode's top view and count-rate map (two PNGs, about half a second of CPU per
    # episode): "all", "failed" (the episodes that did not succeed) or "none" (PICTURES)
    pictures: str = "all"
    # the probe's audible click track (client/click_track.py) as <stem>.wav beside the video,
    # for episodes with counts
    click_track: bool = False
    # Zenoh keeps order per key, not across keys: an episode's summary can overtake its last
    # steps. A summary waits this long for the ticks it announces before it is scored.
    grace_s: float = 2.0
    # Bounds on what valid-looking steps of episodes whose summary has not come may hold (a
    # publisher could invent episodes without end); beyond them steps are dropped and counted.
    max_open_episodes: int = 1000
    max_steps_per_episode: int = 20_000
    rule: CoverageRule = dataclasses.field(default_factory=CoverageRule)
    rrd: str | None = None  # a Rerun recording written live (needs the viz extra)
    scene_dir: str = "runs/scenes"  # where the recording looks for the harness's tissue meshes

    def __post_init__(self) -> None:
        if self.pictures not in PICTURES:
            raise ValueError(f"pictures: one of {', '.join(PICTURES)}, got {self.pictures!r}")


class Collector:
    """Accumulates decoded steps per episode and turns each summary into metrics.

    Also a picture and a video, once the ticks the summary announces have arrived, or
    `cfg.grace_s` after it arrived (what never came is reported as lost).
    """

    def __init__(self, cfg: MetricsConfig, recording: Any = None):
        self.cfg = cfg
        # A TelemetryRecording (or None): told of every accepted step and scored episode.
        self.recording = recording
        self.recording_errors = 0
        self.steps: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
        self.pending: dict[tuple[str, str, int], tuple[dict[str, Any], float]] = {}
        self.done: set[tuple[str, str, int]] = set()
        self.episodes: list[dict[str, Any]] = []
        self.bad_messages = 0
        self.bad_by_kind = {"step": 0, "summary": 0}
        self.bad_by_code: dict[str, int] = {}
        self.late_steps = 0  # steps of an episode that was already scored
        self.dropped_steps = 0  # over max_open_episodes / max_steps_per_episode
        self.duplicate_summaries = 0  # a summary of an episode already scored or parked
        self.unscorable: list[dict[str, Any]] = []  # valid summaries whose scoring failed

    def on_message(self, kind: str, payload: bytes) -> None:
        """Take one telemetry message: a step (`kind` "step") or a summary."""
        (self.on_step if kind == "step" else self.on_summary)(payload)

    def _bad(self, kind: str, error: ContractError) -> None:
        self.bad_messages += 1
        self.bad_by_kind[kind] += 1
        code = error.code.value
        self.bad_by_code[code] = self.bad_by_code.get(code, 0) + 1
        if self.bad_messages <= _LOG_FIRST or self.bad_messages % _LOG_EVERY == 0:
            log.warning("bad %s message #%d refused: %s", kind, self.bad_messages, error,
                        extra={"code": code, "field": error.field})

    def on_step(self, payload: bytes) -> None:
        """Decode a step message and keep its tensors for its episode; count a bad one."""
        try:
            tensors, meta = decode_step(payload)
        except ContractError as e:
            self._bad("step", e)
            return
        key = (meta["run"], meta["policy"], int(meta["episode"]))
        if key in self.done:
            self.late_steps += 1
            return
        held = self.steps.get(key)
        if held is None and len(self.steps) >= self.cfg.max_open_episodes:
            self.dropped_steps += 1
            return
        if held is not None and len(held) >= self.cfg.max_steps_per_episode:
            self.dropped_steps += 1
            return
        self.steps.setdefault(key, []).append(tensors)
        if self.recording is not None:
            self._record("on_step", key, tensors)
        tensors.pop("depth", None)  # only the recording shows it: not kept until scoring

    def idle(self) -> None:
        """No message for a while: the recording sends the ticks it holds."""
        if self.recording is not None:
            self._record("poll")

    def _record(self, method: str, *args: Any) -> None:
        """Pass on to the recording; its failure costs the recording, never the metrics."""
        try:
            getattr(self.recording, method)(*args)
        except Exception:
            self.recording_errors += 1
            if self.recording_errors <= _LOG_FIRST or self.recording_errors % _LOG_EVERY == 0:
                log.exception("rrd: %s failed (#%d)", method, self.recording_errors)

    def on_summary(self, payload: bytes, now: float | None = None) -> None:
        """Park the summary; `flush()` scores it."""
        try:
            summary = decode_summary(payload)
        except ContractError as e:
            self._bad("summary", e)
            return
        key = (summary["run"], summary["policy"], summary["episode"])
        if key in self.done or key in self.pending:
            self.duplicate_summaries += 1
            log.warning("summary of %s again: ignored", key)
            return
        self.pending[key] = (summary, time.monotonic() if now is None else now)

    def flush(self, now: float | None = None, force: bool = False) -> list[dict[str, Any]]:
        """Score every parked summary whose steps are all in or whose grace time is over.

        With `force`, all of them; returns the new episodes' metrics.
        """
        now = time.monotonic() if now is None else now
        scored = []
        for key, (summary, arrived) in list(self.pending.items()):
            announced = summary.get("ticks")
            complete = isinstance(announced, int) and len(self.steps.get(key, ())) >= announced
            if force or complete or now - arrived >= self.cfg.grace_s:
                del self.pending[key]
                self.done.add(key)
                steps = self.steps.pop(key, [])
                try:
                    scored.append(self._score(summary, steps))
                except Exception as e:  # e.g. a self-intersecting polygon, mixed image sizes
                    log.exception("episode %s could not be scored", key)
                    self.unscorable.append({"key": list(key), "error": repr(e)[:300]})
        return scored

    def _score(self, summary: dict[str, Any], steps: list[dict[str, Any]]) -> dict[str, Any]:
        steps = sorted(steps, key=lambda s: int(s["tick"][0]))
        m = episode_metrics(steps, summary, self.cfg.rule)
        m["ticks_received"] = len(steps)
        m["picture"] = m["video"] = None
        valid = _valid_mask(steps, summary, self.cfg.rule)
        try:  # the figures are extras: a failure there keeps the episode's numbers
            self._draw(summary, steps, m, valid)
        except Exception:
            log.exception("episode %s: picture or video failed", m["episode"])
        if self.recording is not None:
            self._record("on_scored", summary, steps, m, valid)
        self.episodes.append(m)
        return m

    def _draw(self, summary: dict[str, Any], steps: list[dict[str, Any]], m: dict,
              valid) -> None:
        from shapely.geometry import Polygon

        from gammapilot.client.report import count_rate_map, episode_picture, episode_video

        out = Path(self.cfg.out_dir)
        stem = f"{summary['run']}-{summary['policy']}-ep{summary['episode']}"
        pictures = self.cfg.pictures
        if pictures == "all" or (pictures == "failed" and not m["success"]):
            hits = [s["hit_xy"] for s in steps]
            covered = covered_area(hits, valid, m["footprint_radius_m"]) if steps else None
            episode_picture(out / f"{stem}.png", summary, steps, covered or Polygon(), m)
            m["picture"] = f"{stem}.png"
            if count_rate_map(out / f"{stem}-counts.png", summary, steps, m):
                m["count_map"] = f"{stem}-counts.png"
        if self.cfg.video:
            v = episode_video(out / f"{stem}.mp4", steps, float(summary["control_rate_hz"]))
            m["video"] = f"{stem}.mp4" if v else None
        if self.cfg.click_track and steps and all("counts" in s for s in steps):
            import numpy as np

            from gammapilot.client.click_track import write_click_track

            counts = np.array([int(s["counts"][0]) for s in steps])
            rng = np.random.default_rng([int(summary["episode"]), 0xC1C])
            m["clicks"] = write_click_track(out / f"{stem}.wav", counts,
                                            1.0 / float(summary["control_rate_hz"]), rng)
            m["click_track"] = f"{stem}.wav"

    def report(self) -> tuple[Path, list[dict[str, Any]]]:
        """Write the report of the episodes scored so far; return its Markdown file and the rows."""
        from gammapilot.client.report import write_report

        rows = policy_rows(self.episodes)
        radius = self.episodes[0]["footprint_radius_m"] if self.episodes else float("nan")
        md = write_report(
            self.cfg.out_dir,
            rows,
            self.episodes,
            {
                "footprint_radius_m": radius,
                "namespace": self.cfg.namespace,
                "bad_messages": self.bad_messages,
                "bad_steps": self.bad_by_kind["step"],
                "bad_summaries": self.bad_by_kind["summary"],
                "bad_by_code": dict(sorted(self.bad_by_code.items())),
                "duplicate_summaries": self.duplicate_summaries,
                "dropped_steps": self.dropped_steps,
                "unscorable_episodes": list(self.unscorable),
                "late_steps": self.late_steps,
                "incomplete_episodes": [list(k) for k in self.steps],
                "rrd": self.cfg.rrd,
                "rrd_errors": self.recording_errors,
            },
        )
        return md, rows


def _valid_mask(steps, summary, rule: CoverageRule):
    import numpy as np

    if not steps:
        return np.zeros(0, bool)
    standoff = np.array([float(s["standoff_m"][0]) for s in steps])
    tilt = np.array([float(s["tilt_rad"][0]) for s in steps])
    target = float(summary["standoff_target_m"])
    return rule.counts(standoff, tilt, target)


def run_metrics(
    cfg: MetricsConfig,
    ready: Any = None,
    progress: bool = True,
    stop: threading.Event | None = None,
) -> Collector:
    """Subscribe and collect until `expect` summaries, then return the collector.

    Collection also ends on timeout, idle, `stop` set, SIGINT or SIGTERM. The report in
    `cfg.out_dir` is rewritten each time episodes are scored and once more at the end. `ready`
    (a threading.Event) is set once the subscribers are declared.
    """
    from gammapilot.common.zenoh_config import ZenohSettings

    stop = threading.Event() if stop is None else stop
    settings = cfg.zenoh_settings or ZenohSettings()
    # a bad endpoint, file or TLS flag fails before any folder is made
    conf = settings.build("peer", cfg.listen, cfg.connect)
    recording = None
    if cfg.rrd:  # a missing viz extra fails here, before anything is written
        from gammapilot.client.telemetry_recording import TelemetryRecording

        recording = TelemetryRecording(cfg.rrd, cfg.scene_dir)
    try:
        return _collect(cfg, conf, Collector(cfg, recording), stop, ready, progress)
    finally:
        if recording is not None:
            recording.close()


def _collect(cfg: MetricsConfig, conf: Any, collector: Collector, stop: threading.Event,
             ready: Any, progress: bool) -> Collector:
    import zenoh
    from tqdm import tqdm

    inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=100_000)
    step_key = keys.rollout_step_key(cfg.namespace, cfg.run)
    summary_key = keys.rollout_summary_key(cfg.namespace, cfg.run)
    Path(cfg.out_dir).mkdir(parents=True, exist_ok=True)

    def scored(n: int) -> None:
        if n:
            bar.update(n)
            collector.report()

    with _stop_on_signals(stop), zenoh.open(conf) as session:
        # Zenoh's callback threads only queue the bytes; decoding and drawing happen here.
        sub_s = session.declare_subscriber(
            step_key, lambda s: inbox.put(("step", s.payload.to_bytes()))
        )
        sub_e = session.declare_subscriber(
            summary_key, lambda s: inbox.put(("summary", s.payload.to_bytes()))
        )
        if ready is not None:
            ready.set()
        bar = tqdm(
            total=cfg.expect or None,
            desc="episodes",
            unit="ep",
            disable=None if progress else True,  # None: off when stderr is not a terminal
            file=sys.stderr,
        )
        deadline = time.monotonic() + cfg.timeout_s
        last = None
        try:
            while time.monotonic() < deadline and not stop.is_set():
                if cfg.expect and len(collector.episodes) >= cfg.expect:
                    break
                if cfg.idle_s and last is not None and time.monotonic() - last > cfg.idle_s:
                    break
                try:
                    kind, payload = inbox.get(timeout=0.2)
                except queue.Empty:
                    collector.idle()
                    scored(len(collector.flush()))
                    continue
                last = time.monotonic()
                collector.on_message(kind, payload)
                scored(len(collector.flush()))
            while True:  # what already arrived still counts
                try:
                    kind, payload = inbox.get_nowait()
                except queue.Empty:
                    break
                collector.on_message(kind, payload)
            collector.flush(force=True)
        finally:
            collector.report()  # on every way out, an exception of ours included
            bar.close()
            sub_s.undeclare()
            sub_e.undeclare()
    return collector


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event):
    """Make SIGINT and SIGTERM set `stop` while the block runs.

    The loop then writes the report and returns. Only in the main thread, where Python delivers
    signals.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {}

    def handler(signum, frame):
        log.warning("%s: writing the report and stopping", signal.Signals(signum).name)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)
