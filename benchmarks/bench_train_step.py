"""Where a training step of a scan-memory recipe goes, and what the training loop's choices save.

One thread, one batch of the recipe's size from a dataset's train split (default: a synthetic
file at the camera's 128 x 128; `--data` a generated one), the model built as `gammapilot
train` builds it. Rows, each timed in every round, rounds interleaved:

- the step with the history channels drawn in the step and contiguous weights;
- the same with the history drawn once beforehand (`training.train.cache_history_maps`);
- that with channels-last convolution weights: what `gammapilot train` runs;
- the parts: the history map over one [B, h, w, L] product (the graph's), by a running max
  over every entry (the same work as a history without a repeated start: the previous cache)
  and by the running max that draws a repeated start once (the cache's), AdamW's update
  as PyTorch's for-loop (its CPU default) and multi-tensor (`foreach`, train's), the
  coverage map's look-point distances as a broadcast sum plus a matmul
  against one augmented matmul (`ProbeChannels.unscanned`), and the encoder's forward and
  backward in both layouts, and the coverage map over the whole batch against a few samples
  at a time (`unscanned(chunked=True)`, what training and validation run).

Prints ms per batch (median over rounds) and the checks that the variants agree.

    .venv/bin/python benchmarks/bench_train_step.py [--config configs/scan-stop3.toml]
        [--data runs/scan/demos.h5] [--rounds 5]
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch
from _synthetic import synthetic_file

from gammapilot.training.config_file import load_config
from gammapilot.training.dataset import augment_batch, read_split
from gammapilot.training.modeling_gamma import leading_run
from gammapilot.training.train import build_model, cache_history_maps, model_spec


def _step_s(model, opt, batch) -> float:
    t0 = time.perf_counter()
    loss, _ = model(batch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return time.perf_counter() - t0


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _distances_sum_matmul(pts: torch.Tensor, look: torch.Tensor) -> torch.Tensor:
    """min over look points of |p - l|^2 as |p|^2 + |l|^2 - 2 p.l, then a matmul (the previous
    formula of `ProbeChannels.unscanned`, kept here as the reference row)."""
    d2 = ((pts**2).sum(-1)[:, :, None] + (look**2).sum(-1)[:, None, :]
          - 2 * pts @ look.transpose(1, 2))
    return d2.amin(dim=-1)


def _distances_augmented(pts: torch.Tensor, look: torch.Tensor) -> torch.Tensor:
    """The same minimum through one matmul of [p, 1] with [-2 l, |l|^2] (the current formula)."""
    rhs = torch.cat([-2 * look, (look**2).sum(-1, keepdim=True)], dim=-1)
    part = torch.cat([pts, torch.ones_like(pts[:, :, :1])], dim=-1) @ rhs.transpose(1, 2)
    return (pts**2).sum(-1) + part.amin(dim=-1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/scan-stop3.toml",
                    help="a recipe file or preset with scan memory (default: the shipped "
                    "policy's first member)")
    ap.add_argument("--data", default=None,
                    help="a demonstrations file (default: a synthetic 24-demonstration file)")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds (default 5)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(args.config)
    pc = cfg.policy
    if not pc.history_length:
        raise SystemExit(f"bench_train_step: {args.config} has no scan memory")
    data_path = args.data or synthetic_file(24, 60, 128)
    data = read_split(data_path, "train", pc.action_horizon, pc.image_hw, max_demos=12,
                      history=(pc.history_length, pc.history_stride),
                      done_within_m=pc.stop_within_m, done_label=pc.stop_label)
    spec = model_spec(data_path, pc)
    torch.manual_seed(0)
    model, _ = build_model(pc, data, data_path, (spec.height, spec.width))
    model.train()
    cache_history_maps(model, data)
    g = torch.Generator().manual_seed(0)
    idx = torch.randperm(len(data), generator=g)[: cfg.train.batch_size]
    cached = augment_batch(data.batch(idx), cfg.train.augment, g)
    drawn = {k: v for k, v in cached.items() if k != "history_map"}
    contiguous = model
    channels_last = copy.deepcopy(model).to(memory_format=torch.channels_last)
    opts = {id(m): torch.optim.AdamW(m.parameters(), lr=1e-6, foreach=True)
            for m in (contiguous, channels_last)}
    # the update alone, on the gradients of one step: for-loop against multi-tensor
    _step_s(channels_last, opts[id(channels_last)], cached)
    updates = {fe: torch.optim.AdamW(copy.deepcopy(channels_last).parameters(), lr=1e-6,
                                     foreach=fe) for fe in (False, True)}
    for o in updates.values():
        for q, src in zip(o.param_groups[0]["params"], channels_last.parameters(), strict=True):
            q.grad = src.grad.clone()
    probe, hist = model.probe, cached["history"]
    x, _ = model.prepare_batch(cached)
    depth = cached["image"][:, 3]
    h, w = depth.shape[1:]
    pts = probe.pixel_points(depth)
    n = hist.shape[1] + 1
    _, look = probe.points(torch.cat([hist, cached["pose"][:, None]], 1).reshape(-1, 7))
    look = look.view(len(idx), n, 3)
    # the same poses with no two leading entries alike: every entry drawn, as before the
    # cache skipped a repeated start
    distinct = hist + 1e-7 * torch.arange(hist.shape[1])[None, :, None]
    repeats = leading_run(hist).float().mean().item()

    cover = (depth, cached["image"][:, 4], cached["pose"], hist, pc.coverage_radius_m)

    def encoder(m, inp):
        m.encoder(inp).sum().backward()

    rows = {
        "step: history drawn in the step, contiguous weights":
            lambda: _step_s(contiguous, opts[id(contiguous)], drawn),
        "step: history drawn once, contiguous weights":
            lambda: _step_s(contiguous, opts[id(contiguous)], cached),
        "step: history drawn once, channels-last weights (train's)":
            lambda: _step_s(channels_last, opts[id(channels_last)], cached),
        "history map: one [B,h,w,L] product (the graph's)":
            lambda: _timed(lambda: probe.history_map(hist, pc.history_sigma_m)),
        "history map: running max over every entry (previous cache)":
            lambda: _timed(lambda: probe.history_map(distinct, pc.history_sigma_m, True)),
        "history map: running max, a repeated start once (the cache's)":
            lambda: _timed(lambda: probe.history_map(hist, pc.history_sigma_m, True)),
        "AdamW update: for-loop (PyTorch's CPU default)":
            lambda: _timed(updates[False].step),
        "AdamW update: multi-tensor (train's)":
            lambda: _timed(updates[True].step),
        "coverage distances: broadcast sum + matmul":
            lambda: _timed(lambda: _distances_sum_matmul(pts, look)),
        "coverage distances: one augmented matmul":
            lambda: _timed(lambda: _distances_augmented(pts, look)),
        "coverage map: the whole batch at once (the graph's)":
            lambda: _timed(lambda: probe.unscanned(*cover)),
        "coverage map: 4 samples at a time (train's)":
            lambda: _timed(lambda: probe.unscanned(*cover, chunked=True)),
        "encoder forward + backward, contiguous weights":
            lambda: _timed(lambda: encoder(contiguous, x)),
        "encoder forward + backward, channels-last weights":
            lambda: _timed(lambda: encoder(channels_last, x)),
    }
    times: dict[str, list[float]] = {k: [] for k in rows}
    with torch.no_grad():
        same_maps = torch.equal(probe.history_map(hist, pc.history_sigma_m),
                                probe.history_map(hist, pc.history_sigma_m, True))
        dist_diff = float((_distances_sum_matmul(pts, look)
                           - _distances_augmented(pts, look)).abs().max())
        same_cover = all(torch.equal(a, b) for a, b in zip(
            probe.unscanned(*cover), probe.unscanned(*cover, chunked=True), strict=True))
    for fn in rows.values():  # warm-up: allocators, oneDNN's kernels
        fn()
    for _ in range(args.rounds):
        for name, fn in rows.items():
            times[name].append(fn())
    print(f"config {args.config}, data {data_path}, batch {len(idx)}, images {h}x{w}, "
          f"{hist.shape[1]} past poses, 1 thread, {args.rounds} interleaved rounds")
    print(f"a batch's histories start with {repeats:.1f} of {hist.shape[1]} entries alike")
    print(f"{'what':62s} {'ms/batch':>9s}")
    for name, t in times.items():
        print(f"{name:62s} {1000 * statistics.median(t):9.1f}")
    print(f"history maps equal bit for bit: {same_maps}; coverage distances max difference "
          f"{dist_diff:.2e} m^2; coverage maps chunked equal bit for bit: {same_cover}")


if __name__ == "__main__":
    main()
