"""The metrics client over loopback Zenoh: malformed telemetry is counted, never fatal, and the
report survives SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest
import zenoh

from gammapilot.client.metrics import episode_metrics
from gammapilot.client.metrics_client import MetricsConfig, run_metrics
from gammapilot.contract import keys
from gammapilot.contract.errors import ContractError
from gammapilot.contract.telemetry import decode_step, decode_summary, encode_step, encode_summary
from tests.service_fixtures import REPO, end_process, endpoint, free_port, wait_until
from tests.test_metrics import steps_along, summary

TICKS = 41


def real_episode(run: str, episode: int, ticks: int = TICKS):
    """(step tensors, summary) of a well-formed episode; each episode at its own y."""
    steps = []
    for s in steps_along(np.linspace(0, 0.04, ticks), 0.01 + 0.005 * episode):
        steps.append({**s, "tick": s["tick"].astype(np.int64), "K": np.eye(3),
                      "T_world_cam": np.eye(4)})
    return steps, summary(run=run, episode=episode, ticks=ticks)


class Publisher:
    """A peer session connected to the metrics client, publishing steps and summaries of one
    run key with congestion control BLOCK (nothing dropped on the way)."""

    def __init__(self, port: int, run: str):
        from gammapilot.common.zenoh_config import ZenohSettings

        self.session = zenoh.open(ZenohSettings(connect=(endpoint(port),)).build())
        block = zenoh.CongestionControl.BLOCK
        self.step = self.session.declare_publisher(keys.rollout_step_key(run=run),
                                                   congestion_control=block)
        self.summary = self.session.declare_publisher(keys.rollout_summary_key(run=run),
                                                      congestion_control=block)
        wait_until(lambda: (self.step.matching_status.matching
                            and self.summary.matching_status.matching),
                   "the metrics client's subscribers match", 20)

    def episode(self, steps, body, run: str, episode: int, send_steps: int | None = None):
        for s in steps[:send_steps]:
            self.step.put(encode_step(s, run, episode, body["policy"]))
        self.summary.put(encode_summary(body))

    def close(self):
        self.session.close()


def _invalid(kind: str, data: bytes) -> bool:
    try:
        (decode_step if kind == "step" else decode_summary)(data)
    except ContractError:
        return True
    return False


def malformed(rng: np.random.Generator, n: int, run: str, episode: int):
    """n (kind, bytes) messages that break the telemetry schema: random bytes, valid messages
    with flipped bytes, and messages that parse but carry wrong types, shapes or ranges -
    many of them under a real episode's key, where a lax client would mix them in."""
    steps, body = real_episode(run, episode)
    good_step = encode_step(steps[0], "fuzz", 0, "service")
    good_summary = encode_summary({**body, "run": "fuzz"})
    wrong_values = [
        ("episode", "x"), ("episode", -3), ("episode", True), ("ticks", "41"), ("ticks", 2.5),
        ("polygon_xy", "square"), ("polygon_xy", [[0, 0], [1]]), ("planned_hits_xy", {"a": 1}),
        ("standoff_target_m", float("nan")), ("swath_spacing_m", -1), ("policy", None),
        ("run", "../x"), ("control_rate_hz", [10]), ("duration_s", 1e400),
    ]
    bad_tensors = [
        ("tick", np.array([-1], np.int64)), ("tick", np.array([1.0])),
        ("hit_xy", np.zeros(3)), ("flags", np.full(7, 9, np.uint8)),
        ("tip_pose_world", np.full(7, np.nan)), ("tilt_rad", np.array([7.0])),
        ("pred_delta", np.zeros(7)), ("K", np.zeros((2, 2))),
    ]
    out = []
    while len(out) < n:
        kind = "step" if rng.random() < 0.5 else "summary"
        how = rng.integers(4)
        if how == 0:  # random bytes
            data = rng.bytes(int(rng.integers(0, 600)))
        elif how == 1:  # a valid message with a few bytes flipped
            data = bytearray(good_step if kind == "step" else good_summary)
            for i in rng.integers(0, min(len(data), 400), int(rng.integers(1, 6))):
                data[i] = int(rng.integers(256))
            data = bytes(data)
        elif how == 2 and kind == "summary":  # valid JSON, a field of the wrong type or range
            field, value = wrong_values[rng.integers(len(wrong_values))]
            data = json.dumps({**body, field: value, "protocol": "1",
                               "kind": "rollout_summary"}).encode()
        elif how == 2:  # a well-formed safetensors step, one tensor of the wrong kind
            import safetensors.numpy

            key, value = bad_tensors[rng.integers(len(bad_tensors))]
            meta = {"protocol": "1", "kind": "rollout_step", "run": run,
                    "episode": str(episode), "policy": "service"}
            data = safetensors.numpy.save({**steps[1], key: value}, metadata=meta)
        elif kind == "summary":  # valid JSON that is no summary, or lacks a field
            body_missing = {k: v for k, v in body.items() if k != "scene"}
            choices = [b"[]", b"null", b"3", b'"x"', json.dumps(body_missing).encode(),
                       json.dumps({**body, "kind": "rollout_summary", "protocol": "1",
                                   "episode": "x"}).encode()]
            data = choices[rng.integers(len(choices))]
        else:  # a real step under a real key with metadata that breaks the schema
            meta = [("x", "service"), ("-1", "service"), ("1", "a/b"), ("1e3", "service")]
            ep, policy = meta[rng.integers(len(meta))]
            import safetensors.numpy

            data = safetensors.numpy.save(steps[2], metadata={
                "protocol": "1", "kind": "rollout_step", "run": run, "episode": ep,
                "policy": policy})
        if _invalid(kind, data):  # a flip that happens to leave a valid message is skipped
            out.append((kind, data))
    return out


