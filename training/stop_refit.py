"""Refit the learned stop alone, the rest of the network frozen (DAgger's `--fine-tune stop`).

Why a separate fit: the stop head overfits first (the validation stop BCE is lowest at epoch 2
and rises while the distance error still falls, docs/results/2026-12-coverage-input.md), and
what it must learn most is what the learner's own states look like at the end of a scan and
after a skipped stretch: DAgger's states. Fine-tuning the whole network on them costs minutes
per epoch and moves the motion too. With the trunk frozen, the stop head's input (the decoder's
pooled output and the coverage features, `GammaPolicy.stop_input`) is computed once per sample,
and the two-layer head trains on it in seconds, with early stopping on held-out states: the
validation split's demonstrations plus every `holdout_every`-th added (DAgger) episode.

The result is a run directory like a training run's (checkpoints/epoch_0000 with best.json
and last.json pointing at it), so `export`, `evaluate`, `dagger --init` and the harness take
it as they are; stop_refit.json holds the fit's curve and stop_refit.png draws it.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from tqdm import tqdm

from gammapilot.common.atomic import atomic_path, atomic_write_text
from gammapilot.training import checkpoint as ckpt
from gammapilot.training.dataset import SplitData
from gammapilot.training.modeling_gamma import GammaEnsemble, GammaPolicy, Policy

RESULT_FILE = "stop_refit.json"


@dataclasses.dataclass(frozen=True)
class StopRefitConfig:
    """The head's fit: Adam, minibatches, early stopping on the held-out BCE.

    Adam at `lr` with `weight_decay`, minibatches of `batch_size`, at most `epochs` passes,
    stopped after `patience` passes without a lower held-out BCE (the best is kept).
    `holdout_every`: every k-th added demonstration is held out (k >= 2).
    """

    epochs: int = 300
    patience: int = 30
    lr: float = 1e-3
    weight_decay: float = 1e-4
    batch_size: int = 512
    holdout_every: int = 5
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("epochs", "patience", "batch_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
        if not isinstance(self.holdout_every, int) or self.holdout_every < 2:
            raise ValueError(f"holdout_every: must be an integer >= 2, got "
                             f"{self.holdout_every!r}")
        if not self.lr > 0 or not self.weight_decay >= 0:
            raise ValueError(f"lr must be > 0 and weight_decay >= 0, got {self.lr!r}, "
                             f"{self.weight_decay!r}")


def members(model: Policy) -> list[GammaPolicy]:
    """Return the networks whose stop heads are fitted: the policy or each ensemble member."""
    nets = list(model.members) if isinstance(model, GammaEnsemble) else [model]
    if any(m.stop_head is None for m in nets):
        raise ValueError("this policy has no stop head (train it with policy.stop_head=true)")
    return nets


@torch.no_grad()
def stop_inputs(nets: Sequence[GammaPolicy], data: SplitData, batch_size: int = 128,
                progress: bool = False, desc: str = "stop inputs") -> list[torch.Tensor]:
    """Return each network's stop-head input for every sample of `data` ([S, F] per network).

    In eval mode: one forward pass of the trunk over the split.
    """
    for m in nets:
        m.eval()
    out: list[list[torch.Tensor]] = [[] for _ in nets]
    starts = range(0, len(data), batch_size)
    for s in tqdm(starts, desc=desc, disable=None if progress else True, leave=False,
                  unit="batch"):
        b = data.batch(torch.arange(s, min(len(data), s + batch_size)))
        for k, m in enumerate(nets):
            z, feats = m.trunk(b["image"], b["pose"], None, b.get("history"),
                               count_rate=b.get("count_rate"))
            out[k].append(m.stop_input(z, feats))
    return [torch.cat(parts) for parts in out]


def _bce(head: torch.nn.Module, x: torch.Tensor, y: torch.Tensor) -> float:
    with torch.no_grad():
        return float(F.binary_cross_entropy_with_logits(head(x)[:, 0], y))


def fit_head(head: torch.nn.Module, x_train: torch.Tensor, y_train: torch.Tensor,
             x_hold: torch.Tensor, y_hold: torch.Tensor, cfg: StopRefitConfig,
             ) -> tuple[torch.nn.Module, list[dict[str, float]]]:
    """Fit `head` (a copy; the argument is untouched) on (x_train, y_train).

    Early-stopped on the held-out BCE; returns the best head (the start when nothing beats it)
    and the curve (epoch 0: the start).
    """
    gen = torch.Generator().manual_seed(cfg.seed)
    head = copy.deepcopy(head).train()
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rows = [{"epoch": 0, "train_bce": _bce(head, x_train, y_train),
             "hold_bce": _bce(head, x_hold, y_hold)}]
    best, best_state, since = rows[0]["hold_bce"], copy.deepcopy(head.state_dict()), 0
    for epoch in range(1, cfg.epochs + 1):
        order = torch.randperm(len(x_train), generator=gen)
        for s in range(0, len(order), cfg.batch_size):
            i = order[s : s + cfg.batch_size]
            loss = F.binary_cross_entropy_with_logits(head(x_train[i])[:, 0], y_train[i])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        rows.append({"epoch": epoch, "train_bce": _bce(head, x_train, y_train),
                     "hold_bce": _bce(head, x_hold, y_hold)})
        if rows[-1]["hold_bce"] < best - 1e-6:
            best, best_state, since = rows[-1]["hold_bce"], copy.deepcopy(head.state_dict()), 0
        else:
            since += 1
            if since >= cfg.patience:
                break
    head.load_state_dict(best_state)
    return head.eval(), rows


def holdout_samples(data: SplitData, every: int) -> torch.Tensor:
    """Return [S] bool: the samples of every `every`-th added (non-expert) demonstration.

    Or of the last one when there are fewer than `every` (ValueError with fewer than two).
    """
    added = [i for i, src in enumerate(data.source) if src != "expert"]
    if len(added) < 2:
        raise ValueError(f"refit_stop: {len(added)} added demonstrations; the stop refit needs "
                         "DAgger states (add_train) of at least 2 episodes, one held out")
    held = torch.zeros(len(data.demos), dtype=torch.bool)
    held[added[every - 1 :: every] or added[-1:]] = True
    return held[data.demo]


def refit_stop(
    data_path: str | Path, init_run: str | Path, out: str | Path,
    add_train: Sequence[str | Path], cfg: StopRefitConfig = StopRefitConfig(),
    scenes: Sequence[str | int] | None = None, progress: bool = True,
    threads: int | None = None, log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Refit `init_run`'s stop head(s) on the training split plus `add_train` (DAgger files).

    The rest is frozen; the run is written to `out` (refused when it holds checkpoints).
    Returns the summary stored in out/stop_refit.json.
    """
    from gammapilot.training.train import check_run_dir, load_splits

    out = Path(out)
    check_run_dir(out, resume=False)
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(cfg.seed)
    model, state = ckpt.load_policy(init_run)
    nets = members(model)
    pc = model.config
    train_data, valid_data = load_splits(data_path, list(add_train), pc, None, progress, scenes)
    held = holdout_samples(train_data, cfg.holdout_every)
    x_train = stop_inputs(nets, train_data, progress=progress, desc="stop inputs (train)")
    x_valid = stop_inputs(nets, valid_data, progress=progress, desc="stop inputs (valid)")
    y_train, y_valid = train_data.done, valid_data.done
    curves, before, after = [], [], []
    for k, m in enumerate(nets):
        xh = torch.cat([x_train[k][held], x_valid[k]])
        yh = torch.cat([y_train[held], y_valid])
        head, rows = fit_head(m.stop_head, x_train[k][~held], y_train[~held], xh, yh, cfg)
        m.stop_head.load_state_dict(head.state_dict())
        curves.append(rows)
        best = min(rows, key=lambda r: r["hold_bce"])
        before.append(rows[0]["hold_bce"])
        after.append(best["hold_bce"])
        log(f"stop head {k}: held-out BCE {rows[0]['hold_bce']:.4f} -> {best['hold_bce']:.4f} "
            f"(epoch {best['epoch']} of {len(rows) - 1})")
    summary = {
        "init_run": str(init_run), "add_train": [str(p) for p in add_train],
        "config": dataclasses.asdict(cfg), "train_samples": int((~held).sum()),
        "holdout_samples": int(held.sum()), "valid_samples": len(valid_data),
        "hold_bce_before": before, "hold_bce_after": after, "curves": curves,
        "expert_valid": _split_bce(model, x_valid, y_valid),
    }
    _write_run(out, model, state, summary, train_data)
    plot_refit(curves, out / "stop_refit.png")
    atomic_write_text(out / RESULT_FILE, json.dumps(summary, indent=1, sort_keys=True))
    return summary


