"""`gammapilot pipeline RECIPE --out DIR`: from demonstrations to a report and a model card.

Demonstrations -> the members' training -> the ensemble's export -> closed-loop evaluation ->
report and model card, each step a `gammapilot` command in its own process.

Every step's output is reused when it is present and was made from the same inputs (the
dataset's generator config; a member's config hash, dataset hash and last epoch; the export's
members; the evaluation's model hash and settings), so a killed pipeline run again picks up
where it stopped: `generate` and `train --resume` continue their own partial work. A step
whose output exists but came from other inputs is refused by name rather than overwritten.
DIR/steps.json records each step's inputs, outputs and wall time.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from gammapilot.common.atomic import atomic_write_bytes, atomic_write_text
from gammapilot.common.digest import file_sha256
from gammapilot.pipeline.closed_loop import (
    Evaluation,
    ModelSpec,
    evaluate,
    gammapilot_command,
    table,
)
from gammapilot.pipeline.recipe import EvaluateStep, Recipe

STEPS = ("generate", "train", "export", "evaluate", "report")
CARD_COLUMNS = ("success_rate", "coverage_vs_expert_pct", "contacts", "ends_done",
                "ends_time_limit", "distance_error_cm", "tilt_deg", "detection_rate")


class PipelineError(RuntimeError):
    """A step failed or its folder holds another recipe's output."""


def fmt_time(seconds: float) -> str:
    """Format a duration [s] as "M min SS s", or "S s" under a minute."""
    m, s = divmod(round(seconds), 60)
    return f"{m} min {s:02d} s" if m else f"{s} s"


@dataclasses.dataclass
class Member:
    """One ensemble member: its training recipe, the config hash it must reach, its run."""

    name: str
    config_file: Path
    config_sha256: str
    epochs: int
    run_dir: Path
    seed: int = 0  # its training seed


