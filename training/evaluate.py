"""Open-loop evaluation on the test split: the paper's table, trivial baselines, a trajectory plot.

Metrics as the paper (Deng et al. 2023, Table I): RMSE of dp(x), dp(y), dp(z) [cm]; distance
error |dp_pred(xyz) - dp_true(xyz)| mean +/- sd [cm]; direct angle error
2 acos(|<normalise(q_t + dq_pred), normalise(q_t + dq_true)>|) mean +/- sd [deg]
(contract.pose.angle_error). Baselines on the same samples: zero delta, training-mean delta.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gammapilot.common.atomic import atomic_path, atomic_write_text
from gammapilot.contract.pose import angle_error, distance_error
from gammapilot.training.checkpoint import load_policy
from gammapilot.training.dataset import SplitData, read_split
from gammapilot.training.modeling_gamma import Policy

# The paper's reported figures (cm, deg), for the side-by-side table.
PAPER = {"rmse_x_cm": 1.25, "rmse_y_cm": 1.29, "rmse_z_cm": 1.24, "dist_mean_cm": 1.69,
         "dist_sd_cm": 1.38, "angle_mean_deg": 14.3, "angle_sd_deg": 9.8}


@torch.no_grad()
def predict_split(
    model: Policy, data: SplitData, device: torch.device | str = "cpu", batch_size: int = 256
) -> tuple[np.ndarray, np.ndarray]:
    """Predict every sample of a split, in order.

    Returns the delta and std [S, 7] (float64) and the done probability [S] (None without a
    stop head).
    """
    model.eval().to(device)
    deltas, stds, dones = [], [], []
    for s in range(0, len(data), batch_size):
        idx = torch.arange(s, min(len(data), s + batch_size))
        b = data.batch(idx)
        hist = b["history"].to(device) if "history" in b else None
        rates = b["count_rate"].to(device) if "count_rate" in b else None
        d, sd, done = model.predict_all(b["image"].to(device), b["pose"].to(device), hist, rates)
        deltas.append(d.double().cpu().numpy())
        stds.append(sd.double().cpu().numpy())
        if done is not None:
            dones.append(done.double().cpu().numpy())
    return (np.concatenate(deltas), np.concatenate(stds),
            np.concatenate(dones) if dones else None)


def open_loop_metrics(pose: np.ndarray, pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """Return the paper's figures for predictions `pred` vs labels `true` [S, 7] at poses `pose`."""
    pose, pred, true = (np.asarray(a, dtype=np.float64) for a in (pose, pred, true))
    rmse = np.sqrt(np.mean((pred[:, :3] - true[:, :3]) ** 2, axis=0)) * 100.0
    dist = distance_error(pred, true) * 100.0
    ang = np.degrees(angle_error(pose, pred, true))
    return {"rmse_x_cm": float(rmse[0]), "rmse_y_cm": float(rmse[1]), "rmse_z_cm": float(rmse[2]),
            "dist_mean_cm": float(dist.mean()), "dist_sd_cm": float(dist.std()),
            "angle_mean_deg": float(ang.mean()), "angle_sd_deg": float(ang.std())}


def evaluate_model(
    model: Policy, data: SplitData, device: torch.device | str = "cpu"
) -> dict[str, Any]:
    """Model, zero and training-mean baselines on one split, plus label statistics."""
    pred, std, done = predict_split(model, data, device)
    pose, true = data.pose.double().numpy(), data.action.double().numpy()
    mean_delta = model.action_mean.double().cpu().numpy()
    res = {
        "model": open_loop_metrics(pose, pred, true),
        "zero": open_loop_metrics(pose, np.zeros_like(true), true),
        "train_mean": open_loop_metrics(pose, np.broadcast_to(mean_delta, true.shape), true),
        "label_mean_abs_dp_cm": float(np.linalg.norm(true[:, :3], axis=1).mean() * 100.0),
        "predicted_std_mean_cm": float(std[:, :3].mean() * 100.0),
        "samples": len(data), "demos": len(data.demos), "split": data.split,
        "action_horizon": data.action_horizon,
    }
    if done is not None:
        res["stop"] = stop_metrics(done, data)
    zero_cm = max(1e-12, res["zero"]["dist_mean_cm"])
    res["dist_ratio_to_zero"] = res["model"]["dist_mean_cm"] / zero_cm
    res["_pred"] = pred  # for the plot; removed before writing
    return res


def stop_metrics(done: np.ndarray, data: SplitData, threshold: float = 0.5) -> dict[str, float]:
    """Score the learned stop against its labels.

    Accuracy, precision and recall of done > threshold per sample, and per demonstration how
    many ticks before (-) or after (+) its labelled end the prediction first says done (a
    premature stop ends a scan early).
    """
    said, true = done > threshold, data.done.numpy() > 0.5
    tp = float(np.sum(said & true))
    first = []
    for i in range(len(data.demos)):
        sel = data.demo.numpy() == i
        d_said, d_true = np.flatnonzero(said[sel]), np.flatnonzero(true[sel])
        end = d_true[0] if len(d_true) else int(sel.sum())
        first.append((d_said[0] if len(d_said) else int(sel.sum())) - end)
    first = np.asarray(first, np.float64)
    return {"accuracy": float(np.mean(said == true)),
            "precision": tp / max(1.0, float(said.sum())),
            "recall": tp / max(1.0, float(true.sum())),
            "premature_share": float(np.mean(first < -3)),
            "first_done_offset_ticks_median": float(np.median(first))}


