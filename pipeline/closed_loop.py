"""Closed-loop evaluation of exported policies through the inference service, as a user runs it.

For each model, `gammapilot serve` in its own process, `gammapilot metrics` listening and
`gammapilot rollout` on the same held-out episodes (the expert and zero references once, beside
the first model). One table: success, coverage against the expert, errors, time, how each
episode ended and, from the probe's counts, the nodes found (>= 1 MBq at <= 2 cm), the median
localisation error and the false positives per episode.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

from gammapilot.common.atomic import atomic_write_text

COLUMNS = (("success", "success_rate", "{:.0%}"),
           ("coverage vs expert %", "coverage_vs_expert_pct", "{:.1f}"),
           ("dist. err. cm", "distance_error_cm", "{:.2f}"),
           ("angle err. deg", "angle_error_deg", "{:.1f}"), ("tilt deg", "tilt_deg", "{:.1f}"),
           ("ticks uncounted %", "uncounted_pct", "{:.1f}"),
           ("duration s", "duration_s", "{:.1f}"), ("contacts", "contacts", "{}"),
           ("done", "ends_done", "{}"), ("stopped", "ends_stopped", "{}"),
           ("time limit", "ends_time_limit", "{}"), ("lost", "ends_lost", "{}"),
           # from the probe's counts (client/localise.py): nodes >= 1 MBq at <= 2 cm
           ("nodes", "nodes_detectable", "{}"), ("nodes found", "detection_rate", "{:.0%}"),
           ("loc. err. mm", "localisation_error_mm", "{:.1f}"),
           ("false pos./ep.", "false_positives_per_episode", "{:.2f}"))
STOP_RULES = ("auto", "done", "motion", "both")
REFERENCES = ("expert", "zero")


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """One policy to roll out: its label in the table, the ONNX file, and how the client runs it.

    The client's options are `gammapilot rollout`'s --stop-rule, --orientation,
    --done-threshold and --done-ticks.
    """

    label: str
    path: Path
    stop_rule: str = "auto"
    orientation: str = "policy"
    rollout_args: tuple[str, ...] = ()


def parse_model(text: str) -> ModelSpec:
    """Parse a --model value into a ModelSpec.

    Raises ValueError naming --model and the field otherwise.

    Args:
        text: LABEL=PATH[:RULE[:ORIENTATION[:THRESHOLD[:TICKS]]]], e.g.
            `scan=models/scan-v1.onnx:done` or `tuned=runs/policy.onnx:done:policy:0.35:2`; a
            bare PATH takes the file's stem as label. THRESHOLD is a probability in (0, 1],
            TICKS a count of ticks, ORIENTATION may be limitDEG (a tilt limit [deg]).
    """
    label, sep, rest = text.partition("=")
    if not sep:
        label, rest = Path(text.split(":")[0]).stem, text
    if not label:
        raise ValueError(f"--model: expected LABEL=PATH[:STOP_RULE[:ORIENTATION[:THRESHOLD"
                         f"[:TICKS]]]], got {text!r}")
    if not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", label):
        raise ValueError(f"--model {label}: a label is 1-64 of A-Z a-z 0-9 _ . - (a Zenoh key "
                         "chunk)")
    if label in REFERENCES:
        raise ValueError(f"--model {label}: {label!r} is a reference policy's name; choose "
                         "another label")
    path, *fields = rest.split(":")
    if len(fields) > 4:
        raise ValueError(f"--model {label}: at most RULE:ORIENTATION:THRESHOLD:TICKS after the "
                         f"path, got {':'.join(fields)!r}")
    rule, orientation, threshold, ticks = (fields + [""] * 4)[:4]
    rule, orientation = rule or "auto", orientation or "policy"
    if rule not in STOP_RULES:
        raise ValueError(f"--model {label}: the stop rule must be one of {', '.join(STOP_RULES)},"
                         f" got {rule!r}")
    extra: list[str] = []
    limit = re.fullmatch(r"limit(\d+(?:\.\d+)?)?", orientation)
    if limit:
        orientation = "limit"
        extra += ["--tilt-limit-deg", limit.group(1)] if limit.group(1) else []
    elif orientation not in ("policy", "surface"):
        raise ValueError(f"--model {label}: the orientation must be policy, surface, limit or "
                         f"limitDEG (e.g. limit12), got {orientation!r}")
    if threshold:
        try:
            ok = 0 < float(threshold) <= 1
        except ValueError:
            ok = False
        if not ok:
            raise ValueError(f"--model {label}: the done threshold must be a number in (0, 1], "
                             f"got {threshold!r}")
        extra += ["--done-threshold", threshold]
    if ticks:
        if not ticks.isdigit() or int(ticks) < 1:
            raise ValueError(f"--model {label}: the done ticks must be an integer >= 1, got "
                             f"{ticks!r}")
        extra += ["--done-ticks", ticks]
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"--model {label}: {p} is a folder; give the .onnx file")
    if not p.is_file():
        raise ValueError(f"--model {label}: {p} does not exist")
    return ModelSpec(label, p, rule, orientation, tuple(extra))


def gammapilot_command(*args: str) -> list[str]:
    """Return `gammapilot ARGS` with this interpreter (the same installation, venv or not)."""
    return [sys.executable, "-m", "gammapilot", *args]


def free_port() -> int:
    """Return a TCP port free on 127.0.0.1 now (the service binds it a moment later)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _finite(v: Any) -> bool:
    return v is not None and not (isinstance(v, float) and not math.isfinite(v))


