"""The pipeline's recipe file (TOML): what to generate, which members to train, how to evaluate.

configs/scan.toml is the shipped policy's; `gammapilot pipeline --set` changes a field for
one run (e.g. `--set train.seed=1` for another training seed).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tomllib
from pathlib import Path
from typing import Any


@dataclasses.dataclass
class TrainStep:
    """How the members train: torch threads each, and an optional training seed.

    They train side by side while the cores allow (two on two cores, one thread each); the seed
    replaces every member's.
    """

    threads: int = 1
    parallel: int = 0  # members at once; 0: cores // threads
    seed: int | None = None


@dataclasses.dataclass
class EvaluateStep:
    """The closed-loop evaluation: held-out episodes of each seed's stream, through the service.

    With the stop rule the members were trained for. The seeds run side by side while the
    cores allow (each evaluation keeps about one core busy: the rollout and the service take
    turns); the episodes and their results do not depend on it.
    """

    episodes: int = 50
    seeds: list[int] = dataclasses.field(default_factory=lambda: [0])
    stop_rule: str = "done"
    query_timeout_s: float = 10.0
    references: bool = True
    parallel: int = 0  # seeds at once; 0: one per core
    # which episodes get their PNGs in the reports (metrics --pictures): the failures, a third
    # of the evaluation's CPU saved against "all"; no effect on the figures
    pictures: str = "failed"
    # the expert's plan in the rollouts (rollout --refine): with its count-aware moves, the
    # expert reference a count-aware policy is measured against (its labels and time limit too)
    refine: str = "none"
    # after the policy's stop, the planner's second looks over its counts (rollout --handoff;
    # needs refine): the learned raster with the count-aware expert's moves
    handoff: bool = False
    # the client's done threshold (rollout --done-threshold; None: the client's default, 0.5)
    done_threshold: float | None = None


@dataclasses.dataclass
class Recipe:
    """One policy from nothing.

    `generate` flags, member config files (relative to the recipe file), training, export and
    evaluation settings.
    """

    name: str
    path: Path
    generate: dict[str, Any]
    members: list[Path]
    train: TrainStep
    evaluate: EvaluateStep
    export_samples: int = 16
    # each member's own training seed ([[members]] seed = N; None: the file's, or [train] seed)
    member_seeds: list[int | None] = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
        self.member_seeds = list(self.member_seeds) or [None] * len(self.members)

    def to_dict(self) -> dict[str, Any]:
        """Return the recipe as a plain dict (the member files as the recipe names them).

        The members relative to the recipe's folder, as written in it, so the hash does not
        depend on where the recipe was read from.
        """
        def named(m: Path) -> str:
            return os.path.relpath(m, self.path.parent)

        evaluate = dataclasses.asdict(self.evaluate)
        if self.evaluate.pictures == EvaluateStep.pictures:
            del evaluate["pictures"]  # as the recipes written before it was an option hash
        for name in ("refine", "done_threshold", "handoff"):
            if getattr(self.evaluate, name) == getattr(EvaluateStep, name):
                del evaluate[name]  # likewise

        return {"name": self.name, "generate": self.generate,
                "members": [named(m) if s is None else f"{named(m)} (seed {s})"
                            for m, s in zip(self.members, self.member_seeds, strict=True)],
                "train": dataclasses.asdict(self.train),
                "evaluate": evaluate,
                "export": {"samples": self.export_samples}}

    def sha256(self) -> str:
        """Return the SHA-256 of the recipe's sorted JSON, hex."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()


SECTIONS = {"name", "generate", "members", "train", "evaluate", "export"}


def _section(cls: type, where: str, values: Any) -> Any:
    if not isinstance(values, dict):
        raise ValueError(f"{where}: must be a table, got {json.dumps(values)}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {', '.join(unknown)} (known: "
                         f"{', '.join(fields)})")
    try:
        return cls(**values)
    except TypeError as e:
        raise ValueError(f"{where}: {e}") from None


