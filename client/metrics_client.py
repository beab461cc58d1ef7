"""`gammapilot metrics`: subscribe to rollout telemetry (possibly from another machine), compute
the closed-loop metrics per episode and write the report."""

from __future__ import annotations

import dataclasses
import queue
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from client.metrics import CoverageRule, covered_area, episode_metrics, policy_rows
from contract import keys
from contract.errors import ContractError
from contract.telemetry import decode_step, decode_summary


@dataclasses.dataclass
class MetricsConfig:
    """Where to listen and what to wait for. expect: episode summaries to wait for (0: until
    timeout_s); idle_s: stop this long after the last message once one has arrived."""

    connect: Sequence[str] = ("tcp/127.0.0.1:7447",)
    listen: Sequence[str] = ()
    namespace: str = keys.DEFAULT_NAMESPACE
    run: str | None = None  # only this run (default: every run)
    expect: int = 0
    timeout_s: float = 600.0
    idle_s: float = 0.0
    out_dir: str = "runs/report"
    video: bool = True
    # Zenoh keeps order per key, not across keys: an episode's summary can overtake its last
    # steps. A summary waits this long for the ticks it announces before it is scored.
    grace_s: float = 2.0
    rule: CoverageRule = dataclasses.field(default_factory=CoverageRule)


class Collector:
    """Accumulates decoded steps per episode and turns each summary into metrics (+ picture
    and video) once the ticks the summary announces have arrived, or `cfg.grace_s` after it
    arrived (what never came is reported as lost)."""

    def __init__(self, cfg: MetricsConfig):
        self.cfg = cfg
        self.steps: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
        self.pending: dict[tuple[str, str, int], tuple[dict[str, Any], float]] = {}
        self.done: set[tuple[str, str, int]] = set()
        self.episodes: list[dict[str, Any]] = []
        self.bad_messages = 0
        self.late_steps = 0  # steps of an episode that was already scored

    def on_message(self, kind: str, payload: bytes) -> None:
        (self.on_step if kind == "step" else self.on_summary)(payload)

    def on_step(self, payload: bytes) -> None:
        try:
            tensors, meta = decode_step(payload)
        except ContractError:
            self.bad_messages += 1
            return
        key = (meta["run"], meta["policy"], int(meta["episode"]))
        if key in self.done:
            self.late_steps += 1
            return
        self.steps.setdefault(key, []).append(tensors)

    def on_summary(self, payload: bytes, now: float | None = None) -> None:
        """Park the summary; `flush()` scores it."""
        try:
            summary = decode_summary(payload)
        except ContractError:
            self.bad_messages += 1
            return
        key = (summary["run"], summary["policy"], int(summary["episode"]))
        self.pending[key] = (summary, time.monotonic() if now is None else now)

    def flush(self, now: float | None = None, force: bool = False) -> list[dict[str, Any]]:
        """Score every parked summary whose steps are all in, whose grace time is over, or
        all of them (`force`); returns the new episodes' metrics."""
        now = time.monotonic() if now is None else now
        scored = []
        for key, (summary, arrived) in list(self.pending.items()):
            announced = summary.get("ticks")
            complete = isinstance(announced, int) and len(self.steps.get(key, ())) >= announced
            if force or complete or now - arrived >= self.cfg.grace_s:
                del self.pending[key]
                self.done.add(key)
                scored.append(self._score(summary, self.steps.pop(key, [])))
        return scored

    def _score(self, summary: dict[str, Any], steps: list[dict[str, Any]]) -> dict[str, Any]:
        steps = sorted(steps, key=lambda s: int(s["tick"][0]))
        m = episode_metrics(steps, summary, self.cfg.rule)
        m["ticks_received"] = len(steps)
        out = Path(self.cfg.out_dir)
        stem = f"{summary['run']}-{summary['policy']}-ep{summary['episode']}"
        from client.report import episode_picture, episode_video

        valid = _valid_mask(steps, summary, self.cfg.rule)
        hits = [s["hit_xy"] for s in steps]
        covered = covered_area(hits, valid, m["footprint_radius_m"]) if steps else None
        from shapely.geometry import Polygon

        episode_picture(out / f"{stem}.png", summary, steps, covered or Polygon(), m)
        m["picture"] = f"{stem}.png"
        if self.cfg.video:
            v = episode_video(out / f"{stem}.mp4", steps, float(summary["control_rate_hz"]))
            m["video"] = f"{stem}.mp4" if v else None
        self.episodes.append(m)
        return m

    def report(self) -> tuple[Path, list[dict[str, Any]]]:
        from client.report import write_report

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
                "late_steps": self.late_steps,
                "incomplete_episodes": [list(k) for k in self.steps],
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
    return (np.abs(standoff - target) <= rule.standoff_tol_m) & (tilt <= rule.max_tilt_rad)


def run_metrics(cfg: MetricsConfig, ready: Any = None, progress: bool = True) -> Collector:
    """Subscribe, collect until `expect` summaries (or timeout / idle), then return the
    collector (its report is written by the caller or by `report()`). `ready` (a
    threading.Event) is set once the subscribers are declared."""
    import zenoh
    from tqdm import tqdm

    from client.zenoh_config import zenoh_config

    inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=100_000)
    run = cfg.run
    step_key = keys.rollout_step_key(cfg.namespace, run)
    summary_key = keys.rollout_summary_key(cfg.namespace, run)
    collector = Collector(cfg)
    conf = zenoh_config(cfg.connect, cfg.listen)  # a bad endpoint fails before any folder
    Path(cfg.out_dir).mkdir(parents=True, exist_ok=True)
    with zenoh.open(conf) as session:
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
            while time.monotonic() < deadline:
                if cfg.expect and len(collector.episodes) >= cfg.expect:
                    break
                if cfg.idle_s and last is not None and time.monotonic() - last > cfg.idle_s:
                    break
                try:
                    kind, payload = inbox.get(timeout=0.2)
                except queue.Empty:
                    bar.update(len(collector.flush()))
                    continue
                last = time.monotonic()
                collector.on_message(kind, payload)
                bar.update(len(collector.flush()))
            while True:  # what already arrived still counts
                try:
                    kind, payload = inbox.get_nowait()
                except queue.Empty:
                    break
                collector.on_message(kind, payload)
            bar.update(len(collector.flush(force=True)))
        finally:
            bar.close()
            sub_s.undeclare()
            sub_e.undeclare()
    return collector
