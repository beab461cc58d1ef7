"""Checkpoints without pickle: weights and optimiser tensors in safetensors, the rest in JSON.

A run directory holds checkpoints/epoch_XXXX/{model,optimizer}.safetensors + state.json, and
the pointers checkpoints/last.json and checkpoints/best.json; every file is written atomically
and a pointer is moved only after its checkpoint is complete, so a crash never leaves a
half-written checkpoint behind a pointer.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from gammapilot.common.atomic import atomic_path, atomic_write_text
from gammapilot.training.configuration_gamma import ExperimentConfig
from gammapilot.training.modeling_gamma import Policy, build_policy

MODEL_FILE = "model.safetensors"  # the weights to use (the EMA when the run keeps one)
TRAIN_MODEL_FILE = "train_model.safetensors"  # the raw training weights, with an EMA only
OPTIM_FILE = "optimizer.safetensors"
STATE_FILE = "state.json"


class CheckpointError(ValueError):
    """A checkpoint is missing, incomplete or does not match the run."""


def _save_tensors(tensors: dict[str, torch.Tensor], target: Path, meta: dict[str, str]) -> None:
    with atomic_path(target) as tmp:
        save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(tmp), meta)


def optimizer_to_flat(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list]:
    """Optimizer state dict -> (tensors 'state.<param>.<key>', JSON-able param_groups)."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            tensors[f"state.{pid}.{k}"] = v if isinstance(v, torch.Tensor) else torch.tensor(v)
    return tensors, sd["param_groups"]


def optimizer_from_flat(
    opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], groups: list
) -> None:
    """Load an optimizer's state from `optimizer_to_flat`'s (tensors, param_groups), in place."""
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, v in tensors.items():
        _, pid, key = name.split(".", 2)
        state.setdefault(int(pid), {})[key] = v
    opt.load_state_dict({"state": state, "param_groups": groups})


def save_checkpoint(
    run_dir: Path,
    epoch: int,
    model: Policy,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    state: dict[str, Any],
    ema: Policy | None = None,
) -> Path:
    """Write checkpoints/epoch_<epoch>/ and move last.json onto it; return the folder.

    With an `ema`, model.safetensors holds the EMA (what evaluation and export use) and the
    training weights go to train_model.safetensors (what --resume continues from).
    """
    ck = Path(run_dir) / "checkpoints" / f"epoch_{epoch:04d}"
    ck.mkdir(parents=True, exist_ok=True)
    meta = {"config": json.dumps(state["config"], sort_keys=True)}
    _save_tensors((ema or model).state_dict(), ck / MODEL_FILE, meta)
    if ema is not None:
        _save_tensors(model.state_dict(), ck / TRAIN_MODEL_FILE, meta)
    tensors, groups = optimizer_to_flat(optimizer)
    _save_tensors(tensors, ck / OPTIM_FILE, {})
    full = {**state, "epoch": epoch, "optimizer_param_groups": groups,
            "scheduler": scheduler.state_dict()}
    atomic_write_text(ck / STATE_FILE, json.dumps(full, indent=1, sort_keys=True))
    atomic_write_text(ck.parent / "last.json", json.dumps({"epoch": epoch, "dir": ck.name}))
    return ck


def mark_best(run_dir: Path, epoch: int, metric: str, value: float) -> None:
    """Point best.json at epoch `epoch`, with the figure `metric` = `value` it was chosen by."""
    ck = Path(run_dir) / "checkpoints"
    atomic_write_text(ck / "best.json", json.dumps(
        {"epoch": epoch, "dir": f"epoch_{epoch:04d}", "select_by": metric, metric: value}))


def prune(run_dir: Path) -> None:
    """Remove epoch folders that neither last.json nor best.json points at."""
    ck = Path(run_dir) / "checkpoints"
    keep = set()
    for ptr in ("last.json", "best.json"):
        if (ck / ptr).is_file():
            keep.add(json.loads((ck / ptr).read_text())["dir"])
    for d in ck.glob("epoch_*"):
        if d.is_dir() and d.name not in keep:
            shutil.rmtree(d, ignore_errors=True)


def resolve(path: str | Path, which: str = "best") -> Path:
    """Return a checkpoint folder from a run directory (its best or last), or the folder given."""
    p = Path(path)
    if (p / MODEL_FILE).is_file() and (p / STATE_FILE).is_file():
        return p
    for base in (p / "checkpoints", p):
        ptr = base / f"{which}.json"
        if ptr.is_file():
            ck = base / json.loads(ptr.read_text())["dir"]
            if not (ck / MODEL_FILE).is_file():
                raise CheckpointError(f"{ptr} points at {ck}, which has no {MODEL_FILE}")
            return ck
    raise CheckpointError(f"{p}: not a checkpoint folder or a run directory with {which}.json")


def read_state(ck: Path) -> dict[str, Any]:
    """Read a checkpoint folder's state.json; raise CheckpointError when it cannot be read."""
    try:
        return json.loads((Path(ck) / STATE_FILE).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{ck}: unreadable {STATE_FILE} ({e})") from e


def stored_config(state: dict[str, Any], ck: Path) -> ExperimentConfig:
    """Return the config of a checkpoint's state.json as this version reads it.

    Options it removed are dropped while off (see ExperimentConfig.from_dict); CheckpointError
    when it cannot be read.
    """
    try:
        return ExperimentConfig.from_dict(state["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{ck}: this version cannot use its config: {e}") from e


def load_policy(path: str | Path, which: str = "best") -> tuple[Policy, dict[str, Any]]:
    """Rebuild the policy from a checkpoint (eval mode, CPU); returns (model, state.json)."""
    ck = resolve(path, which)
    state = read_state(ck)
    cfg = stored_config(state, ck)
    model = build_policy(cfg.policy)
    model.load_state_dict(load_file(str(ck / MODEL_FILE)), strict=True)
    model.eval()
    state["checkpoint_dir"] = str(ck)
    return model, state


def load_training_state(
    ck: Path,
    model: Policy,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    ema: Policy | None = None,
) -> dict[str, Any]:
    """Restore model (and EMA), optimiser and schedule in place from a checkpoint folder.

    For --resume.
    """
    state = read_state(ck)
    if ema is not None:
        if not (ck / TRAIN_MODEL_FILE).is_file():
            raise CheckpointError(f"{ck}: no {TRAIN_MODEL_FILE}; the run kept no EMA")
        ema.load_state_dict(load_file(str(ck / MODEL_FILE)), strict=True)
        model.load_state_dict(load_file(str(ck / TRAIN_MODEL_FILE)), strict=True)
    else:
        model.load_state_dict(load_file(str(ck / MODEL_FILE)), strict=True)
    optimizer_from_flat(optimizer, load_file(str(ck / OPTIM_FILE)), state["optimizer_param_groups"])
    scheduler.load_state_dict(state["scheduler"])
    return state