def test_ten_thousand_malformed_messages_between_episodes_leave_every_episode_scored(tmp_path):
    port = free_port()
    n_real, per_gap = 4, 2600
    cfg = MetricsConfig(connect=(), listen=(endpoint(port),), expect=n_real, timeout_s=300,
                        out_dir=str(tmp_path), video=False, grace_s=600)
    ready, box = threading.Event(), {}
    worker = threading.Thread(
        target=lambda: box.setdefault("c", run_metrics(cfg, ready=ready, progress=False)),
        daemon=True,
    )
    worker.start()
    assert ready.wait(30)
    rng = np.random.default_rng(12)
    pub = Publisher(port, "real")
    sent_bad, expected = 0, {}
    try:
        for e in range(n_real):
            for kind, data in malformed(rng, per_gap, "real", e):
                (pub.step if kind == "step" else pub.summary).put(data)
                sent_bad += 1
            steps, body = real_episode("real", e)
            pub.episode(steps, body, "real", e)
            expected[e] = episode_metrics(steps, body)
        worker.join(120)
        assert not worker.is_alive()
    finally:
        pub.close()
    c = box["c"]
    assert sent_bad >= 10_000
    # Every bad message that reached the client before the last episode was counted: the last
    # episode's steps and summary follow them on the same two keys.
    assert c.bad_messages == sent_bad
    assert c.bad_by_kind["step"] + c.bad_by_kind["summary"] == sent_bad
    assert sorted(e["episode"] for e in c.episodes) == list(range(n_real))
    for m in c.episodes:
        want = expected[m["episode"]]
        assert m["ticks_received"] == TICKS
        assert m["coverage"] == pytest.approx(want["coverage"])
        assert m["distance_error_m"] == pytest.approx(want["distance_error_m"])
    report = json.loads((tmp_path / "report.json").read_text())
    assert len(report["episodes"]) == n_real and report["meta"]["bad_messages"] == sent_bad
    assert report["meta"]["incomplete_episodes"] == []
    print(f"\nmalformed sent {sent_bad}, counted {c.bad_messages} {c.bad_by_kind} "
          f"{c.bad_by_code}; episodes scored {len(c.episodes)} of {n_real}")


def test_sigterm_writes_the_report_with_every_episode_it_had(tmp_path):
    port = free_port()
    out = tmp_path / "report"
    proc = subprocess.Popen(
        [sys.executable, "-m", "gammapilot", "metrics", "--listen", endpoint(port), "--connect",
         "", "--out-dir", str(out), "--no-video", "--grace-s", "600", "--timeout-s", "300"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    pub = None
    try:
        pub = Publisher(port, "r")
        pub.summary.put(b'{"kind": "rollout_summary", "protocol": "1", "episode": "x"}')
        for e, sent in ((0, TICKS), (1, TICKS - 2), (2, TICKS)):  # 1 waits for its last 2
            steps, body = real_episode("r", e)
            pub.episode(steps, body, "r", e, send_steps=sent)
        # Episode 2's summary follows 1's on the same key, so once 2 is in the report, 1 is
        # parked in the client; the report is written as episodes complete.
        def scored_0_and_2() -> bool:
            assert proc.poll() is None, proc.stderr.read()[-2000:]
            try:
                report = json.loads((out / "report.json").read_text())
            except (FileNotFoundError, json.JSONDecodeError):
                return False
            return {e["episode"] for e in report["episodes"]} == {0, 2}

        wait_until(scored_0_and_2, "episodes 0 and 2 in the report", 60)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    finally:
        end_process(proc, pub)
    assert proc.returncode == 0, proc.stderr.read()[-2000:]
    report = json.loads((out / "report.json").read_text())
    got = {e["episode"]: e["ticks_received"] for e in report["episodes"]}
    assert got == {0: TICKS, 1: TICKS - 2, 2: TICKS}
    assert report["meta"]["bad_messages"] == 1 and report["meta"]["bad_summaries"] == 1
    assert not list(out.glob(".report.json.*"))  # no temporary file left behind