def table(rows: list[dict[str, Any]]) -> str:
    """Format the rows of report.json's `policies` as one Markdown table.

    Args:
        rows: The policy rows (policy, episodes and the COLUMNS' figures).
    """
    head = "| policy | episodes | " + " | ".join(c[0] for c in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    for r in rows:
        cells = [fmt.format(r[k]) if _finite(r.get(k)) else "n/a" for _, k, fmt in COLUMNS]
        lines.append(f"| {r['policy']} | {r['episodes']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


@dataclasses.dataclass
class Evaluation:
    """What `evaluate` rolls out: the episodes, where, and how patiently.

    The episodes are held out of every dataset of `seed`; query_timeout_s is the most one
    inference query may take [s].
    """

    episodes: int = 50
    seed: int = 0
    references: bool = True
    stream: str = "held_out"  # rollout --stream: "valid" to tune, never the held-out draws
    scene_args: tuple[str, ...] = ()  # rollout's --scene / --mesh and placement flags
    query_timeout_s: float = 10.0
    video: bool = False
    pictures: str = "all"  # metrics --pictures: which episodes get their PNGs
    progress: bool = True  # the rollout's progress bar on the terminal (else into the log)
    perturb: tuple[str, ...] = ()  # rollout's --perturb values (sim_harness.perturbation)
    step_anchor: str = "command"  # rollout's --step-anchor (ScanPolicyConfig.step_anchor)
    workers: int = 1  # rollout's --workers: episodes at once against the one service
    refine: str = "none"  # rollout's --refine: the expert's plan with its count-aware moves
    handoff: bool = False  # rollout's --handoff: the planner's second looks after the stop
    refine_set: tuple[str, ...] = ()  # rollout's --refine-set values (KEY=VALUE)
    handoff_set: tuple[str, ...] = ()  # rollout's --handoff-set values (KEY=VALUE)
    # which references run beside the first model (with `references`)
    reference_policies: tuple[str, ...] = REFERENCES


def run_model(model: ModelSpec, ev: Evaluation, out: Path, refs: bool,
              log: Path | None = None) -> list[dict[str, Any]]:
    """Serve one model, roll it out, collect its report (under out/<label>).

    Returns the report's policy rows. Raises RuntimeError naming the step that failed.

    Args:
        model: The policy to roll out.
        ev: The episodes and settings.
        out: The folder the model's report goes under.
        refs: Roll out the expert and zero references too.
        log: The commands' log file (default out/<label>/closed_loop.log).
    """
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    report = out / model.label
    report.mkdir(parents=True, exist_ok=True)
    logf = open(log or report / "closed_loop.log", "w")  # noqa: SIM115 (closed in finally)
    serve = subprocess.Popen(
        gammapilot_command("serve", "--model", str(model.path), "--listen", endpoint,
                           "--metrics-port", "0", "--log-level", "warning"),
        env=env, stdout=logf, stderr=logf)
    metrics = None
    try:
        health = subprocess.run(gammapilot_command("health", "--connect", endpoint, "--wait",
                                                   "60", "--quiet"),
                                env=env, stdout=logf, stderr=subprocess.STDOUT)
        if health.returncode != 0:
            raise RuntimeError(f"{model.label}: the service did not come up for {model.path} "
                               f"(see {logf.name})")
        expect = ev.episodes * (1 + len(ev.reference_policies) * refs)
        metrics = subprocess.Popen(
            gammapilot_command("metrics", "--connect", endpoint, "--expect", str(expect),
                               "--timeout-s", "7200", "--out-dir", str(report / "report"),
                               "--pictures", ev.pictures, *([] if ev.video else ["--no-video"])),
            env=env, stdout=logf, stderr=logf)
        args = ["rollout", "--episodes", str(ev.episodes), "--connect", endpoint, "--seed",
                str(ev.seed), "--stream", ev.stream, "--wait-metrics-s", "30",
                "--require-metrics", "--label", model.label, "--stop-rule", model.stop_rule,
                "--orientation", model.orientation, "--run", "closed-loop", "--timeout-s",
                str(ev.query_timeout_s), *model.rollout_args, *ev.scene_args,
                *([] if ev.video else ["--no-images"]), "--no-references",
                "--policy", ",".join(["service", *(ev.reference_policies if refs else ())]),
                *(a for spec in ev.perturb for a in ("--perturb", spec)),
                "--step-anchor", ev.step_anchor, "--workers", str(ev.workers),
                *(["--refine", ev.refine] if ev.refine != "none" else []),
                *(["--handoff"] if ev.handoff else []),
                *(a for kv in ev.refine_set for a in ("--refine-set", kv)),
                *(a for kv in ev.handoff_set for a in ("--handoff-set", kv))]
        # the rollout's progress bar goes to the terminal; its stdout lines to the log
        rollout = subprocess.run(gammapilot_command(*args), env=env, stdout=logf,
                                 stderr=None if ev.progress else logf)
        if rollout.returncode != 0:
            raise RuntimeError(f"{model.label}: the rollout failed (exit {rollout.returncode}; "
                               f"see {logf.name})")
        try:
            code = metrics.wait(timeout=600)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"{model.label}: the metrics client did not finish within 600 s "
                               "of the last episode") from None
        if code != 0:
            raise RuntimeError(f"{model.label}: the metrics client failed (exit {code}; see "
                               f"{logf.name})")
        return json.loads((report / "report" / "report.json").read_text())["policies"]
    finally:
        for proc in (metrics, serve):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    proc.kill()
        logf.close()


def evaluate(models: list[ModelSpec], ev: Evaluation, out: str | Path,
             echo: bool = True) -> list[dict[str, Any]]:
    """Roll out each model on the same held-out episodes, then the references.

    Writes out/table.md and out/table.json (the rows) and returns the rows, models first.

    Args:
        models: The policies, each with a label of its own.
        ev: The episodes and settings.
        out: The folder to write into.
        echo: Print each model's row as it is done.
    """
    if not models:
        raise ValueError("--model: give at least one model")
    labels = [m.label for m in models]
    if len(set(labels)) != len(labels):
        raise ValueError(f"--model: labels must differ, got {', '.join(labels)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    refs: list[dict[str, Any]] = []
    for i, m in enumerate(models):
        got = run_model(m, ev, out, refs=i == 0 and ev.references)
        mine = [r for r in got if r["policy"] == m.label]
        rows += mine
        if i == 0:
            refs = [r for r in got if r["policy"] in REFERENCES]
        if echo:
            print(table(mine).splitlines()[-1], flush=True)
    rows += refs
    text = table(rows)
    atomic_write_text(out / "table.md", text + "\n")
    atomic_write_text(out / "table.json", json.dumps(
        {"episodes": ev.episodes, "seed": ev.seed, "stream": ev.stream,
         "scene_args": list(ev.scene_args), "perturb": list(ev.perturb),
         "step_anchor": ev.step_anchor, "workers": ev.workers,
         "models": [{"label": m.label, "path": str(m.path), "stop_rule": m.stop_rule,
                     "orientation": m.orientation, "rollout_args": list(m.rollout_args)}
                    for m in models],
         "rows": rows}, indent=1, sort_keys=True) + "\n")
    return rows
