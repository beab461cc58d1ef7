"""The DAgger loop (Ross, Gordon, Bagnell 2011) for the scanning policy.

Iteration i (1, 2, ...): roll the current policy out on episode draws of the TRAINING stream
(never the held-out stream that rollout reports use), executing each tick the expert's action
with probability beta_i = beta0 ** i and the learner's otherwise; label every visited state with
the expert's action from that state (the rest of the planned raster from where the probe is,
`ExpertTracker`; by default the "revisit" expert, which also goes back to a stretch the
learner skipped) and its stop label, the learner's own stop only recorded: a collection episode
runs until the expert's done label has held 10 ticks, so a premature stop is labelled "go on"
and the states just past the end "stop"; store those states as demonstrations tagged with their
source and iteration (`iter_i/dagger.h5`, train split only: valid and test are untouched);
fine-tune on the original training split plus every iteration's states (the whole network, or
with fine_tune "stop" only the stop head, training/stop_refit.py); score closed loop on the
validation stream; keep the best.

Everything lands in `out/` as whole files (atomic writes): one file per recorded episode, then
the iteration's dataset, its training run (resumable), its score. A killed run continues where
it stopped with the same command; nothing is recorded twice or lost.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import json
import multiprocessing
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from gammapilot.common.atomic import atomic_path, atomic_write_text
from gammapilot.sim_harness.perturbation import Perturbation

if TYPE_CHECKING:
    from gammapilot.sim_harness.scenes import SceneSpec

STATE_FILE = "state.json"  # progress, rewritten after each iteration (resuming reads it)
RESULT_FILE = "dagger.json"  # written once the loop is complete: iterations, scores, best
FINE_TUNE = ("network", "stop")  # DaggerConfig.fine_tune


@dataclasses.dataclass(frozen=True)
class DaggerConfig:
    """The loop's sizes.

    beta_i = beta0 ** i; `epochs`: fine-tuning epochs per iteration at `lr_scale` times the
    run's learning rate. `scenes`: the episodes' scenes (built-in indices, placed user meshes)
    instead of the dataset's (see `dagger_scenes`).
    """

    iterations: int = 2
    episodes: int = 40  # training-stream episodes per iteration
    val_episodes: int = 20  # validation-stream episodes per score
    beta0: float = 0.5
    epochs: int = 4
    lr_scale: float = 0.3
    workers: int = 1
    seed: int = 0  # the dataset's seed: the streams are the harness's
    threads: int | None = None  # torch threads of the fine-tuning
    scenes: tuple[SceneSpec, ...] | None = None
    # the labelling expert (sim_harness.rollout.RolloutConfig.expert): "revisit" goes back to
    # what the learner skipped, "plan" follows the planned raster from the nearest point
    expert: str = "revisit"
    # what each iteration fits: "network" fine-tunes the whole policy (`epochs` at `lr_scale`),
    # "stop" refits only its stop head on the aggregated states, the rest frozen
    # (training/stop_refit.py: seconds instead of minutes per iteration)
    fine_tune: str = "network"
    # what the episodes' robot sees beyond the simulator (sim_harness.perturbation, as
    # RolloutConfig's): the learner's states and scores come from the perturbed loop
    perturbation: Perturbation = dataclasses.field(default_factory=Perturbation)

    def __post_init__(self) -> None:
        for name in ("iterations", "episodes", "val_episodes", "epochs", "workers"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
        if not 0.0 <= self.beta0 <= 1.0:
            raise ValueError(f"beta0: must be in [0, 1], got {self.beta0!r}")
        if not self.lr_scale > 0:
            raise ValueError(f"lr_scale: must be > 0, got {self.lr_scale!r}")
        if self.expert not in ("plan", "revisit"):
            raise ValueError(f"expert: 'plan' or 'revisit', got {self.expert!r}")
        if self.fine_tune not in FINE_TUNE:
            raise ValueError(f"fine_tune: one of {', '.join(FINE_TUNE)}, got {self.fine_tune!r}")
        if self.scenes is not None and not self.scenes:
            raise ValueError("scenes: at least one scene, or None for the dataset's")

    def beta(self, iteration: int) -> float:
        """Return beta0 ** iteration: the probability that a tick executes the expert's action."""
        return float(self.beta0**iteration)


# --- one episode (runs in a worker process) -----------------------------------------------

_WORKER: dict[str, Any] = {}