class Pipeline:
    """The steps of one recipe into one folder; `run()` does what is not done yet."""

    def __init__(self, recipe: Recipe, out: str | Path, echo: Callable[[str], None] = print,
                 progress: bool = True) -> None:
        self.recipe, self.out, self.echo, self.progress = recipe, Path(out), echo, progress
        self.data = self.out / "demos.h5"
        self.model = self.out / "model.onnx"
        self.steps_file = self.out / "steps.json"
        self.steps: dict[str, Any] = {}
        if self.steps_file.is_file():
            try:
                self.steps = json.loads(self.steps_file.read_text())
            except json.JSONDecodeError:
                self.steps = {}  # a record is only a cache of what the files say; rebuilt
        self.members = [self._member(p, s)
                        for p, s in zip(recipe.members, recipe.member_seeds, strict=True)]
        names = [m.name for m in self.members]
        if len(set(names)) != len(names):
            raise ValueError(f"recipe {recipe.path}: members must have distinct names, got "
                             f"{', '.join(names)}")

    # -- bookkeeping -------------------------------------------------------------------------
    def _member(self, path: Path, seed: int | None = None) -> Member:
        """Return the member of `path`'s training recipe.

        With its own `seed` it is named <config name>-seed<N>; without one it takes the recipe's
        [train] seed when given, else the file's.
        """
        from gammapilot.training.config_file import load_config

        cfg = load_config(str(path))
        name = cfg.name
        if seed is not None:
            cfg.train.seed, name = seed, f"{cfg.name}-seed{seed}"
        elif self.recipe.train.seed is not None:
            cfg.train.seed = self.recipe.train.seed
        return Member(name, path, cfg.sha256(), cfg.train.epochs, self.out / "train" / name,
                      cfg.train.seed)

    def _record(self, step: str, **info: Any) -> None:
        self.steps[step] = {**self.steps.get(step, {}), **info}
        atomic_write_text(self.steps_file, json.dumps(self.steps, indent=1, sort_keys=True)
                          + "\n")

    def _timed(self, step: str, fn: Callable[[], tuple[str, bool]]) -> None:
        """Run a step and print its wall time.

        A step returns what it did and whether it made anything; one that only reused its output
        keeps the wall time of the run that made it (the card reports what building it cost).
        """
        t0 = time.monotonic()
        self.echo(f"pipeline: {step} ...")
        what, made = fn()
        wall = time.monotonic() - t0
        self._record(step, result=what, **({"wall_s": round(wall, 1)} if made else {}))
        self.echo(f"pipeline: {step}: {what} ({fmt_time(wall)})")

    def _run(self, args: list[str], log: Path | None = None) -> None:
        """Run one gammapilot command, its output to the terminal or to `log`.

        With a `log`, the log is named in the error when the command fails.
        """
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        if log is None:
            code = subprocess.run(gammapilot_command(*args), env=env).returncode
        else:
            with open(log, "w") as f:
                code = subprocess.run(gammapilot_command(*args), env=env, stdout=f,
                                      stderr=subprocess.STDOUT).returncode
        if code != 0:
            where = f" (its output: {log})" if log else ""
            raise PipelineError(f"`gammapilot {' '.join(args[:1])}` failed with exit {code}"
                                f"{where}")

    def dataset_sha256(self) -> str:
        """Return the dataset's hash, cached in steps.json by size and modification time."""
        st = self.data.stat()
        key = [st.st_size, st.st_mtime_ns]
        cached = self.steps.get("generate", {})
        if cached.get("stat") == key and cached.get("sha256"):
            return cached["sha256"]
        sha = file_sha256(self.data)
        self._record("generate", stat=key, sha256=sha)
        return sha

    # -- the steps ---------------------------------------------------------------------------
    def generate_args(self) -> list[str]:
        """Return the `gammapilot generate` arguments the recipe's flags give."""
        args = ["generate", "--out", str(self.data)]
        for key, value in self.recipe.generate.items():
            flag = "--" + key.replace("_", "-")
            if isinstance(value, bool):
                args += [flag] if value else []
            elif isinstance(value, list):
                args += [flag, ",".join(str(v) for v in value)]
            else:
                args += [flag, str(value)]
        return args

    def expected_generator_config(self) -> str:
        """Return the generator config JSON `generate` would record for the recipe's flags."""
        import argparse

        from gammapilot.sim_harness.generate_cli import generator_config, register

        sub = argparse.ArgumentParser(prog="gammapilot").add_subparsers()
        register(sub)
        parser = sub.choices["generate"]
        try:
            args = parser.parse_args(self.generate_args()[1:])
        except SystemExit:
            raise ValueError(f"recipe {self.recipe.path}: [generate] holds a field that is not "
                             "a `gammapilot generate` flag (see gammapilot generate --help)"
                             ) from None
        return generator_config(args).to_json()

    def generate(self) -> tuple[str, bool]:
        """Generate the dataset, or reuse one made with the same config."""
        expected = json.loads(self.expected_generator_config())
        if self.data.is_file():
            import h5py

            with h5py.File(self.data, "r") as f:
                stored = f["data"].attrs.get("generator_config")
            stored = json.loads(stored) if stored is not None else None
            if stored != expected:
                diff = sorted(k for k in set(expected) | set(stored or {})
                              if (stored or {}).get(k) != expected.get(k))
                raise PipelineError(f"{self.data} was generated with another config (differs in"
                                    f" {', '.join(diff) or 'everything'}); remove it or choose "
                                    "another --out")
            return f"reused {self.data} (sha256 {self.dataset_sha256()[:12]})", False
        self._run(self.generate_args())
        return f"made {self.data} (sha256 {self.dataset_sha256()[:12]})", True

    def member_state(self, m: Member) -> tuple[str, int]:
        """Return ('done' | 'partial' | 'new', last epoch) of a member's run.

        Raises PipelineError when the folder holds another config's or another dataset's run.
        """
        last = m.run_dir / "checkpoints" / "last.json"
        if not last.is_file():
            if (m.run_dir / "checkpoints").exists() and any((m.run_dir / "checkpoints").iterdir()):
                raise PipelineError(f"{m.run_dir}: holds checkpoints without last.json; "
                                    "remove the folder to train it again")
            return "new", 0
        ptr = json.loads(last.read_text())
        state = json.loads((m.run_dir / "checkpoints" / ptr["dir"] / "state.json").read_text())
        had = state.get("config_sha256") or "?"
        if had != m.config_sha256:
            raise PipelineError(f"{m.run_dir}: trained with another config than "
                                f"{m.config_file} (config hash {had[:12]}, expected "
                                f"{m.config_sha256[:12]}); remove it or choose another --out")
        stored = state.get("dataset", {}).get("sha256")
        if stored and stored != self.dataset_sha256():
            raise PipelineError(f"{m.run_dir}: trained on another dataset (sha256 "
                                f"{stored[:12]}); remove it or choose another --out")
        return ("done" if int(ptr["epoch"]) >= m.epochs else "partial"), int(ptr["epoch"])

    def train_args(self, m: Member, resume: bool) -> list[str]:
        """Return the `gammapilot train` arguments of a member (with --resume to continue one)."""
        t = self.recipe.train
        return ["train", str(self.data), "--config", str(m.config_file), "--out",
                str(m.run_dir), "--threads", str(t.threads), "--quiet",
                "--seed", str(m.seed),
                *(["--resume"] if resume else [])]

    def train(self) -> tuple[str, bool]:
        """Train the members not yet done, side by side as the cores allow."""
        todo = []
        for m in self.members:
            state, epoch = self.member_state(m)
            if state != "done":
                todo.append((m, state == "partial", epoch))
        if not todo:
            return f"reused {len(self.members)} member run(s) under {self.out / 'train'}", False
        t = self.recipe.train
        at_once = t.parallel or max(1, (os.cpu_count() or 1) // t.threads)
        total = sum(m.epochs for m in self.members)
        done0 = total - sum(m.epochs - e for m, _, e in todo)
        from tqdm import tqdm

        bar = tqdm(total=total, initial=done0, desc="train (epochs, all members)",
                   disable=None if self.progress else True, leave=False)
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        running: list[tuple[Member, subprocess.Popen, Any]] = []
        failed: list[str] = []
        queue = list(todo)
        try:
            while queue or running:
                while queue and len(running) < at_once:
                    m, resume, _ = queue.pop(0)
                    m.run_dir.mkdir(parents=True, exist_ok=True)
                    log = open(m.run_dir.parent / f"{m.name}.log", "a")  # noqa: SIM115
                    proc = subprocess.Popen(gammapilot_command(*self.train_args(m, resume)),
                                            env=env, stdout=log, stderr=subprocess.STDOUT)
                    running.append((m, proc, log))
                    self.echo(f"pipeline: train {m.name} ({'resumed' if resume else 'new'}, "
                              f"{m.epochs} epochs, {t.threads} thread(s); log {log.name})")
                time.sleep(2)
                for item in list(running):
                    m, proc, log = item
                    if proc.poll() is not None:
                        running.remove(item)
                        log.close()
                        if proc.returncode != 0:
                            failed.append(f"{m.name} (exit {proc.returncode}; its output: "
                                          f"{log.name})")
                bar.n = done0 + sum(self._epochs_done(m) - e for m, _, e in todo)
                bar.refresh()
        finally:
            for _, proc, log in running:
                proc.terminate()
                proc.wait()
                log.close()
            bar.close()
        if failed:
            raise PipelineError(f"training failed: {'; '.join(failed)}")
        return f"trained {', '.join(m.name for m, _, _ in todo)}", True

    @staticmethod
    def _epochs_done(m: Member) -> int:
        last = m.run_dir / "checkpoints" / "last.json"
        try:
            return int(json.loads(last.read_text())["epoch"])
        except (OSError, ValueError, KeyError):
            return 0

    def export_inputs(self) -> dict[str, Any]:
        """Return the export's inputs: each member's best checkpoint and its weights' SHA-256."""
        out = {}
        for m in self.members:
            best = json.loads((m.run_dir / "checkpoints" / "best.json").read_text())
            weights = m.run_dir / "checkpoints" / best["dir"] / "model.safetensors"
            out[m.name] = {"best": best["dir"], "weights_sha256": file_sha256(weights)}
        out["samples"] = self.recipe.export_samples
        return out

    def export(self) -> tuple[str, bool]:
        """Export the members as one ensemble, or reuse an export of the same inputs."""
        inputs = self.export_inputs()
        rec = self.steps.get("export", {})
        if (self.model.is_file() and rec.get("inputs") == inputs
                and rec.get("model_sha256") == file_sha256(self.model)):
            return f"reused {self.model}", False
        self._run(["export", *[str(m.run_dir) for m in self.members], "--out", str(self.model),
                   "--samples", str(self.recipe.export_samples), "--quiet"],
                  log=self.out / "export.log")
        self._record("export", inputs=inputs, model_sha256=file_sha256(self.model),
                     parity=(self.out / "export.log").read_text().strip().splitlines()[-1])
        return f"wrote {self.model} ({self.model.stat().st_size / 1e6:.1f} MB)", True

    def evaluate(self) -> tuple[str, bool]:
        """Evaluate the model closed loop on each seed, reusing evaluations of the same settings.

        The seeds not yet evaluated run side by side while the cores allow (each in threads of
        its own: the work is in the service, rollout and metrics processes they start).
        """
        ev = self.recipe.evaluate
        sha = file_sha256(self.model)
        got: dict[int, str] = {}
        todo: list[tuple[int, Path, dict[str, Any]]] = []
        for seed in ev.seeds:
            folder = self.out / "closed_loop" / f"seed-{seed}"
            key = {"model_sha256": sha, "episodes": ev.episodes, "seed": seed,
                   "stop_rule": ev.stop_rule, "references": ev.references,
                   "query_timeout_s": ev.query_timeout_s}
            # at their defaults out of the key, as evaluations recorded before them have it
            key.update({k: v for k, v in (("refine", ev.refine),
                                           ("done_threshold", ev.done_threshold),
                                           ("handoff", ev.handoff))
                        if v != getattr(EvaluateStep, k)})
            rec = self.steps.get("evaluate", {}).get(f"seed-{seed}", {})
            if rec.get("key") == key and (folder / "table.json").is_file():
                got[seed] = f"seed {seed} reused"
                continue
            if folder.exists():
                shutil.rmtree(folder)  # an evaluation of another model: made again
            todo.append((seed, folder, key))

        def one(seed: int, folder: Path, progress: bool) -> tuple[list[dict[str, Any]], float]:
            t0 = time.monotonic()
            threshold = (() if ev.done_threshold is None
                         else ("--done-threshold", str(ev.done_threshold)))
            rows = evaluate([ModelSpec(self.recipe.name, self.model, ev.stop_rule,
                                       rollout_args=threshold)],
                            Evaluation(episodes=ev.episodes, seed=seed,
                                       references=ev.references,
                                       query_timeout_s=ev.query_timeout_s,
                                       pictures=ev.pictures, refine=ev.refine,
                                       handoff=ev.handoff,
                                       progress=progress and self.progress),
                            folder, echo=False)
            return rows, time.monotonic() - t0

        at_once = min(len(todo), ev.parallel or (os.cpu_count() or 1)) or 1
        if at_once > 1:
            self.echo(f"pipeline: evaluate seeds {', '.join(str(s) for s, _, _ in todo)} side "
                      f"by side ({at_once} at once)")
        with ThreadPoolExecutor(max_workers=at_once) as pool:
            # one progress bar on the terminal: the first evaluation's
            futures = {pool.submit(one, seed, folder, i == 0): (seed, key)
                       for i, (seed, folder, key) in enumerate(todo)}
            for fut in as_completed(futures):
                seed, key = futures[fut]
                rows, wall = fut.result()
                self.echo(f"seed {seed}:\n{table(rows)}")
                self._record("evaluate", **{f"seed-{seed}": {"key": key,
                                                             "wall_s": round(wall, 1)}})
                mine = next(r for r in rows if r["policy"] == self.recipe.name)
                got[seed] = f"seed {seed}: {mine['success_rate']:.0%} success"
        return "; ".join(got[s] for s in ev.seeds), bool(todo)

    def card(self) -> dict[str, Any]:
        """Return the model card: what the model is, how it was made, what it achieves."""
        import h5py

        with h5py.File(self.data, "r") as f:
            gen = json.loads(f["data"].attrs["generator_config"])
            splits = {s: len(f["mask"][s]) for s in f["mask"]}
        figures = {}
        for seed in self.recipe.evaluate.seeds:
            rows = json.loads((self.out / "closed_loop" / f"seed-{seed}" / "table.json"
                               ).read_text())["rows"]
            figures[f"seed-{seed}"] = {r["policy"]: {"episodes": r["episodes"], **{
                k: r.get(k) for k in CARD_COLUMNS}} for r in rows}
        try:
            root = Path(self.recipe.path).resolve().parent
            commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"],
                                    capture_output=True, text=True).stdout.strip()
            dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                    "--untracked-files=no"],
                                   capture_output=True, text=True).stdout.strip()
        except OSError:
            commit, dirty = "", ""
        return {
            "name": self.recipe.name,
            "model_sha256": file_sha256(self.model),
            "size_bytes": self.model.stat().st_size,
            "recipe": {"file": _repo_path(self.recipe.path), "sha256": self.recipe.sha256(),
                       **self.recipe.to_dict(),
                       "members": [_repo_path(p) for p in self.recipe.members]},
            "members": [{"name": m.name, "config": _repo_path(m.config_file),
                         "config_sha256": m.config_sha256, "epochs": m.epochs, "seed": m.seed}
                        for m in self.members],
            "dataset": {"file": self.data.name, "sha256": self.dataset_sha256(),
                        "generator_config": gen, "splits": splits},
            "commit": commit + ("+dirty" if dirty else "") if commit else "unknown",
            "closed_loop": figures,
            "stop_rule": self.recipe.evaluate.stop_rule,
            **({"done_threshold": self.recipe.evaluate.done_threshold}
               if self.recipe.evaluate.done_threshold is not None else {}),
            "step_wall_s": {k: self.steps[k]["wall_s"] for k in STEPS
                            if "wall_s" in self.steps.get(k, {}) and k != "report"},
        }

    def report(self) -> tuple[str, bool]:
        """Write card.json and report.md (always: they read the other steps' records)."""
        card = self.card()
        atomic_write_text(self.out / "card.json", json.dumps(card, indent=1, sort_keys=True)
                          + "\n")
        atomic_write_text(self.out / "report.md", card_markdown(card, self.out))
        return f"wrote {self.out / 'card.json'}, {self.out / 'report.md'}", True

    def run(self, steps: tuple[str, ...] = STEPS) -> None:
        """Run the given steps in the pipeline's order, each timed."""
        self.out.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        for step in STEPS:
            if step in steps:
                self._timed(step, getattr(self, step))
        self.echo(f"pipeline: all steps {fmt_time(time.monotonic() - t0)}; report: "
                  f"{self.out / 'report.md'}")

    def ship(self, target: str | Path) -> str:
        """Copy the model and its card (target with .card.json, .md) atomically."""
        target = Path(target)
        if target.suffix != ".onnx":
            raise ValueError(f"--ship {target}: give the .onnx file to write")
        card = json.loads((self.out / "card.json").read_text())
        atomic_write_bytes(target, self.model.read_bytes())
        atomic_write_text(target.with_suffix(".card.json"),
                          json.dumps(card, indent=1, sort_keys=True) + "\n")
        atomic_write_text(target.with_suffix(".md"), card_markdown(card, None))
        return f"shipped {target} and its card ({target.with_suffix('.card.json')})"