def load_recipe(path: str | Path, overrides: list[str] = ()) -> Recipe:
    """Read the recipe file with `SECTION.FIELD=VALUE` overrides (VALUE as JSON, else a string).

    Raises ValueError naming the file and the field for anything unknown or out of range.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"recipe {path}: is a folder; give the .toml file (e.g. "
                         "configs/scan.toml)")
    if not path.is_file():
        raise ValueError(f"recipe {path}: no such file")
    try:
        table = tomllib.loads(path.read_text())
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"recipe {path}: not valid TOML ({e})") from None
    for item in overrides:
        key, sep, raw = item.partition("=")
        section, dot, field = key.partition(".")
        if not sep or not dot or not field:
            raise ValueError(f"--set: expected SECTION.FIELD=VALUE, got {item!r}")
        if section not in SECTIONS - {"name", "members"}:
            raise ValueError(f"--set {key}: no section {section!r} (generate, train, evaluate, "
                             "export)")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        table.setdefault(section, {})[field] = value
    unknown = sorted(set(table) - SECTIONS)
    if unknown:
        raise ValueError(f"recipe {path}: unknown section(s) {', '.join(unknown)} (known: "
                         f"{', '.join(sorted(SECTIONS))})")
    where = f"recipe {path}"
    members = table.get("members")
    if not isinstance(members, list) or not members or not all(
            isinstance(m, dict) and "config" in m and set(m) <= {"config", "seed"}
            and isinstance(m["config"], str)
            and (not isinstance(m.get("seed", 0), bool) and isinstance(m.get("seed", 0), int)
                 and m.get("seed", 0) >= 0)
            for m in members):
        raise ValueError(f"{where}: [[members]]: one or more tables, each with config = "
                         "\"FILE\" (a training recipe, relative to this file) and optionally "
                         "seed = N (its training seed, an integer >= 0)")
    member_paths = [(path.parent / m["config"]) for m in members]
    for m in member_paths:
        if not m.is_file():
            raise ValueError(f"{where}: member config {m} does not exist")
    gen = table.get("generate", {})
    if not isinstance(gen, dict):
        raise ValueError(f"{where}: [generate] must be a table")
    export = table.get("export", {})
    if not isinstance(export, dict) or set(export) - {"samples"}:
        raise ValueError(f"{where}: [export]: only samples = N")
    recipe = Recipe(
        name=str(table.get("name", path.stem)), path=path, generate=dict(gen),
        members=member_paths,
        train=_section(TrainStep, f"{where}: [train]", table.get("train", {})),
        evaluate=_section(EvaluateStep, f"{where}: [evaluate]", table.get("evaluate", {})),
        export_samples=int(export.get("samples", 16)),
        member_seeds=[m.get("seed") for m in members],
    )
    _check(recipe, where)
    return recipe


def _check(r: Recipe, where: str) -> None:
    t, e = r.train, r.evaluate
    for name, v, lo in (("train.threads", t.threads, 1), ("train.parallel", t.parallel, 0),
                        ("evaluate.episodes", e.episodes, 1), ("evaluate.parallel", e.parallel, 0),
                        ("export.samples", r.export_samples, 1)):
        if not isinstance(v, int) or isinstance(v, bool) or v < lo:
            raise ValueError(f"{where}: {name} must be an integer >= {lo}, got {v!r}")
    if t.seed is not None and (not isinstance(t.seed, int) or t.seed < 0):
        raise ValueError(f"{where}: train.seed must be an integer >= 0, got {t.seed!r}")
    if not e.seeds or not all(isinstance(s, int) and s >= 0 for s in e.seeds):
        raise ValueError(f"{where}: evaluate.seeds must be a list of integers >= 0, got "
                         f"{e.seeds!r}")
    from gammapilot.client.cli import PICTURES
    from gammapilot.pipeline.closed_loop import STOP_RULES

    if e.pictures not in PICTURES:
        raise ValueError(f"{where}: evaluate.pictures must be one of {', '.join(PICTURES)}, "
                         f"got {e.pictures!r}")

    from gammapilot.sim_harness.generate_cli import REFINE_MOVES

    if e.refine not in REFINE_MOVES:
        raise ValueError(f"{where}: evaluate.refine must be one of {', '.join(REFINE_MOVES)}, got "
                         f"{e.refine!r}")
    if not isinstance(e.handoff, bool):
        raise ValueError(f"{where}: evaluate.handoff must be true or false, got {e.handoff!r}")
    if e.handoff and e.refine == "none":
        raise ValueError(f"{where}: evaluate.handoff needs evaluate.refine (the second looks "
                         "are its moves), e.g. refine = \"gain\"")
    thr = e.done_threshold
    if thr is not None and (isinstance(thr, bool) or not isinstance(thr, int | float)
                            or not 0 < thr <= 1):
        raise ValueError(f"{where}: evaluate.done_threshold must be a number in (0, 1], got "
                         f"{thr!r}")
    if e.stop_rule not in STOP_RULES:
        raise ValueError(f"{where}: evaluate.stop_rule must be one of {', '.join(STOP_RULES)}, "
                         f"got {e.stop_rule!r}")
    if not (isinstance(e.query_timeout_s, int | float) and e.query_timeout_s > 0):
        raise ValueError(f"{where}: evaluate.query_timeout_s must be > 0, got "
                         f"{e.query_timeout_s!r}")