def _worker_init(threads: int = 1) -> None:
    import torch

    torch.set_num_threads(threads)


def _harness(gen_json: str, seed: int, expert: str = "plan",
             perturbation: dict[str, Any] | None = None):
    from gammapilot.sim_harness.collect import GeneratorConfig
    from gammapilot.sim_harness.rollout import Harness, RolloutConfig

    key = (gen_json, seed, expert, json.dumps(perturbation or {}, sort_keys=True))
    if _WORKER.get("harness_key") != key:
        if "harness" in _WORKER:
            _WORKER["harness"].close()
        gen = GeneratorConfig.from_json(gen_json)
        cfg = RolloutConfig(seed=seed, telemetry_images=False, expert=expert,
                            perturbation=Perturbation(**(perturbation or {})))
        steps: list[dict[str, Any]] = []
        summaries: list[dict[str, Any]] = []

        def publish(kind: str, payload: Any, episode: int) -> None:
            (steps if kind == "step" else summaries).append(payload)

        _WORKER.update(harness=Harness(gen, cfg, publish), harness_key=key, steps=steps,
                       summaries=summaries)
    return _WORKER["harness"]


def _policy(run: str, stop: dict[str, Any] | None = None):
    """Return the process's learner for a run, with the step and stop rules `stop`.

    `stop` holds client.scan_policy.ScanPolicyConfig fields; None: the defaults.
    """
    from gammapilot.client.scan_policy import ScanPolicyConfig
    from gammapilot.dagger.local_policy import TorchPolicy

    key = (run, json.dumps(stop, sort_keys=True))
    if _WORKER.get("policy_key") != key:
        config = ScanPolicyConfig(**stop) if stop else None
        _WORKER.update(policy=TorchPolicy.from_checkpoint(run, config), policy_key=key)
    return _WORKER["policy"]


def rollout_job(job: dict[str, Any]) -> dict[str, Any]:
    """Roll out one episode and return its metrics (client.metrics.episode_metrics).

    The job: {run, gen_json, seed, episode, stream, beta, part (file to record the labelled
    states to, or None), expert (the labelling expert, default "plan"), perturbation
    (Perturbation.to_dict(), default none)}.
    """
    from gammapilot.client.metrics import episode_metrics

    harness = _harness(job["gen_json"], job["seed"], job.get("expert", "plan"),
                       job.get("perturbation"))
    policy = _policy(job["run"], job.get("stop"))
    records: list[Any] = []
    _WORKER["steps"].clear()
    _WORKER["summaries"].clear()
    summary = harness.run_episode(
        policy, job["episode"], run=job.get("name", "dagger"), beta=job["beta"],
        recorder=records.append if job.get("part") else None, stream=job["stream"],
        render_size=job.get("render_size"),
        end_on="expert" if job.get("part") else "policy",
    )
    metrics = episode_metrics(list(_WORKER["steps"]), summary)
    metrics["stream"], metrics["beta"] = job["stream"], job["beta"]
    if job.get("part"):
        write_part(job["part"], records, summary, job)
    return metrics


def write_part(path: str | Path, records: Sequence[Any], summary: dict[str, Any],
               job: dict[str, Any]) -> None:
    """Write the visited states of one episode and their expert labels as one demonstration.

    Group `demo`, atomically: obs/rgb, depth, mask, pose (what the learner saw; obs/counts,
    the probe's counts per tick, where the episode simulated them), actions (the
    expert's dp from each state, attribute action_horizon), dones and left_m (the plan left
    behind each stop label, infinite while a stretch is skipped: the soft label's input).
    """
    obs = {k: np.stack([r.obs[k] for r in records]) for k in ("rgb", "depth", "mask", "pose")}
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        g = f.create_group("demo")
        o = g.create_group("obs")
        h, w = obs["depth"].shape[1:]
        img = {"compression": "gzip", "compression_opts": 4}
        o.create_dataset("rgb", data=obs["rgb"].astype(np.uint8), chunks=(1, h, w, 3), **img)
        o.create_dataset("depth", data=obs["depth"].astype(np.float32), chunks=(1, h, w), **img)
        o.create_dataset("mask", data=obs["mask"].astype(np.uint8), chunks=(1, h, w), **img)
        o.create_dataset("pose", data=obs["pose"].astype(np.float32))
        o.create_dataset("pose_world", data=np.stack([r.tip_pose_world for r in records]))
        if all(r.counts is not None for r in records):  # what a count-aware learner reads
            o.create_dataset("counts", data=np.array([r.counts for r in records], np.int64))
        act = g.create_dataset(
            "actions", data=np.stack([r.expert_delta for r in records]).astype(np.float32))
        act.attrs["action_horizon"] = int(summary["action_horizon"])
        g.create_dataset("dones", data=np.array([r.expert_done for r in records], np.uint8))
        g.create_dataset("left_m", data=np.array([r.expert_left_m for r in records], np.float32))
        g.create_dataset("executed", data=np.array([r.executed for r in records], dtype="S"))
        g.attrs.update(source="dagger", iteration=int(job["iteration"]),
                       episode=int(job["episode"]), stream=job["stream"], beta=float(job["beta"]),
                       scene=str(summary["scene"]), end_reason=str(summary["end_reason"]),
                       num_samples=len(records))