def _repo_path(p: Path) -> str:
    """Return a path as the repository names it (relative to the checkout), else as given."""
    p = Path(p).resolve()
    for parent in p.parents:
        if (parent / ".git").exists():
            return str(p.relative_to(parent))
    return str(p)


def card_markdown(card: dict[str, Any], out: Path | None) -> str:
    """Format the card as a page a person reads: what, how made, what it achieves."""
    gen = card["dataset"]["generator_config"]
    lines = [f"# {card['name']}", "",
             f"An ensemble of {len(card['members'])} networks exported as one ONNX graph "
             f"({card['size_bytes'] / 1e6:.1f} MB, sha256 {card['model_sha256'][:12]}), "
             f"built by `gammapilot pipeline {card['recipe']['file']}` at commit "
             f"{card['commit'][:12]}.", "",
             "| member | recipe | config sha256 | epochs | seed |", "|---|---|---|---|---|"]
    lines += [f"| {m['name']} | {m['config']} | {m['config_sha256'][:12]} | {m['epochs']} | "
              f"{m.get('seed', '')} |" for m in card["members"]]
    splits = card["dataset"].get("splits", {})
    made = (f"the {splits['train']} training demonstrations ({splits.get('valid', 0)} more for "
            "validation) of " if splits.get("train") else "")
    lines += ["", f"Trained on {made}a draw of {gen.get('n_demos')} expert demonstrations "
              f"(generator seed {gen.get('seed')}, dataset sha256 "
              f"{card['dataset']['sha256'][:12]}).", "",
              f"## Closed loop through the service (stop rule `{card['stop_rule']}`"
              + (f", done >= {card['done_threshold']}" if "done_threshold" in card else "")
              + ")", "",
              "| held-out episodes | policy | episodes | success | coverage vs expert % | "
              "contacts | done | time limit | dist. err. cm | tilt deg | nodes found |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for stream, rows in card["closed_loop"].items():
        for policy, r in rows.items():
            def f(k: str, spec: str, r: dict[str, Any] = r) -> str:
                v = r.get(k)
                return spec.format(v) if v is not None else "n/a"
            lines.append(f"| {stream} | {policy} | {r['episodes']} | "
                         f"{f('success_rate', '{:.0%}')} | "
                         f"{f('coverage_vs_expert_pct', '{:.1f}')} | {f('contacts', '{}')} | "
                         f"{f('ends_done', '{}')} | {f('ends_time_limit', '{}')} | "
                         f"{f('distance_error_cm', '{:.2f}')} | {f('tilt_deg', '{:.1f}')} | "
                         f"{f('detection_rate', '{:.0%}')} |")
    walls = card.get("step_wall_s", {})
    if walls:
        lines += ["", "## Time per step", "", "| step | wall time |", "|---|---|"]
        lines += [f"| {k} | {fmt_time(walls[k])} |" for k in STEPS if walls.get(k) is not None]
        lines.append(f"| all | {fmt_time(sum(v for v in walls.values() if v))} |")
    if out is not None:
        lines += ["", f"Reports per episode: {out / 'closed_loop'}/seed-*/"]
    return "\n".join(lines) + "\n"

