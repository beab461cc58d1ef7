"""The training loop: AdamW, warm-up + cosine schedule, gradient clipping, seeded, resumable, DDP.

`train(...)` builds a `Trainer` (data, model, optimiser, schedule, EMA, resumed state) and runs
it: per epoch `train_epoch`, `validate`, `save_epoch`. Run alone or under torchrun (WORLD_SIZE
> 1: DistributedDataParallel, gloo on CPU, nccl on GPU). Every source of randomness after
start-up is derived from (seed, epoch, rank), so an epoch-boundary checkpoint plus --resume
continues exactly as an uninterrupted run would.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from gammapilot.common.atomic import atomic_path
from gammapilot.common.digest import file_sha256
from gammapilot.contract.spec import PolicySpec
from gammapilot.training import checkpoint as ckpt
from gammapilot.training.configuration_gamma import ExperimentConfig, GammaPolicyConfig
from gammapilot.training.dataset import (
    SplitData,
    augment_batch,
    camera_intrinsics,
    concat_splits,
    dataset_attrs,
    fit_normalization,
    read_split,
    scene_names,
    spec_from_file,
)
from gammapilot.training.modeling_gamma import Policy, build_policy, count_parameters
from gammapilot.training.resnet import load_torchvision_weights

METRICS_FILE = "metrics.jsonl"


def pick_device(name: str) -> torch.device:
    """'auto' -> cuda if available, else cpu; otherwise the named device (checked)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda asked for, but torch sees no CUDA GPU")
    return dev