def merge_parts(parts: Sequence[Path], out: Path, root_attrs: dict[str, Any]) -> int:
    """Merge one iteration's parts into a demonstrations file (data/demo_k, mask/train).

    Atomically; returns the number of states.
    """
    total = 0
    with atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        names = []
        for k, p in enumerate(parts):
            with h5py.File(p, "r") as src:
                src.copy(src["demo"], data, name=f"demo_{k}")
                total += int(src["demo"].attrs["num_samples"])
            names.append(f"demo_{k}")
        for key, v in root_attrs.items():
            data.attrs[key] = v
        data.attrs["total"] = total
        data.attrs["source"] = "dagger"
        f.create_group("mask").create_dataset("train", data=np.array(names, dtype="S"))
    return total


# --- the loop -----------------------------------------------------------------------------


def dagger_scenes(
    dataset_scenes: Sequence[Any], run_scenes: Sequence[str] | None,
    override: Sequence[Any] | None = None,
) -> tuple[tuple[Any, ...], list[str] | None]:
    """Return (the scenes the episodes cycle, the scene filter of the fine-tuning).

    Episodes: `override` when given, else the dataset's scenes less those the initial run was
    not trained on (`run_scenes`, its names; a held-out scene stays held out). Fine-tuning keeps
    the run's filter (None: every scene), widened by the episodes' scenes.
    """
    from gammapilot.sim_harness.scenes import scene_name

    if override:
        episodes = tuple(override)
    else:
        episodes = tuple(s for s in dataset_scenes
                         if run_scenes is None or scene_name(s) in run_scenes)
    if not episodes:
        raise ValueError(f"the run was trained on scenes {list(run_scenes or [])}, none of the "
                         f"dataset's {[scene_name(s) for s in dataset_scenes]}; pass --scenes")
    if run_scenes is None:
        return episodes, None
    return episodes, sorted(set(run_scenes) | {scene_name(s) for s in episodes})


def _map(jobs: list[dict[str, Any]], workers: int, desc: str, progress: bool):
    """Run rollout jobs in `workers` spawned processes, in order, with a progress bar.

    Processes because pybullet and torch keep their state per process.
    """
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc=desc, unit="episode", leave=False,
               disable=None if progress else True)  # None: off when stderr is not a terminal
    out: list[dict[str, Any]] = []
    try:
        if workers <= 1:
            _worker_init(1)
            for j in jobs:
                out.append(rollout_job(j))
                bar.update()
            return out
        ctx = multiprocessing.get_context("spawn")
        with cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init) as ex:
            for m in ex.map(rollout_job, jobs):
                out.append(m)
                bar.update()
        return out
    finally:
        bar.close()


