"""Does `gammapilot metrics --rrd` slow the closed loop? The loop with the metrics client
recording and without, side by side in one interleaved run: each round runs the same episodes
twice, once per mode (the order alternating from round to round: ABBA...), the harness in this
process (the expert policy, real rendering, IK and the probe's counts; telemetry published over
loopback Zenoh with congestion control BLOCK, as `gammapilot rollout` does) and the metrics
client as its own process (`gammapilot metrics`, with or without --rrd), as a user runs them.

    .venv/bin/python benchmarks/bench_rrd_closed_loop.py [--rounds 3] [--episodes 1] \\
        [--scene 0] [--image-size 128] [--depth] [--baseline DIR]

--baseline DIR also times the metrics client of another checkout (e.g. `git worktree add
/tmp/base main`), both modes, in the same rounds: a before/after of the client in one run.

Per mode, the median over rounds of: the harness's ticks per second and wall ms per tick (the
episodes only, the world built beforehand) and how much of the tick it spent publishing
(where a client that falls behind would hold it up: BLOCK waits), its CPU ms per tick (this
process, Zenoh's threads included), the metrics client's CPU ms per tick while the ticks ran
(decoding and, with --rrd, recording; its start-up left out) and its CPU seconds per episode
after the last tick (any backlog, scoring with localisation, the report's pictures, with
--rrd the scene, covered area and count-rate map, closing the file), how long after the last
tick it finished, the client's CPU in all per tick (the two together: how the client's work
splits between them depends on when it scored), and the recording's size per tick. The
harness runs as fast as it can, faster than the 10 Hz a real robot runs at, so the client is
pressed harder here than in use.
Wall times stretch with the machine's load; the CPU times much less.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
MODES = ("no rrd", "rrd")
CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_s_of(pid: int) -> float:
    """User + system CPU seconds of a running process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def one_run(harness, episodes: int, mode: str, folder: Path, tag: str,
            client_repo: Path = REPO) -> dict[str, float]:
    """The episodes with a metrics client in `mode` (that of the checkout client_repo); the
    figures of this run."""
    import zenoh

    from gammapilot.common.zenoh_config import ZenohSettings
    from gammapilot.contract import keys
    from gammapilot.contract.telemetry import encode_step, encode_summary
    from gammapilot.sim_harness.rollout import ExpertPolicy, wait_for_subscriber

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rrd = folder / f"{tag}.rrd"
    cmd = [sys.executable, "-m", "gammapilot", "metrics", "--listen", endpoint, "--connect", "",
           "--expect", str(episodes), "--timeout-s", "3600", "--out-dir", str(folder / tag),
           "--no-video", "--run", tag]
    if mode == "rrd":  # the tissue from the scene cache the harness wrote
        from gammapilot.sim_harness.scenes import DEFAULT_CACHE

        cmd += ["--rrd", str(rrd), "--scene-dir", str(DEFAULT_CACHE.resolve())]
    proc = subprocess.Popen(cmd, cwd=client_repo, stdout=subprocess.DEVNULL,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        conf = ZenohSettings(connect=(endpoint,)).build()
        with zenoh.open(conf) as session:
            block = zenoh.CongestionControl.BLOCK
            step_pub = session.declare_publisher(keys.rollout_step_key(run=tag),
                                                 congestion_control=block)
            sum_pub = session.declare_publisher(keys.rollout_summary_key(run=tag),
                                                congestion_control=block)
            if not wait_for_subscriber((step_pub, sum_pub), 120.0, True, tag):
                raise RuntimeError("the metrics client never subscribed")
            client_cpu0 = cpu_s_of(proc.pid)
            policy = ExpertPolicy(harness.gen.action_horizon)

            def publish(kind, payload, episode):
                if kind == "step":
                    step_pub.put(encode_step(payload, tag, episode, policy.name))
                else:
                    sum_pub.put(encode_summary(payload))

            harness.publish = publish
            ticks, wall, cpu, publishing = 0, 0.0, 0.0, 0.0
            for e in range(episodes):
                cpu0 = time.process_time()
                s = harness.run_episode(policy, e, run=tag)
                cpu += time.process_time() - cpu0
                ticks += s["ticks"]
                wall += s["wall_s"]
                publishing += s["timing_ms_per_tick"]["telemetry"] * s["ticks"]
            last_tick = time.monotonic()
            client_cpu_ticks = cpu_s_of(proc.pid) - client_cpu0
            _, status, usage = os.wait4(proc.pid, 0)
            drain = time.monotonic() - last_tick
            proc.returncode = os.waitstatus_to_exitcode(status)
    finally:
        if proc.returncode is None:
            proc.kill()
            proc.wait()
    if proc.returncode != 0:
        raise RuntimeError(f"{mode}: the metrics client exited {proc.returncode}")
    client_after = usage.ru_utime + usage.ru_stime - client_cpu0 - client_cpu_ticks
    return {"hz": ticks / wall, "ms": 1e3 * wall / ticks, "cpu": 1e3 * cpu / ticks,
            "publish": publishing / ticks,
            "client_cpu": 1e3 * client_cpu_ticks / ticks, "client_after": client_after / episodes,
            "client_all": 1e3 * (client_cpu_ticks + client_after) / ticks,
            "drain": drain,
            "kib": rrd.stat().st_size / 1024 / ticks if rrd.exists() else 0.0, "ticks": ticks}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3, help="rounds of both modes (default 3)")
    ap.add_argument("--episodes", type=int, default=1, help="episodes per run (default 1)")
    ap.add_argument("--scene", type=int, default=0, help="built-in scene (default 0)")
    ap.add_argument("--image-size", type=int, default=128, help="render size [px] (default 128)")
    ap.add_argument("--depth", action="store_true", help="telemetry with depth images too")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="another checkout whose metrics client is timed too (both modes)")
    args = ap.parse_args()
    for flag, value in (("--rounds", args.rounds), ("--episodes", args.episodes)):
        if value < 1:
            ap.error(f"{flag}: must be >= 1, got {value}")

    import logging

    from tqdm import tqdm

    from gammapilot.sim_harness.collect import GeneratorConfig
    from gammapilot.sim_harness.rollout import Harness, RolloutConfig

    logging.getLogger("gammapilot").setLevel(logging.WARNING)
    base = GeneratorConfig()
    gen = dataclasses.replace(base, scenes=(args.scene,), image_height=args.image_size,
                              image_width=args.image_size)
    harness = Harness(gen, RolloutConfig(telemetry_depth=args.depth))
    for e in range(args.episodes):
        harness.draw(e)  # build the world (and its scene cache) before anything is timed
    if args.baseline is not None and not (args.baseline / "gammapilot.py").is_file():
        ap.error(f"--baseline: {args.baseline} is not a gammapilot checkout")
    modes = MODES + (tuple(f"baseline {m}" for m in MODES) if args.baseline else ())
    runs: dict[str, list[dict[str, float]]] = {m: [] for m in modes}
    with tempfile.TemporaryDirectory() as tmp, tqdm(total=len(modes) * args.rounds,
                                                    desc="runs", disable=None) as bar:
        for r in range(args.rounds):
            for mode in (modes if r % 2 == 0 else modes[::-1]):
                tag = f"bench{r}{mode.replace(' ', '')}"
                repo = args.baseline.resolve() if mode.startswith("baseline") else REPO
                runs[mode].append(one_run(harness, args.episodes, mode.removeprefix(
                    "baseline "), Path(tmp), tag, repo))
                bar.update()
    harness.close()

    def med(mode: str, key: str) -> float:
        return float(np.median([x[key] for x in runs[mode]]))

    ticks = int(runs[MODES[0]][0]["ticks"])
    print(f"\nclosed loop with and without `metrics --rrd`: {args.rounds} interleaved rounds "
          f"of {args.episodes} expert episode(s) on scene {args.scene} ({ticks} ticks), "
          f"{args.image_size} px RGB + mask{' + depth' if args.depth else ''}, medians; "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the end")
    print("| metrics client | harness ticks/s | harness ms/tick | of it publishing ms/tick "
          "| harness CPU ms/tick | client CPU ms/tick while the ticks ran "
          "| client CPU s per episode after them | client CPU ms/tick in all "
          "| client done s after the last tick | rrd KiB/tick |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for mode in modes:
        print(f"| {mode} | {med(mode, 'hz'):.1f} | {med(mode, 'ms'):.1f} | "
              f"{med(mode, 'publish'):.2f} | "
              f"{med(mode, 'cpu'):.1f} | {med(mode, 'client_cpu'):.1f} | "
              f"{med(mode, 'client_after'):.2f} | {med(mode, 'client_all'):.1f} | "
              f"{med(mode, 'drain'):.1f} | "
              f"{med(mode, 'kib'):.1f} |")
    print(f"per round (ticks/s, {' / '.join(modes)}): " + ", ".join(
        " / ".join(f"{runs[m][r]['hz']:.1f}" for m in modes) for r in range(args.rounds)))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    raise SystemExit(main())