@dataclasses.dataclass
class DistInfo:
    """This process's place in a torchrun job: its rank, the number of ranks, its local rank."""
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Whether this is the main rank (rank 0), which writes checkpoints and logs."""
        return self.rank == 0


def init_distributed(device: torch.device) -> DistInfo:
    """Join the torchrun process group when WORLD_SIZE > 1 (env:// rendezvous)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))


def lr_factor(step: int, total: int, warmup: int) -> float:
    """Linear warm-up over `warmup` steps, then cosine decay to 1% at `total`."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * progress))


def _reduce(values: torch.Tensor, info: DistInfo, device: torch.device) -> torch.Tensor:
    """Sum a small CPU tensor over ranks (nccl reduces only GPU tensors, hence the copy)."""
    if info.world <= 1:
        return values
    t = values.to(device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t.cpu()


@torch.no_grad()
def validate(
    model: Policy, data: SplitData, device: torch.device, info: DistInfo, batch_size: int
) -> dict[str, float]:
    """Return mean validation loss terms and mean distance error [cm] over the split.

    Of an ensemble's mean prediction, over all ranks; one forward per batch.
    """
    model.eval()
    idx = torch.arange(info.rank, len(data), info.world)
    sums = torch.zeros(8, dtype=torch.float64)
    for s in range(0, len(idx), batch_size):
        b = {k: v.to(device) for k, v in data.batch(idx[s : s + batch_size]).items()}
        _, logs, (delta, _, done) = model.loss_and_prediction(b)
        dist_m = (delta[:, :3] - b["action"][:, :3]).norm(dim=1).sum().item()
        n = b["pose"].shape[0]
        right = ((done > 0.5) == (b["done"] > 0.5)).sum().item() if done is not None else 0.0
        sums += torch.tensor([logs["loss"] * n, logs["huber"] * n, logs["nll"] * n,
                              logs["quat_norm"] * n, dist_m, n, logs.get("stop_bce", 0.0) * n,
                              right], dtype=torch.float64)
    sums = _reduce(sums, info, device)
    n = max(1.0, float(sums[5]))
    out = {"val_loss": float(sums[0]) / n, "val_huber": float(sums[1]) / n,
           "val_nll": float(sums[2]) / n, "val_quat_norm": float(sums[3]) / n,
           "val_dist_cm": 100.0 * float(sums[4]) / n}
    if model.config.stop_head:
        out.update(val_stop_bce=float(sums[6]) / n, val_done_acc=float(sums[7]) / n)
    return out


@torch.no_grad()
def update_ema(ema: torch.nn.Module, model: torch.nn.Module, decay: float, step: int) -> None:
    """Update the EMA in place: ema <- d * ema + (1 - d) * model.

    For parameters and float buffers (BatchNorm's running statistics), with
    d = min(decay, (1 + step) / (10 + step)); integer buffers are copied.
    """
    d = min(decay, (1.0 + step) / (10.0 + step))
    for e, m in zip(ema.parameters(), model.parameters(), strict=True):
        e.lerp_(m, 1.0 - d)
    for e, m in zip(ema.buffers(), model.buffers(), strict=True):
        if e.dtype.is_floating_point:
            e.lerp_(m, 1.0 - d)
        else:
            e.copy_(m)


def plot_losses(metrics: list[dict[str, Any]], target: Path) -> None:
    """Plot training and validation loss per epoch (PNG).

    Epochs are whole numbers on the x axis, which spans at least three (a run of one epoch is a
    point, not ticks 0.96-1.04); the distance axis starts at 0.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    ep = [m["epoch"] for m in metrics]
    val = [m for m in metrics if "val_loss" in m]  # the validated epochs (validate_every)
    val_ep = [m["epoch"] for m in val]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(ep, [m["train_loss"] for m in metrics], "o-", label="train")
    ax[0].plot(val_ep, [m["val_loss"] for m in val], "s-", label="validation")
    ax[0].set_xlabel("epoch")
    ax[0].set_ylabel("hybrid loss")
    ax[0].legend()
    ax[0].grid(alpha=0.3)
    ax[1].plot(val_ep, [m["val_dist_cm"] for m in val], "s-", color="C2")
    ax[1].set_xlabel("epoch")
    ax[1].set_ylabel("validation distance error [cm]")
    ax[1].grid(alpha=0.3)
    ax[1].set_ylim(bottom=0)
    last = max(ep, default=1)
    for a in ax:
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
        a.set_xlim(max(0.5, last - max(last, 3) + 0.5), max(last, 3) + 0.5)
    fig.tight_layout()
    with atomic_path(target) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def _read_metrics(path: Path, upto_epoch: int) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if r["epoch"] <= upto_epoch]


def model_spec(data_path: str | Path, pc: GammaPolicyConfig) -> PolicySpec:
    """Return the spec a policy of config `pc` trained on this file serves.

    The file's image size and rate, the policy's horizon, memory and stop, the camera K it
    projects with (policies that draw into the image) and the expert's standoff.
    """
    spec = spec_from_file(data_path, pc.action_horizon)
    expert = dataset_attrs(data_path).get("generator_config", {}).get("expert", {})
    return dataclasses.replace(
        spec, **pc.spec_fields(),
        camera_K=camera_intrinsics(data_path).tolist() if pc.needs_camera else None,
        standoff_m=expert.get("standoff_m"),
    )


def setup_device(device: str, threads: int | None) -> tuple[torch.device, DistInfo]:
    """Set up this rank's device, its process group and torch's CPU threads.

    One GPU per rank under torchrun; the threads are `threads`, else the cores shared out among
    CPU ranks.
    """
    dev = pick_device(device)
    info = init_distributed(dev)
    if dev.type == "cuda" and info.world > 1:
        dev = torch.device("cuda", info.local_rank)
        torch.cuda.set_device(dev)
    if threads:
        torch.set_num_threads(threads)
    elif dev.type == "cpu" and info.world > 1:
        torch.set_num_threads(max(1, (os.cpu_count() or 2) // info.world))
    return dev, info


def check_run_dir(out: Path, resume: bool) -> None:
    """Check the run directory: a new run needs one without checkpoints, --resume one with them."""
    last_ptr = out / "checkpoints" / "last.json"
    if last_ptr.is_file() and not resume:
        raise ckpt.CheckpointError(
            f"{out} already holds checkpoints; pass --resume or another --out"
        )
    if resume and not last_ptr.is_file():
        raise ckpt.CheckpointError(f"--resume: {last_ptr} not found")


def load_splits(
    data_path: str | Path, add_train: list[str | Path], pc: GammaPolicyConfig,
    max_demos: int | None, progress: bool, scenes: Sequence[str | int] | None = None,
) -> tuple[SplitData, SplitData]:
    """Load the training set and the validation split.

    The training set is the train splits of `data_path` and of each `add_train` file; the
    validation split is `data_path`'s. Both at the policy's image size, horizon and scan
    memory, of the demonstrations of `scenes` only (None: all).
    """
    hw, hist = pc.image_hw, (pc.history_length, pc.history_stride)
    train_data = concat_splits([
        read_split(p, "train", pc.action_horizon, hw, max_demos, progress, history=hist,
                   scenes=scenes, done_within_m=pc.stop_within_m, done_label=pc.stop_label,
                   counts=pc.count_input)
        for p in [data_path, *add_train]])
    valid_data = read_split(data_path, "valid", pc.action_horizon, hw, max_demos, progress,
                            history=hist, scenes=scenes, done_within_m=pc.stop_within_m,
                            done_label=pc.stop_label, counts=pc.count_input)
    return train_data, valid_data


@torch.no_grad()
def cache_history_maps(model: Policy, data: SplitData, progress: bool = False,
                       chunk: int = 256) -> None:
    """Draw every sample's scan memory once, as the policy would in each step, into `data`.

    No augmentation but `calib_*` changes the past poses (with it on, augment_batch drops these
    maps and the step draws them), so the two history channels of a sample (three with the
    counts channel) are the same in every epoch: computed here once (float32, [S, 2, h, w];
    bit for bit what the step would draw) instead of in every training and validation step,
    where they were a fifth of the step's time. Does nothing for a policy without scan memory.
    """
    c = model.config
    if not c.history_length:
        return
    h, w = c.image_hw
    maps = torch.empty((len(data), 2 + c.count_input, h, w), dtype=torch.float32)
    for s in tqdm(range(0, len(data), chunk), desc=f"draw {data.split} history",
                  disable=None if progress else True, leave=False, unit="chunk"):
        idx = torch.arange(s, min(len(data), s + chunk))
        rates = data.count_rate[idx] if c.count_input else None
        maps[s:s + len(idx)] = model.history_map(data.history(idx), running_max=True,
                                                 count_rate=rates)
    data.history_maps = maps


def build_model(
    pc: GammaPolicyConfig, train_data: SplitData, data_path: str | Path,
    wire_hw: tuple[int, int], init_from: str | Path | None = None, pretrained: str | None = None,
) -> tuple[Policy, dict[str, np.ndarray]]:
    """Build the policy to train and its normalisation statistics.

    The statistics are fitted on the training set, or come with `init_from`'s weights (they
    were fitted to each other); the file's camera when the policy projects; `pretrained`
    ImageNet weights in every encoder.
    """
    stats = fit_normalization(train_data)
    model = build_policy(pc)
    start = None
    if init_from is not None:
        start, _ = ckpt.load_policy(init_from)
        if dataclasses.asdict(start.config) != dataclasses.asdict(pc):
            raise ckpt.CheckpointError(f"--init-from: {init_from} has another policy config")
        stats = {k: np.asarray(v, np.float32) for k, v in start.normalization().items()}
    model.set_normalization(stats)
    if model.probe is not None:
        model.set_camera(camera_intrinsics(data_path), wire_hw)
    if start is not None:
        model.load_state_dict(start.state_dict())
    if pretrained:
        if pc.image_inputs[0] != "rgb":
            raise ValueError(
                f"--pretrained: ImageNet filters need RGB as the first encoder input; the "
                f"config's image_inputs are {list(pc.image_inputs)}"
            )
        for enc in model.encoders():
            load_torchvision_weights(enc, pretrained)
    return model, stats


class Trainer:
    """One rank's part of a training run.

    Built once (device, data, model, optimiser, schedule, EMA, resumed state), then `run` goes
    epoch by epoch: `train_epoch`, `validate` and, on the main rank, `save_epoch`. `train` is
    the usual way in.
    """

    def __init__(
        self, data_path: str | Path, out_dir: str | Path, cfg: ExperimentConfig, *,
        device: str = "auto", resume: bool = False, pretrained: str | None = None,
        max_demos: int | None = None, progress: bool = True, threads: int | None = None,
        add_train: list[str | Path] | tuple = (), init_from: str | Path | None = None,
        scenes: Sequence[str | int] | None = None,
    ) -> None:
        self.data_path, self.out, self.cfg = data_path, Path(out_dir), cfg
        self.scenes = None if scenes is None else scene_names(scenes)
        self.dev, self.info = setup_device(device, threads)
        self.show = progress and self.info.main
        check_run_dir(self.out, resume)
        # every rank checks a resumed run's dataset (a rank that refused alone would hang
        # the others); a new run's hash is recorded by the main rank only
        self.data_sha256 = file_sha256(data_path) if resume or self.info.main else ""
        self.spec = model_spec(data_path, cfg.policy)
        torch.manual_seed(cfg.train.seed)
        np.random.seed(cfg.train.seed)
        self.train_data, self.valid_data = load_splits(data_path, list(add_train), cfg.policy,
                                                       max_demos, self.show, scenes)
        self.model, stats = build_model(cfg.policy, self.train_data, data_path,
                                        (self.spec.height, self.spec.width), init_from,
                                        pretrained)
        for split in (self.train_data, self.valid_data):
            cache_history_maps(self.model, split, self.show)
        self._build_optimisation()
        self.start_epoch, self.best_val = self._resume() if resume else (1, math.inf)
        self.history = self._start_metrics()
        self.base_state = self._base_state(stats, list(add_train), init_from)

    def _build_optimisation(self) -> None:
        """Set up the model on its device (in DDP across ranks), its EMA, AdamW and the schedule.

        The schedule is a warm-up + cosine over the whole run.
        """
        tc, info = self.cfg.train, self.info
        # channels-last convolution weights: a quarter less time for the encoder's forward and
        # backward on CPU (oneDNN's layout; contiguous input), the same on CUDA; checkpoints
        # store them contiguous
        self.model.to(self.dev, memory_format=torch.channels_last)
        self.net: torch.nn.Module = self.model
        if info.world > 1:
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.dev.index] if self.dev.type == "cuda" else None)
        self.ema: Policy | None = None
        if tc.ema_decay > 0:
            self.ema = copy.deepcopy(self.model).eval()
            self.ema.requires_grad_(False)
        # the multi-tensor update: the for-loop's values bit for bit (tests/test_train.py) in
        # less time on CPU, where PyTorch does not choose it by itself
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=tc.lr,
                                     weight_decay=tc.weight_decay, foreach=True)
        self.per_rank = len(self.train_data) // info.world
        self.steps_per_epoch = max(1, math.ceil(self.per_rank / tc.batch_size))
        total, warm = self.steps_per_epoch * tc.epochs, self.steps_per_epoch * tc.warmup_epochs
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt,
                                                       lambda s: lr_factor(s, total, warm))

    def _resume(self) -> tuple[int, float]:
        """Restore model, EMA, optimiser and schedule from the last checkpoint.

        Returns the first epoch still to run and the best validation figure so far.
        """
        ck = ckpt.resolve(self.out, "last")
        prev = ckpt.read_state(ck)
        # the stored config read as this version reads it (an old run's removed options
        # dropped), not its stored hash, which hashed those options too
        if ckpt.stored_config(prev, ck).sha256() != self.cfg.sha256():
            raise ckpt.CheckpointError(f"--resume: {ck} was trained with another config")
        stored = prev["dataset"].get("sha256")
        if stored and stored != self.data_sha256:
            raise ckpt.CheckpointError(
                f"--resume: {ck} was trained on {prev['dataset'].get('path')} (sha256 "
                f"{stored[:12]}), not on {self.data_path} (sha256 {self.data_sha256[:12]}); "
                "train into another --out")
        if prev["dataset"].get("scenes") != self.scenes:
            raise ckpt.CheckpointError(
                f"--resume: {ck} was trained on scenes {prev['dataset'].get('scenes')}")
        ckpt.load_training_state(ck, self.model, self.opt, self.sched, self.ema)
        return prev["epoch"] + 1, prev["best_val"]

    def _start_metrics(self) -> list[dict[str, Any]]:
        """Return the main rank's metrics rows of the epochs done, cutting metrics.jsonl to them."""
        if not self.info.main:
            return []
        path = self.out / METRICS_FILE
        rows = _read_metrics(path, self.start_epoch - 1)
        self.out.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(json.dumps(r) + "\n" for r in rows))
        return rows

    def _base_state(self, stats: dict[str, np.ndarray], add_train: list[str | Path],
                    init_from: str | Path | None) -> dict[str, Any]:
        """Return what every checkpoint's state.json records of the run besides its epoch."""
        cfg, data_path = self.cfg, self.data_path
        return {
            "config": cfg.to_dict(), "config_sha256": cfg.sha256(), "spec": self.spec.to_dict(),
            "normalization": {k: v.tolist() for k, v in stats.items()},
            "dataset": {"path": str(data_path),
                        "sha256": self.data_sha256,
                        "attrs": {k: v for k, v in dataset_attrs(data_path).items()
                                  if k in ("version", "seed", "total")},
                        "train_demos": len(self.train_data.demos),
                        "train_samples": len(self.train_data),
                        "add_train": [str(p) for p in add_train],
                        "init_from": str(init_from) if init_from else None,
                        "scenes": self.scenes},
            "parameters": count_parameters(self.model), "world_size": self.info.world,
        }

    def _step(self, batch: dict[str, torch.Tensor], step: int) -> dict[str, float]:
        """One optimiser step (gradient clipped, schedule advanced, EMA updated); its logs."""
        tc = self.cfg.train
        batch = {k: v.to(self.dev, non_blocking=True) for k, v in batch.items()}
        loss, logs = self.net(batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), tc.grad_clip)
        self.opt.step()
        self.sched.step()
        if self.ema is not None:
            update_ema(self.ema, self.model, tc.ema_decay, step)
        return logs

    def train_epoch(self, epoch: int) -> dict[str, float]:
        """Run one pass over this rank's share of an order drawn from (seed, epoch).

        Augmented from (seed, epoch, rank); returns the mean loss terms over all ranks.
        """
        tc, info = self.cfg.train, self.info
        self.net.train()
        g = torch.Generator().manual_seed(tc.seed * 1_000_003 + epoch)
        perm = torch.randperm(len(self.train_data), generator=g)[: self.per_rank * info.world]
        mine = perm[info.rank :: info.world]
        aug_g = torch.Generator().manual_seed(tc.seed * 7919 + epoch * 131 + info.rank)
        sums = torch.zeros(5, dtype=torch.float64)
        bar = tqdm(range(self.steps_per_epoch), desc=f"epoch {epoch}/{tc.epochs}",
                   disable=None if self.show else True, leave=False, unit="batch")
        for i in bar:
            idx = mine[i * tc.batch_size : (i + 1) * tc.batch_size]
            batch = augment_batch(self.train_data.batch(idx), tc.augment, aug_g)
            logs = self._step(batch, (epoch - 1) * self.steps_per_epoch + i)
            n = len(idx)
            sums += torch.tensor([logs["loss"] * n, logs["huber"] * n, logs["nll"] * n,
                                  logs["quat_norm"] * n, n], dtype=torch.float64)
            bar.set_postfix(loss=f"{logs['loss']:.4f}")
        sums = _reduce(sums, info, self.dev)
        n = float(sums[4])
        return {"train_loss": float(sums[0]) / n, "train_huber": float(sums[1]) / n,
                "train_nll": float(sums[2]) / n, "train_quat_norm": float(sums[3]) / n}

    def save_epoch(self, epoch: int, row: dict[str, Any], improved: bool) -> None:
        """Record an epoch on the main rank: its checkpoint, its metrics row, the loss plot.

        best.json is moved onto the checkpoint when it improved, and folders no pointer needs are
        pruned.
        """
        sel = self.cfg.train.select_by
        ckpt.save_checkpoint(self.out, epoch, self.model, self.opt, self.sched,
                             {**self.base_state, "best_val": self.best_val, "metrics": row},
                             self.ema)
        if improved:
            ckpt.mark_best(self.out, epoch, sel, row[sel])
        ckpt.prune(self.out)
        self.history.append(row)
        with open(self.out / METRICS_FILE, "a") as f:
            f.write(json.dumps(row) + "\n")
        plot_losses(self.history, self.out / "loss.png")
        if self.show:
            val = (f"val {row['val_loss']:.4f}  val dist {row['val_dist_cm']:.2f} cm"
                   if "val_loss" in row else "not validated (validate_every)")
            tqdm.write(f"epoch {epoch}: train {row['train_loss']:.4f}  {val}  "
                       f"({row['epoch_time_s']:.1f} s)")

    def run_epoch(self, epoch: int, final: bool = False) -> dict[str, Any]:
        """Train, validate and record one epoch; the metrics row.

        Validates the EMA when the run keeps one, on the epochs `TrainConfig.validates` names
        and on a `final` one (where a run stops early: it keeps a best checkpoint); a row
        without validation figures otherwise.
        """
        t0 = time.perf_counter()
        tc = self.cfg.train
        train_logs = self.train_epoch(epoch)
        val: dict[str, float] = {}
        if final or tc.validates(epoch):
            scored = self.ema if self.ema is not None else self.model
            val = validate(scored, self.valid_data, self.dev, self.info, max(64, tc.batch_size))
        row = {"epoch": epoch, **train_logs, **val, "lr": self.sched.get_last_lr()[0],
               "epoch_time_s": time.perf_counter() - t0}
        improved = bool(val) and val[tc.select_by] < self.best_val
        if val:
            self.best_val = min(self.best_val, val[tc.select_by])
        if self.info.main:
            self.save_epoch(epoch, row, improved)
        if self.info.world > 1:
            dist.barrier()
        return row

    def run(self, stop_after_epoch: int | None = None) -> dict[str, Any]:
        """Run the epochs not yet done, up to the config's last (or `stop_after_epoch`).

        Returns the last epoch's row with the best validation figure and the run directory.
        """
        tc = self.cfg.train
        summary: dict[str, Any] = dict(self.history[-1]) if self.history else {}
        if self.start_epoch > tc.epochs and self.show:
            tqdm.write(f"{self.out}: already trained to epoch {tc.epochs}; nothing to do")
        last = min(tc.epochs, stop_after_epoch or tc.epochs)
        for epoch in range(self.start_epoch, last + 1):
            row = self.run_epoch(epoch, final=epoch == last)
            summary = {**row, "best_val": self.best_val, "select_by": tc.select_by}
        if self.info.world > 1:
            dist.destroy_process_group()
        if not self.info.main:
            return {}  # one summary per run: the caller prints the main rank's
        summary["run_dir"] = str(self.out)
        return summary