def _split_bce(model: Policy, xs: list[torch.Tensor], y: torch.Tensor) -> float:
    """Return the policy's stop BCE on precomputed inputs (an ensemble's mean probability)."""
    with torch.no_grad():
        p = torch.stack([torch.sigmoid(m.stop_head(x)[:, 0])
                         for m, x in zip(members(model), xs, strict=True)]).mean(0)
        return float(F.binary_cross_entropy(p.clamp(1e-6, 1 - 1e-6), y))


def _write_run(out: Path, model: Policy, init_state: dict[str, Any], summary: dict[str, Any],
               train_data: SplitData) -> None:
    """Write the refitted policy as a one-checkpoint run (pointers written last)."""
    ck = out / "checkpoints" / "epoch_0000"
    ck.mkdir(parents=True, exist_ok=True)
    state = {k: v for k, v in init_state.items() if k != "checkpoint_dir"}
    state["dataset"] = {**state.get("dataset", {}), "add_train": summary["add_train"],
                        "init_from": summary["init_run"],
                        "train_demos": len(train_data.demos),
                        "train_samples": len(train_data)}
    state["stop_refit"] = {k: summary[k] for k in ("config", "hold_bce_before",
                                                    "hold_bce_after", "expert_valid")}
    state["epoch"] = 0
    meta = {"config": json.dumps(state["config"], sort_keys=True)}
    ckpt._save_tensors(model.state_dict(), ck / ckpt.MODEL_FILE, meta)
    atomic_write_text(ck / ckpt.STATE_FILE, json.dumps(state, indent=1, sort_keys=True))
    pointer = json.dumps({"epoch": 0, "dir": ck.name, "select_by": "stop_refit"})
    atomic_write_text(ck.parent / "best.json", pointer)
    atomic_write_text(ck.parent / "last.json", pointer)


def plot_refit(curves: Sequence[Sequence[dict[str, float]]], target: Path) -> None:
    """Plot the fit's training and held-out BCE per pass, one line pair per network (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for k, rows in enumerate(curves):
        e = [r["epoch"] for r in rows]
        tag = f" (network {k})" if len(curves) > 1 else ""
        ax.plot(e, [r["train_bce"] for r in rows], "-", label=f"train{tag}")
        ax.plot(e, [r["hold_bce"] for r in rows], "--", label=f"held out{tag}")
    ax.set_xlabel("pass over the stop-head inputs (0: the trained head)")
    ax.set_ylabel("stop BCE")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right")
    ax.set_title("stop head refitted, the rest of the network frozen")
    fig.tight_layout()
    with atomic_path(target) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