def score(metrics: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Success rate, mean coverage vs expert and the end reasons of scored episodes."""
    ends: dict[str, int] = {}
    for m in metrics:
        reason = str(m["end_reason"]).split(":")[0]
        ends[reason] = ends.get(reason, 0) + 1
    return {"episodes": len(metrics),
            "success": float(np.mean([m["success"] for m in metrics])),
            "coverage_vs_expert": float(np.mean([m["coverage_vs_expert"] for m in metrics])),
            "contacts": int(sum(m["contacts"] for m in metrics)),
            "end_reasons": ends,
            "per_episode": [{k: m[k] for k in ("episode", "scene", "end_reason", "ticks",
                                               "coverage_vs_expert", "success")}
                            for m in metrics]}


def _read_state(out: Path) -> dict[str, Any]:
    p = out / STATE_FILE
    return json.loads(p.read_text()) if p.is_file() else {}


def _write_state(out: Path, state: dict[str, Any]) -> None:
    atomic_write_text(out / STATE_FILE, json.dumps(state, indent=1, sort_keys=True))


def run_dagger(
    data: str | Path, init_run: str | Path, out: str | Path, cfg: DaggerConfig,
    progress: bool = True, log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run the whole loop; return the state written to out/dagger.json at the end.

    The state: iterations, scores, best. Resumable: rerun with the same arguments (progress is
    in out/state.json).
    """
    from gammapilot.training.checkpoint import read_state, resolve
    from gammapilot.training.configuration_gamma import ExperimentConfig
    from gammapilot.training.dataset import dataset_attrs
    from gammapilot.training.stop_refit import refit_stop
    from gammapilot.training.train import train

    data, init_run, out = Path(data), Path(init_run), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    attrs = dataset_attrs(data)
    gen_json = json.dumps(attrs["generator_config"])
    keep = {k: v for k, v in attrs.items() if isinstance(v, int | float | str)}
    state = _read_state(out)
    want = json.loads(json.dumps(
        {"data": str(data), "init_run": str(init_run), "config": dataclasses.asdict(cfg)}))
    if "config" in state:  # a state written before `scenes` / `expert` existed
        state["config"] = {"scenes": None, "expert": "plan", "fine_tune": "network",
                           "perturbation": dataclasses.asdict(Perturbation()),
                           **state["config"]}
    def same_run(a: dict[str, Any], b: dict[str, Any]) -> bool:
        # more iterations (or other workers/threads) continue a run; anything else is another
        free = ("iterations", "workers", "threads")
        strip = {k: v for k, v in a["config"].items() if k not in free}
        return {**a, "config": strip} == {**b, "config": {
            k: v for k, v in b["config"].items() if k not in free}}

    if state and not same_run({k: state.get(k) for k in want}, want):
        raise ValueError(f"{out} holds a DAgger run with other arguments ({out / STATE_FILE}); "
                         "use another --out (only --iterations, --workers and --threads may "
                         "change to continue one)")
    (out / RESULT_FILE).unlink(missing_ok=True)  # stale until this run completes
    state = {**want, "iterations": state.get("iterations", [])}
    done_iters = {it["iteration"]: it for it in state["iterations"]}
    init_state = read_state(resolve(init_run, "best"))
    base = ExperimentConfig.from_dict(init_state["config"])
    gen_json, train_scenes = _episode_setup(gen_json, init_state["dataset"].get("scenes"),
                                            cfg.scenes)

    def validate(run: Path, iteration: int) -> dict[str, Any]:
        path = out / f"iter_{iteration}" / "score.json"
        if path.is_file():
            return json.loads(path.read_text())
        jobs = [dict(run=str(run), gen_json=gen_json, seed=cfg.seed, episode=e, stream="valid",
                     beta=0.0, name=f"dagger-val-{iteration}", iteration=iteration,
                     perturbation=cfg.perturbation.to_dict())
                for e in range(cfg.val_episodes)]
        res = {"iteration": iteration, "run": str(run),
               **score(_map(jobs, cfg.workers, f"score iter {iteration}", progress))}
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(res, indent=1, sort_keys=True))
        return res

    if 0 not in done_iters:
        s0 = validate(init_run, 0)
        done_iters[0] = {"iteration": 0, "beta": 1.0, "states": 0, "run": str(init_run),
                         "score": s0}
        log(f"iteration 0 (the initial policy): success {s0['success']:.0%}, coverage vs "
            f"expert {s0['coverage_vs_expert']:.0%}")
    current = Path(done_iters[max(done_iters)]["run"])
    aggregated = [Path(done_iters[i]["data"]) for i in sorted(done_iters) if i > 0]
    for i in range(1, cfg.iterations + 1):
        if i in done_iters:
            current = Path(done_iters[i]["run"])
            continue
        it_dir = out / f"iter_{i}"
        parts_dir = it_dir / "parts"
        parts_dir.mkdir(parents=True, exist_ok=True)
        beta = cfg.beta(i)
        # episodes of the training stream, distinct per iteration
        first = (i - 1) * cfg.episodes
        jobs = [dict(run=str(current), gen_json=gen_json, seed=cfg.seed, episode=e,
                     stream="train", beta=beta, iteration=i, name=f"dagger-{i}",
                     part=str(parts_dir / f"ep_{e:06d}.h5"), expert=cfg.expert,
                     perturbation=cfg.perturbation.to_dict())
                for e in range(first, first + cfg.episodes)]
        todo = [j for j in jobs if not Path(j["part"]).is_file()]
        collected = _map(todo, cfg.workers, f"collect iter {i} (beta {beta:.2f})", progress)
        if collected:
            atomic_write_text(it_dir / f"collect-{len(jobs) - len(todo)}.json",
                              json.dumps(score(collected), indent=1, sort_keys=True))
        parts = [Path(j["part"]) for j in jobs]
        it_data = it_dir / "dagger.h5"
        if not it_data.is_file():
            states = merge_parts(parts, it_data, keep)
        else:
            with h5py.File(it_data, "r") as f:
                states = int(f["data"].attrs["total"])
        aggregated.append(it_data)
        run_dir = it_dir / "train"
        if cfg.fine_tune == "stop":
            # one step that writes its pointers last: a killed refit is simply done again
            if not (run_dir / "checkpoints" / "last.json").is_file():
                refit_stop(data, current, run_dir, list(aggregated), scenes=train_scenes,
                           progress=progress, threads=cfg.threads, log=log)
        else:
            ft = dataclasses.replace(base, name=f"{base.name}-dagger{i}")
            ft.train = dataclasses.replace(base.train, epochs=cfg.epochs,
                                           lr=base.train.lr * cfg.lr_scale)
            resume = (run_dir / "checkpoints" / "last.json").is_file()
            train(data, run_dir, ft, resume=resume, progress=progress,
                  add_train=list(aggregated), init_from=None if resume else current,
                  threads=cfg.threads, scenes=train_scenes)
        s = validate(run_dir, i)
        done_iters[i] = {"iteration": i, "beta": beta, "states": states, "data": str(it_data),
                         "run": str(run_dir), "score": s}
        state["iterations"] = [done_iters[k] for k in sorted(done_iters)]
        _write_state(out, state)
        log(f"iteration {i} (beta {beta:.2f}, {states} new states): success "
            f"{s['success']:.0%}, coverage vs expert {s['coverage_vs_expert']:.0%}")
        current = run_dir
    state["iterations"] = [done_iters[k] for k in sorted(done_iters)]
    best = max(state["iterations"], key=lambda it: (it["score"]["success"],
                                                    it["score"]["coverage_vs_expert"]))
    state["best"] = {"iteration": best["iteration"], "run": best["run"]}
    _write_state(out, state)
    plot_iterations(state["iterations"], out / "success.png")
    atomic_write_text(out / RESULT_FILE, json.dumps(state, indent=1, sort_keys=True))
    return state


