"""Closed-loop ticks per second (render + policy + safety + IK + counts + telemetry), with the
cost of each part, on this machine.

Rows: the expert policy in process (no network: the harness's own cost) and, with --model, the
learned policy through the inference service over TCP loopback (started for each pass as its
own process), which is what `gammapilot rollout` runs: "service" as the harness runs it (the
request goes out, then the harness senses and asks the expert while the service computes, then
waits) and "service, one by one" (the harness waits for each answer before it does anything
else: a client without `submit`). Telemetry is encoded each tick (as when publishing).

Each pass runs every row on the same episodes in a process of its own; --rounds passes
alternate, so a noisy neighbour hits every row alike. --compare DIR adds the rows of the code in
DIR (another checkout, e.g. `git worktree add ../base main`), run by the same script with
PYTHONPATH=DIR, its passes interleaved with this checkout's: a before/after table from one run.

Columns: wall-clock Hz and ms per tick over the ticks; CPU ms per tick of the harness process
(time.process_time; on a shared machine this, unlike the wall clock, does not follow the
neighbours) and of the service process (from /proc); then each part's ms per tick as the
harness times it (--clock wall, the default; --clock cpu times the parts in CPU time:
`policy` is then the harness's own share of a call, the service's is in its column). `policy`
is what the loop waits for the answer, `expert` the expert's label, `checks` contact and the
probe axis' hit, `other` the rest (the tip pose, the stop rule, the record). A part a checkout
does not time shows "-".

With --handoff the episodes are the count-aware expert's (`rollout --refine gain`) and each
model gets a third row, "service + hand-off": the learned raster, then the planner's second
looks (RolloutConfig.handoff; its planning is the part `handoff`, its moves ask no model).

    nice -n 5 .venv/bin/python benchmarks/bench_rollout.py [--model runs/demo/policy.onnx] \
        [--episodes 0 1 2] [--rounds 2] [--compare ../base] [--clock wall] [--handoff]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

PARTS = ("render", "policy", "expert", "checks", "counts", "posterior", "handoff", "safety", "ik",
         "telemetry")
HERE = Path(__file__).resolve()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_of(pid: int) -> float:
    """User + system CPU time [s] of a process, from /proc (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _OneByOne:
    """A PolicyClient without `submit`: the scan policy asks it and waits (predict)."""

    def __init__(self, client):
        self._client = client

    def predict(self, obs):
        return self._client.predict(obs)

    def info(self):
        return self._client.info()


def _measure(make_policy, gen, episodes, clock: str, server_pid: int | None,
             posterior: bool = False, handoff: bool = False) -> dict:
    """Run the episodes; ticks, wall and CPU per tick (harness, server) and the parts."""
    import gammapilot.sim_harness.rollout as R
    from gammapilot.contract.telemetry import encode_step

    acc = {"ticks": 0, "wall": 0.0, "cpu": 0.0}
    orig_tick = R._EpisodeRun.tick

    def tick(self, t):
        w0, c0 = time.perf_counter(), time.process_time()
        try:
            return orig_tick(self, t)
        finally:
            acc["wall"] += time.perf_counter() - w0
            acc["cpu"] += time.process_time() - c0
            acc["ticks"] += 1

    def publish(kind, payload, episode):
        return encode_step(payload, "bench", episode, "x") if kind == "step" else None

    harness = R.Harness(gen, R.RolloutConfig(posterior=posterior, handoff=handoff), publish)
    for e in episodes:
        harness.draw(e)  # built before the timing (a checkout that keeps no draws re-draws)
    parts: dict[str, float] = {}
    R._EpisodeRun.tick = tick
    if clock == "cpu":  # the harness's own part timers read CPU time
        R.time = type("_CpuClock", (), {"perf_counter": staticmethod(time.process_time)})
    s0 = _cpu_of(server_pid) if server_pid else 0.0
    try:
        for e in episodes:
            s = harness.run_episode(make_policy(), e)
            for k, v in s["timing_ms_per_tick"].items():
                parts[k] = parts.get(k, 0.0) + v * s["ticks"]
    finally:
        R._EpisodeRun.tick = orig_tick
        R.time = time
        harness.close()
    s1 = _cpu_of(server_pid) if server_pid else 0.0
    return {**acc, "server_cpu": s1 - s0, "parts_ms_total": parts}


def worker(args: argparse.Namespace) -> None:
    """One pass of every row over the episodes, in this process; prints one JSON line."""
    import dataclasses

    from gammapilot.sim_harness.collect import GeneratorConfig
    from gammapilot.sim_harness.rollout import ExpertPolicy, ServicePolicy

    gen = GeneratorConfig()
    if args.handoff:  # the count-aware expert's episodes: its plan, and the hand-off's moves
        gen = dataclasses.replace(gen, refine=dataclasses.replace(gen.refine, move="gain"))
    variants = [False, True] if args.posterior else [False]

    def named(row: str, posterior: bool) -> str:
        return f"{row} + posterior" if posterior else row

    out = {named("expert (in process)", p): _measure(lambda: ExpertPolicy(gen.action_horizon),
                                                     gen, args.episodes, args.clock, None, p)
           for p in variants}
    from gammapilot.client.policy_client import PolicyClient

    for model in args.model:  # each model's service in turn, in this pass
        # one model's rows keep their plain names; with several, each names its file
        tag = "" if len(args.model) == 1 else f" {Path(model).stem}"
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        proc = subprocess.Popen(
            [sys.executable, "-m", "gammapilot", "serve", "--model", model, "--listen",
             endpoint, "--metrics-port", "0", *args.serve_arg],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        try:
            with PolicyClient(connect=endpoint, timeout_s=30.0) as client:
                spec = client.wait_ready(120.0)["spec"]
                g = dataclasses.replace(gen, image_height=int(spec["height"]),
                                        image_width=int(spec["width"]),
                                        action_horizon=int(spec["action_horizon"]))
                rows = {f"service{tag}": lambda: ServicePolicy(client),
                        f"service{tag}, one by one": lambda: ServicePolicy(_OneByOne(client))}
                for name, make in rows.items():
                    for p in variants:  # with and without, side by side in this pass
                        out[named(name, p)] = _measure(make, g, args.episodes, args.clock,
                                                       proc.pid, p)
                if args.handoff:  # the learned raster, then the planner's second looks
                    out[f"service{tag} + hand-off"] = _measure(
                        rows[f"service{tag}"], g, args.episodes, args.clock, proc.pid,
                        handoff=True)
        finally:
            proc.terminate()
            proc.wait(10)
    print("RESULT " + json.dumps(out), flush=True)


def _run_pass(tree: Path | None, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, str(HERE), "--worker", "--clock", args.clock,
           "--episodes", *map(str, args.episodes)]
    for model in args.model:
        cmd += ["--model", str(Path(model).resolve())]
    cmd += [f"--serve-arg={a}" for a in args.serve_arg]
    if args.posterior:
        cmd.append("--posterior")
    if args.handoff:
        cmd.append("--handoff")
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run(cmd, env=env, cwd=tree or Path.cwd(), capture_output=True, text=True)
    lines = [x for x in r.stdout.splitlines() if x.startswith("RESULT ")]
    if r.returncode or not lines:
        where = "this checkout" if tree is None else tree
        last = (r.stderr.strip().splitlines() or ["no output"])[-1]
        raise SystemExit(f"bench_rollout: a pass failed ({where}): {last}")
    return json.loads(lines[-1][len("RESULT "):])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", action="append", default=[],
                    help="an exported policy.onnx for the service rows (repeat: each model's "
                    "rows in the same pass, e.g. a count-aware model beside the shipped one)")
    ap.add_argument("--episodes", type=int, nargs="+", default=[0, 1],
                    help="held-out episodes of every row (default 0 1)")
    ap.add_argument("--rounds", type=int, default=1, help="passes per checkout, alternated")
    ap.add_argument("--compare", default=None, metavar="DIR",
                    help="another checkout whose rows are interleaved with this one's")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="what the per-part columns measure (default wall)")
    ap.add_argument("--serve-arg", action="append", default=[], metavar="FLAG",
                    help="an extra `gammapilot serve` flag (repeat; write --serve-arg=--flag)")
    ap.add_argument("--posterior", action="store_true",
                    help="also each row with the node posterior updated every tick "
                    "(RolloutConfig.posterior; its part: posterior)")
    ap.add_argument("--handoff", action="store_true",
                    help="the count-aware expert's episodes (rollout --refine gain), and with "
                    "--model a row 'service + hand-off' (RolloutConfig.handoff; its plan: the "
                    "part handoff)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return
    if args.rounds < 1:
        raise SystemExit("bench_rollout: --rounds must be >= 1")
    trees: list[tuple[str, Path | None]] = [("this", None)]
    if args.compare:
        other = Path(args.compare).resolve()
        if not (other / "sim_harness" / "rollout.py").is_file():
            raise SystemExit(f"bench_rollout: --compare {other} is not a gammapilot checkout")
        trees.insert(0, (other.name, other))
    totals: dict[tuple[str, str], dict] = {}
    for r in range(args.rounds):
        for label, tree in trees if r % 2 == 0 else trees[::-1]:
            for row, m in _run_pass(tree, args).items():
                t = totals.setdefault((label, row), {"ticks": 0, "wall": 0.0, "cpu": 0.0,
                                                     "server_cpu": 0.0, "parts": {}})
                for k in ("ticks", "wall", "cpu", "server_cpu"):
                    t[k] += m[k]
                for k, v in m["parts_ms_total"].items():
                    t["parts"][k] = t["parts"].get(k, 0.0) + v
    _print(totals, args, len(trees) > 1)


def _print(totals: dict, args: argparse.Namespace, compared: bool) -> None:
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"cores: {os.cpu_count()}, episodes {args.episodes}, {args.rounds} round(s), "
          f"parts: {args.clock} clock, load average at the end {load}")
    w = max([22, *(len(row) for _, row in totals)])
    head = (f"{'code':10s} " if compared else "") + (
        f"{'policy':{w}s} {'ticks':>5s} {'Hz':>6s} {'ms/tick':>7s} {'CPU ms':>7s} "
        f"{'svc CPU':>7s} " + " ".join(f"{c:>{max(7, len(c))}s}" for c in (*PARTS, "other")))
    print(head)
    for (label, row), t in totals.items():
        n = max(t["ticks"], 1)
        ms = 1000 * t["wall"] / n
        parts = {k: v / n for k, v in t["parts"].items()}
        shown = [f"{parts[c]:{max(7, len(c))}.2f}" if c in parts else f"{'-':>{max(7, len(c))}s}"
                 for c in PARTS]
        other = (1000 * (t["wall"] if args.clock == "wall" else t["cpu"]) / n
                 - sum(parts.get(c, 0.0) for c in PARTS))
        svc = f"{1000 * t['server_cpu'] / n:7.2f}" if t["server_cpu"] else f"{'-':>7s}"
        print((f"{label:10s} " if compared else "")
              + f"{row:{w}s} {t['ticks']:5d} {1000 / ms:6.1f} {ms:7.2f} "
              f"{1000 * t['cpu'] / n:7.2f} {svc} " + " ".join(shown) + f" {other:7.2f}")
    print("(ms per tick; Hz and ms/tick: wall clock over the ticks; CPU ms: the harness "
          "process; svc CPU: the service process)")


if __name__ == "__main__":
    main()
