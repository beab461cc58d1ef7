"""A policy trained with LeRobot's own training script, scored on the scanning task in the
Gymnasium env (gammapilot/ProbeScan-v0) on the held-out episodes, with the closed-loop table's
columns (client.metrics.episode_metrics per episode, as `gammapilot metrics` scores a rollout).

The policy runs in LeRobot's venv (sim_harness/lerobot_policy.py); `--expert` adds the expert's
row through the same env on the same episodes. Writes DIR/episodes.json (every episode's
metrics) and DIR/table.md (the table printed).

    .venv/bin/python studies/lerobot_policy.py runs/act/checkpoints/last/pretrained_model \\
        --episodes 50 --expert --out runs/act-eval
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gammapilot.sim_harness.lerobot_policy import (
    DEFAULT_PYTHON,
    ENV_ACTION,
    LeRobotPolicy,
    LeRobotPolicyError,
)


def run(env, act, reset, episodes: list[int], label: str, bar) -> tuple[list[dict], int, float]:
    """Run `act` (observation -> action) on each episode; (metrics per episode, ticks, s)."""
    out, ticks, t0 = [], 0, time.perf_counter()
    for e in episodes:
        obs, _ = env.reset(seed=e)
        reset()
        while True:
            obs, _r, terminated, truncated, info = env.step(act(obs))
            ticks += 1
            if terminated or truncated:
                break
        out.append({**info["metrics"], "policy": label})
        bar.update(1)
    return out, ticks, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pretrained", help="lerobot_train's checkpoints/NNN/pretrained_model folder")
    ap.add_argument("--python", default=DEFAULT_PYTHON,
                    help="LeRobot venv's interpreter (default %(default)s)")
    ap.add_argument("--action", choices=list(ENV_ACTION), default=None,
                    help="the export's --action the policy was trained on (default: read from "
                    "the checkpoint's training config and the export's meta/gammapilot.json)")
    ap.add_argument("--episodes", type=int, default=50,
                    help="held-out episodes 0..N-1 (default 50: 10 per built-in scene)")
    ap.add_argument("--seed", type=int, default=0, help="the dataset seed's stream (default 0)")
    ap.add_argument("--stream", default="held_out", choices=["held_out", "valid"],
                    help="episode stream (default held_out)")
    ap.add_argument("--label", default="lerobot", help="the policy's row label")
    ap.add_argument("--expert", action="store_true", help="also the expert, same episodes")
    ap.add_argument("--stop-rule", default="auto", choices=["auto", "done", "motion", "both"],
                    help="the client's stop rule, as `gammapilot rollout --stop-rule` (default "
                    "auto: the learned stop, the action's done)")
    ap.add_argument("--done-threshold", type=float, default=0.5,
                    help="the learned stop's threshold (default 0.5, for 2 ticks)")
    ap.add_argument("--orientation", default="policy", choices=["policy", "surface", "limit"],
                    help="the client's orientation rule, as `gammapilot rollout --orientation` "
                    "(default policy: the policy's rotation as it is)")
    ap.add_argument("--tilt-limit-deg", type=float, default=10.0,
                    help="the limit rule's tilt from the surface normal (default 10)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a policy config field at inference, VALUE as JSON (e.g. ACT's temporal "
                    "ensembling: --set n_action_steps=1 --set temporal_ensemble_coeff=0.01)")
    ap.add_argument("--device", default="cpu", help="torch device of the policy (default cpu)")
    ap.add_argument("--out", default=None, help="folder for episodes.json and table.md")
    args = ap.parse_args()
    if args.episodes < 1:
        ap.error(f"--episodes: must be >= 1, got {args.episodes}")
    from gammapilot.client.scan_policy import ScanPolicyConfig

    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            ap.error(f"--set: expected KEY=VALUE, got {item!r}")
        try:
            overrides[key] = json.loads(value)
        except ValueError:
            ap.error(f"--set {key}: the value is not JSON: {value!r}")
    try:
        scan = ScanPolicyConfig(stop_rule=args.stop_rule, done_threshold=args.done_threshold,
                                orientation=args.orientation,
                                tilt_limit_deg=args.tilt_limit_deg)
    except ValueError as e:
        ap.error(str(e))

    import gymnasium as gym
    from tqdm import tqdm

    from gammapilot.client.metrics import policy_rows
    from gammapilot.common.atomic import atomic_write_text
    from gammapilot.pipeline.closed_loop import table
    from gammapilot.sim_harness import gym_env

    episodes = list(range(args.episodes))
    results, speed = [], []
    with LeRobotPolicy(args.pretrained, args.python, args.action, args.device,
                       overrides) as policy:
        env = gym.make(gym_env.ENV_ID, seed=args.seed, stream=args.stream,
                       action=policy.env_action, metrics=True,
                       scan=scan)
        try:
            total = len(episodes) * (2 if args.expert else 1)
            with tqdm(total=total, unit="episode", disable=not sys.stderr.isatty()) as bar:
                ms, ticks, wall = run(env, policy.act, policy.reset, episodes, args.label, bar)
                results += ms
                speed.append((args.label, ticks, wall))
                if args.expert:
                    ms, ticks, wall = run(env, lambda _obs: env.unwrapped.expert_action(),
                                          lambda: None, episodes, "expert", bar)
                    results += ms
                    speed.append(("expert", ticks, wall))
        finally:
            env.close()
    rows = policy_rows(results)
    text = (f"{args.stream} episodes 0-{args.episodes - 1} of seed {args.seed} through "
            f"{gym_env.ENV_ID} (action {policy.env_action}, layout {policy.layout}, stop rule "
            f"{args.stop_rule}, done threshold {args.done_threshold:g}, orientation "
            f"{args.orientation}"
            + (f" {args.tilt_limit_deg:g} deg" if args.orientation == "limit" else "")
            + "".join(f", {k}={json.dumps(v)}" for k, v in overrides.items()) + "); "
            f"{args.label}: {args.pretrained}\n\n" + table(rows) + "\n\n"
            + "\n".join(f"{name}: {n} ticks in {wall:.0f} s ({n / wall:.1f} Hz)"
                        for name, n, wall in speed) + "\n")
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "episodes.json", json.dumps(results, indent=1, default=float))
        atomic_write_text(out / "table.md", text)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except LeRobotPolicyError as e:
        sys.exit(f"lerobot_policy.py: error: {e}")