ROWS = (
    ("RMSE dp(x) [cm]", "rmse_x_cm", None),
    ("RMSE dp(y) [cm]", "rmse_y_cm", None),
    ("RMSE dp(z) [cm]", "rmse_z_cm", None),
    ("distance error [cm]", "dist_mean_cm", "dist_sd_cm"),
    ("angle error [deg]", "angle_mean_deg", "angle_sd_deg"),
)


def markdown_report(res: dict[str, Any], title: str) -> str:
    """Format an evaluation's results as the Markdown report, under the heading `title`."""
    def cell(m: dict[str, float], k: str, sd: str | None) -> str:
        return f"{m[k]:.2f} ± {m[sd]:.2f}" if sd else f"{m[k]:.2f}"

    ratio = res["dist_ratio_to_zero"]
    verdict = "better than" if ratio < 1 else "no better than"
    lines = [f"# {title}", "",
             f"**Mean distance error relative to the zero-action baseline: {100 * ratio:.1f} %** "
             f"({verdict} standing still; below 100 % is learning).", "",
             f"Open-loop evaluation on the `{res['split']}` split: {res['samples']} samples from "
             f"{res['demos']} demonstrations, N = {res['action_horizon']}. "
             f"Mean |dp| of the labels: {res['label_mean_abs_dp_cm']:.2f} cm.", "",
             "| metric | this model | zero action | training-mean delta | paper |",
             "|---|---|---|---|---|"]
    for name, k, sd in ROWS:
        lines.append(f"| {name} | {cell(res['model'], k, sd)} | {cell(res['zero'], k, sd)} | "
                     f"{cell(res['train_mean'], k, sd)} | {cell(PAPER, k, sd)} |")
    lines += ["", "The paper's column is on another scale: its errors are against its own "
              "demonstrations' labels (another speed and horizon, so another size of dp, and no "
              "zero-action figure), so only the ratio to zero action compares across the two.",
              ""]
    return "\n".join(lines)


def plot_trajectories(data: SplitData, pred: np.ndarray, target: Path, n_demos: int = 4) -> None:
    """Plot per demo the ground-truth path and the predicted next positions (paper Fig. 2, right).

    The path is in camera x-y [cm]; current positions and the predicted next positions
    p_t + dp_pred are joined to them.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    demo = data.demo.numpy()
    picks = np.unique(demo)[:n_demos]
    fig, axes = plt.subplots(1, len(picks), figsize=(4.2 * len(picks), 4.2), squeeze=False)
    pose = data.pose.double().numpy()
    true = data.action.double().numpy()
    for ax, d in zip(axes[0], picks, strict=True):
        sel = np.flatnonzero(demo == d)
        p = pose[sel, :3] * 100
        nxt = p + pred[sel, :3] * 100
        tgt = p + true[sel, :3] * 100
        ax.plot(p[:, 0], p[:, 1], "-", color="0.3", lw=2, label="ground-truth path")
        for a, b in zip(p, nxt, strict=True):
            ax.plot([a[0], b[0]], [a[1], b[1]], "-", color="C1", lw=0.6, alpha=0.6)
        ax.plot(tgt[:, 0], tgt[:, 1], ".", color="C2", ms=4, label="true p(t+N)")
        ax.plot(nxt[:, 0], nxt[:, 1], "x", color="C1", ms=4, label="predicted p(t+N)")
        ax.set_title(data.demos[d])
        ax.set_xlabel("x camera [cm]")
        ax.set_ylabel("y camera [cm]")
        ax.invert_yaxis()  # OpenCV camera: y points down
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(target) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def evaluate(
    checkpoint: str | Path,
    data_path: str | Path,
    out_dir: str | Path,
    split: str = "test",
    device: str = "cpu",
    max_demos: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate a checkpoint on a split; writes eval.json, eval.md and trajectories.png."""
    from gammapilot.training.train import pick_device

    model, state = load_policy(checkpoint)
    cfg = model.config
    data = read_split(data_path, split, cfg.action_horizon, cfg.image_hw,
                      max_demos, progress, history=(cfg.history_length, cfg.history_stride),
                      counts=cfg.count_input)
    res = evaluate_model(model, data, pick_device(device))
    pred = res.pop("_pred")
    res["paper"] = PAPER
    res["checkpoint"] = state["checkpoint_dir"]
    res["config_name"] = state["config"]["name"]
    res["dataset"] = str(data_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "eval.json", json.dumps(res, indent=1, sort_keys=True))
    atomic_write_text(out / "eval.md", markdown_report(
        res, f"gammapilot open-loop evaluation ({res['config_name']} config)"))
    plot_trajectories(data, pred, out / "trajectories.png")
    return res