def train(
    data_path: str | Path,
    out_dir: str | Path,
    cfg: ExperimentConfig,
    device: str = "auto",
    resume: bool = False,
    pretrained: str | None = None,
    max_demos: int | None = None,
    progress: bool = True,
    stop_after_epoch: int | None = None,
    threads: int | None = None,
    add_train: list[str | Path] | tuple = (),
    init_from: str | Path | None = None,
    scenes: Sequence[str | int] | None = None,
) -> dict[str, Any]:
    """Train `cfg` on the file's train split, validate on valid; returns the run summary.

    Writes to out_dir: checkpoints/ (see training.checkpoint), metrics.jsonl (one line per
    epoch), loss.png. With resume=True continues from checkpoints/last.json.
    `stop_after_epoch` ends the run early (after that epoch's checkpoint) without changing the
    schedule, for time-boxed runs continued later with resume=True. `threads` sets torch's
    CPU threads (on a shared machine 1 thread beats 2 contending OpenMP pools).
    `add_train`: more files whose train split joins the training set (DAgger's aggregated
    data); validation stays on `data_path`'s. `init_from`: a checkpoint (run dir or checkpoint
    folder) whose weights and normalisation start the run (fine-tuning); its config must be
    this one's policy config. `scenes`: train and validate only on demonstrations of these
    scenes (names or built-in indices; training.dataset.read_split), recorded in the state.
    """
    trainer = Trainer(data_path, out_dir, cfg, device=device, resume=resume,
                      pretrained=pretrained, max_demos=max_demos, progress=progress,
                      threads=threads, add_train=add_train, init_from=init_from,
                      scenes=scenes)
    return trainer.run(stop_after_epoch)