def _episode_setup(gen_json: str, run_scenes: list[str] | None,
                   override: Sequence[Any] | None) -> tuple[str, list[str] | None]:
    """Return the episodes' generator config (JSON) and the fine-tuning's scene filter.

    Each user mesh is built here once, so a moved or changed file fails in one line before any
    work.
    """
    from gammapilot.sim_harness.collect import GeneratorConfig
    from gammapilot.sim_harness.scenes import UserMeshConfig, user_scene

    gen = GeneratorConfig.from_json(gen_json)
    episodes, train_scenes = dagger_scenes(gen.scenes, run_scenes, override)
    for s in episodes:
        if isinstance(s, UserMeshConfig):
            user_scene(s)
    if episodes != gen.scenes:
        gen_json = dataclasses.replace(gen, scenes=episodes).to_json()
    return gen_json, train_scenes


def plot_iterations(iterations: Sequence[dict[str, Any]], target: Path) -> None:
    """Plot validation success and coverage per DAgger iteration (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [d["iteration"] for d in iterations]
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(it, [100 * d["score"]["success"] for d in iterations], "o-", label="success")
    ax.plot(it, [100 * d["score"]["coverage_vs_expert"] for d in iterations], "s--",
            label="coverage vs expert")
    ax.set_xticks(it)
    ax.set_xlabel("DAgger iteration (0: the initial policy)")
    ax.set_ylabel("% of validation episodes / of the expert")
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    n = iterations[0]["score"]["episodes"] if iterations else 0
    ax.set_title(f"closed loop on {n} validation-stream episodes")
    fig.tight_layout()
    with atomic_path(target) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def default_workers() -> int:
    """Return the default number of rollout processes: the cores, at most 2."""
    return max(1, min(2, os.cpu_count() or 1))
