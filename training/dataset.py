"""Reads the demonstrations HDF5 (robomimic layout) by split into memory, fits normalisation.

A sample is the observation at t (RGB, depth, target mask, pose in the camera frame) and the
label dp_t^N = p_{t+N} - p_t computed here from obs/pose with contract.pose.n_step_delta for any
N (last pose repeated past the end), and the stop label "done" (less than DONE_WITHIN_M of the
path left). A demonstration added by DAgger (attribute source = "dagger") carries its labels
instead: `actions` (the expert's dp from each visited state, for the file's N) and `dones`,
since its own path is the learner's, not the expert's. With scan memory a batch also holds each
sample's history, gathered from the same demonstration's poses (contract.spec.history_indices).
Images are decoded once, pooled to the network input size and kept as float16 in memory, so an
epoch costs only indexing, not HDF5 decompression.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import re
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
import torch.nn.functional as F

from gammapilot.contract.paths import input_file
from gammapilot.contract.pose import n_step_delta
from gammapilot.contract.spec import (
    DONE_WITHIN_M,
    PolicySpec,
    count_rates,
    history_indices,
    remaining_path_m,
)
from gammapilot.training.configuration_gamma import AugmentConfig
from gammapilot.training.modeling_gamma import NORM_KEYS, pool_factor

SPLITS = ("train", "valid", "test")
POSE_STD_FLOOR = 1e-3  # m or quaternion units: a near-constant pose component is not amplified
ACTION_STD_FLOOR = 1e-5


class DatasetFormatError(ValueError):
    """The HDF5 file does not have the demonstrations layout this reader expects."""


def open_h5(path: str | Path) -> h5py.File:
    """Open the file read-only.

    Raises DatasetFormatError naming it when it is missing or no HDF5 file (h5py's own message
    names neither).
    """
    try:
        input_file(path, "dataset file")
    except ValueError as e:
        raise DatasetFormatError(str(e)) from None
    try:
        return h5py.File(path, "r")
    except OSError as e:
        reason = re.search(r"\(([^()]*)\)\s*$", str(e))
        raise DatasetFormatError(
            f"{path}: not a readable HDF5 file ({reason[1] if reason else e})"
        ) from None


@dataclasses.dataclass
class SplitData:
    """One split in memory.

    image: float16 [S, 5, h, w] raw units (RGB 0..255, depth m, mask 0..1); pose, action:
    float32 [S, 7]; done: float32 [S] in {0, 1}; demo/t: int64 [S] (index into `demos`, time
    step); start: int64 [D], each demonstration's first sample; source: per demonstration
    "expert" or "dagger".
    """

    image: torch.Tensor
    pose: torch.Tensor
    action: torch.Tensor
    demo: torch.Tensor
    t: torch.Tensor
    demos: list[str]
    split: str
    action_horizon: int
    done: torch.Tensor | None = None
    start: torch.Tensor | None = None
    source: list[str] = dataclasses.field(default_factory=list)
    history_length: int = 0  # > 0: batches carry "history" [B, L, 7]
    history_stride: int = 1
    # float32 [S, 2, h, w] (3 with the counts channel): each sample's history drawn as the
    # policy draws it, computed once (training.train.cache_history_maps); batches then carry
    # "history_map" too
    history_maps: torch.Tensor | None = None
    # float32 [S, L]: the probe's count rates at each sample's history ticks [counts/s]
    # (contract.spec.count_rates), for a policy that reads the counts; batches carry
    # "count_rate"
    count_rate: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.pose.shape[0])

    def history(self, idx: torch.Tensor) -> torch.Tensor:
        """[B, L, 7]: the poses of each sample's demonstration at history_indices(t)."""
        ticks = history_indices(self.t[idx].numpy(), self.history_length, self.history_stride)
        rows = self.start[self.demo[idx]].numpy()[:, None] + ticks
        return self.pose[torch.from_numpy(rows)]

    def batch(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        """Return the samples at `idx` as a float32 batch {"image", "pose", "action", "done"}.

        With scan memory, "history" too.
        """
        out = {
            "image": self.image[idx].to(torch.float32),
            "pose": self.pose[idx],
            "action": self.action[idx],
        }
        if self.done is not None:
            out["done"] = self.done[idx]
        if self.history_length:
            out["history"] = self.history(idx)
        if self.history_maps is not None:
            out["history_map"] = self.history_maps[idx]
        if self.count_rate is not None:
            out["count_rate"] = self.count_rate[idx]
        return out


def _natural_key(name: str) -> tuple[str, int]:
    stem, _, num = name.rpartition("_")
    return (stem, int(num)) if num.isdigit() else (name, -1)


def dataset_attrs(path: str | Path) -> dict[str, Any]:
    """Return the root `data` attributes (env_args and generator_config parsed from JSON)."""
    with open_h5(path) as f:
        if "data" not in f:
            raise DatasetFormatError(f"{path}: no 'data' group; not a demonstrations file")
        out: dict[str, Any] = {}
        for k, v in f["data"].attrs.items():
            if isinstance(v, bytes):
                v = v.decode()
            if isinstance(v, np.generic):
                v = v.item()
            if k in ("env_args", "generator_config") and isinstance(v, str):
                with contextlib.suppress(json.JSONDecodeError):
                    v = json.loads(v)
            out[k] = v
        return out


def spec_from_file(path: str | Path, action_horizon: int | None = None) -> PolicySpec:
    """Return the PolicySpec the file was recorded at (image size, control rate); N overridable."""
    a = dataset_attrs(path)
    try:
        return PolicySpec(
            height=int(a["image_height"]),
            width=int(a["image_width"]),
            action_horizon=int(action_horizon or a.get("action_horizon", 10)),
            control_rate_hz=float(a.get("control_rate_hz", 10.0)),
        )
    except KeyError as e:
        raise DatasetFormatError(f"{path}: data attribute {e} missing") from e


def camera_intrinsics(path: str | Path, rtol: float = 1e-6) -> np.ndarray:
    """Return the K [3, 3] every demonstration's camera shares; raise if they differ.

    A policy that draws the probe into the image is tied to one camera, as the service's wire
    format is.
    """
    with open_h5(path) as f:
        if "data" not in f:
            raise DatasetFormatError(f"{path}: no 'data' group; not a demonstrations file")
        K0, first = None, None
        for name in sorted(f["data"].keys(), key=_natural_key):
            if f"data/{name}/camera/K" not in f:
                raise DatasetFormatError(f"{path}: {name}: missing dataset camera/K")
            K = np.asarray(f[f"data/{name}/camera/K"][()], np.float64)
            if K0 is None:
                K0, first = K, name
            elif K.shape != K0.shape or not np.allclose(K, K0, rtol=rtol, atol=0):
                raise DatasetFormatError(
                    f"{path}: {name} has camera K {K.tolist()}, {first} has {K0.tolist()}; "
                    "probe channels need one camera"
                )
    if K0 is None:
        raise DatasetFormatError(f"{path}: no demonstrations")
    return K0


def split_demos(path: str | Path, split: str) -> list[str]:
    """Demonstration names listed in mask/<split>, in natural order (demo_2 before demo_10)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    with open_h5(path) as f:
        if f"mask/{split}" not in f:
            raise DatasetFormatError(f"{path}: no mask/{split} split list")
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in f[f"mask/{split}"][()]]
        missing = [n for n in names if f"data/{n}" not in f]
        if missing:
            raise DatasetFormatError(f"{path}: mask/{split} names {missing[0]}, not in data/")
    return sorted(names, key=_natural_key)


def decode_into(out: torch.Tensor, rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray,
                out_hw: tuple[int, int]) -> None:
    """Write frames as `prepare_image` makes them into `out` [B, 5, h, w] (float16).

    RGB 0..255, depth m, mask 0..1, average-pooled to `out_hw`. Each channel group is pooled
    before it is placed, so the full-size five-channel float32 copy `prepare_image`
    concatenates is never made; the pooling is per channel, so the values are the same bit for
    bit (tests/test_dataset.py).
    """
    k = pool_factor(rgb.shape[1], rgb.shape[2], out_hw)

    def pool(x: torch.Tensor) -> torch.Tensor:
        return F.avg_pool2d(x, kernel_size=k, stride=k) if k > 1 else x

    out[:, 0:3] = pool(torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2)
                       .to(torch.float32))
    out[:, 3:4] = pool(torch.from_numpy(np.asarray(depth, dtype=np.float32)).unsqueeze(1))
    out[:, 4:5] = pool(torch.from_numpy(np.asarray(mask)).to(torch.float32).unsqueeze(1))


def read_split(
    path: str | Path,
    split: str,
    action_horizon: int,
    out_hw: tuple[int, int],
    max_demos: int | None = None,
    progress: bool = False,
    shard: tuple[int, int] = (0, 1),
    history: tuple[int, int] = (0, 1),
    scenes: list[str | int] | None = None,
    done_within_m: float = DONE_WITHIN_M,
    done_label: str = "window",
    counts: bool = False,
) -> SplitData:
    """Load split `split` into memory with labels for horizon N = `action_horizon`.

    `shard=(i, n)` keeps every n-th demonstration from the i-th (used by nothing that needs all
    of a split; DDP ranks share the whole split and shard the sample order instead).
    `history=(L, stride)`: batches carry each sample's L past poses (0: none).
    `done_within_m`: an expert demonstration's stop label is 1 where less than this much of
    its path is left (DAgger's demonstrations carry their own); `done_label` "soft" makes it
    0.5 ** (left / done_within_m) instead (GammaPolicyConfig.stop_label).
    `scenes`: keep only demonstrations of these scenes (names, or built-in indices; see
    `scene_names`).
    `counts`: batches carry each sample's count rates at its history ticks, "count_rate"
    [B, L] [counts/s] (contract.spec.count_rates at the file's control rate), from the
    demonstrations' obs/counts (needs history).
    """
    from tqdm import tqdm

    if counts and not history[0]:
        raise ValueError("counts: the count rates are taken at the history's ticks; they "
                         "need history (L > 0)")
    dt = 1.0 / spec_from_file(path).control_rate_hz if counts else 0.0

    names = split_demos(path, split)[shard[0] :: shard[1]]
    if scenes is not None:
        names = _of_scenes(path, split, names, scenes)
    if max_demos is not None:
        names = names[:max_demos]
    if not names:
        raise DatasetFormatError(f"{path}: split {split!r} is empty")
    poses, actions, demo_idx, ts, dones, sources, rates = [], [], [], [], [], [], []
    with open_h5(path) as f:
        n_total = sum(int(f[f"data/{name}/obs/pose"].shape[0]) for name in names)
        image = torch.empty((n_total, 5, *out_hw), dtype=torch.float16)
        at = 0
        bar = tqdm(names, desc=f"load {split}", disable=None if progress else True,
                   unit="demo", leave=False)  # None: off when stderr is not a terminal
        for i, name in enumerate(bar):
            g = f[f"data/{name}"]
            try:
                pose = np.asarray(g["obs/pose"][()], dtype=np.float64)
                rgb, depth, mask = g["obs/rgb"], g["obs/depth"], g["obs/mask"]
                n_t = pose.shape[0]
                if rgb.shape[0] != n_t or depth.shape[0] != n_t or mask.shape[0] != n_t:
                    raise DatasetFormatError(f"{path}: {name}: obs lengths differ")
                # decode in blocks of frames to bound the float32 peak, straight into the
                # preallocated half-precision image
                for s in range(0, n_t, 256):
                    e = min(n_t, s + 256)
                    decode_into(image[at + s:at + e], rgb[s:e], depth[s:e], mask[s:e], out_hw)
                at += n_t
            except KeyError as e:
                raise DatasetFormatError(f"{path}: {name}: missing dataset {e}") from e
            poses.append(pose.astype(np.float32))
            if counts:
                if "obs/counts" not in g:
                    raise DatasetFormatError(
                        f"{path}: {name}: no obs/counts, and this policy reads the probe's "
                        "counts (make the demonstrations with counts on: generate without "
                        "--no-counts)")
                ticks = g["obs/counts"][()]
                if ticks.shape != (n_t,):
                    raise DatasetFormatError(f"{path}: {name}: obs/counts has shape "
                                             f"{list(ticks.shape)}, expected [{n_t}]")
                rates.append(count_rates(ticks, np.arange(n_t), *history, dt))
            source = g.attrs.get("source", "expert")
            source = source.decode() if isinstance(source, bytes) else str(source)
            sources.append(source)
            if source == "dagger":
                act, done = _stored_labels(path, name, g, action_horizon, n_t,
                                           done_within_m if done_label == "soft" else None)
            else:
                act = n_step_delta(pose, action_horizon)
                left = remaining_path_m(pose[:, :3])
                done = (0.5 ** (left / done_within_m) if done_label == "soft"
                        else left < done_within_m)
            actions.append(act.astype(np.float32))
            dones.append(done.astype(np.float32))
            demo_idx.append(np.full(n_t, i, dtype=np.int64))
            ts.append(np.arange(n_t, dtype=np.int64))
    return SplitData(
        image=image,
        pose=torch.from_numpy(np.concatenate(poses)),
        action=torch.from_numpy(np.concatenate(actions)),
        demo=torch.from_numpy(np.concatenate(demo_idx)),
        t=torch.from_numpy(np.concatenate(ts)),
        demos=names,
        split=split,
        action_horizon=action_horizon,
        done=torch.from_numpy(np.concatenate(dones)),
        start=torch.from_numpy(np.cumsum([0] + [len(p) for p in poses[:-1]]).astype(np.int64)),
        source=sources,
        history_length=int(history[0]),
        history_stride=int(history[1]),
        count_rate=torch.from_numpy(np.concatenate(rates)) if rates else None,
    )


def concat_splits(parts: list[SplitData]) -> SplitData:
    """Join several files' samples of one split into one (DAgger's aggregated training set).

    The demonstration names are prefixed with their part's index when there are several.
    """
    if len(parts) == 1:
        return parts[0]
    first = parts[0]
    offsets = np.cumsum([0] + [len(p.demos) for p in parts[:-1]])
    starts = np.cumsum([0] + [len(p) for p in parts[:-1]])
    return dataclasses.replace(
        first,
        image=torch.cat([p.image for p in parts]),
        pose=torch.cat([p.pose for p in parts]),
        action=torch.cat([p.action for p in parts]),
        demo=torch.cat([p.demo + int(o) for p, o in zip(parts, offsets, strict=True)]),
        t=torch.cat([p.t for p in parts]),
        demos=[f"{i}:{n}" for i, p in enumerate(parts) for n in p.demos],
        done=torch.cat([p.done for p in parts]),
        start=torch.cat([p.start + int(s) for p, s in zip(parts, starts, strict=True)]),
        source=[s for p in parts for s in p.source],
        count_rate=(torch.cat([p.count_rate for p in parts])
                    if first.count_rate is not None else None),
    )


def _stored_labels(path, name: str, g, action_horizon: int, n_t: int,
                   soft_within_m: float | None = None):
    """Return a DAgger demonstration's own labels: the expert's dp and done.

    The dp is for the horizon it was recorded with, which must be the one asked for; both come
    from `actions` and `dones`. With `soft_within_m`, done is the graded label
    0.5 ** (left_m / soft_within_m) where the file records `left_m` (files collected before it
    existed keep their 0/1 labels).
    """
    n_file = int(g["actions"].attrs.get("action_horizon", -1)) if "actions" in g else -1
    if n_file != action_horizon:
        raise DatasetFormatError(
            f"{path}: {name}: DAgger labels are for N = {n_file}, training asks N = "
            f"{action_horizon}; relabel or train with the file's horizon"
        )
    act = np.asarray(g["actions"][()], np.float64)
    done = np.asarray(g["dones"][()], np.float64) if "dones" in g else np.zeros(n_t)
    if act.shape != (n_t, 7) or done.shape != (n_t,):
        raise DatasetFormatError(f"{path}: {name}: actions/dones do not match obs length {n_t}")
    if soft_within_m is not None and "left_m" in g:
        left = np.asarray(g["left_m"][()], np.float64)
        if left.shape != (n_t,) or np.isnan(left).any() or (left < 0).any():
            raise DatasetFormatError(f"{path}: {name}: left_m must be {n_t} distances >= 0")
        return act, 0.5 ** (left / soft_within_m)
    return act, done > 0.5


def fit_normalization(train: SplitData) -> dict[str, np.ndarray]:
    """Per-channel image and per-component pose/action mean and std, from the training split.

    Accumulated in float64 over blocks of samples; std floored (POSE_STD_FLOOR,
    ACTION_STD_FLOOR, 1e-3 for image channels) so constant components stay finite.
    """
    if train.split != "train":
        raise ValueError(f"normalisation must be fitted on the training split, got {train.split!r}")
    s1 = torch.zeros(train.image.shape[1], dtype=torch.float64)
    s2 = torch.zeros_like(s1)
    n = 0
    for s in range(0, len(train), 1024):
        x = train.image[s : s + 1024].to(torch.float64)
        s1 += x.sum(dim=(0, 2, 3))
        s2 += (x * x).sum(dim=(0, 2, 3))
        n += x.shape[0] * x.shape[2] * x.shape[3]
    im_mean = s1 / n
    im_std = torch.sqrt(torch.clamp(s2 / n - im_mean**2, min=0.0)).clamp(min=1e-3)
    pose = train.pose.to(torch.float64)
    act = train.action.to(torch.float64)
    stats = {
        "image_mean": im_mean,
        "image_std": im_std,
        "pose_mean": pose.mean(0),
        "pose_std": pose.std(0, unbiased=False).clamp(min=POSE_STD_FLOOR),
        "action_mean": act.mean(0),
        "action_std": act.std(0, unbiased=False).clamp(min=ACTION_STD_FLOOR),
    }
    return {k: stats[k].numpy().astype(np.float32) for k in NORM_KEYS}


def augment_batch(
    batch: dict[str, torch.Tensor], cfg: AugmentConfig, generator: torch.Generator
) -> dict[str, torch.Tensor]:
    """Apply colour jitter (brightness, contrast), depth noise and crop jitter per sample.

    Training only.
    """
    if not cfg.enabled:
        return batch
    img = batch["image"].clone()
    b = img.shape[0]

    def uniform(x: float) -> torch.Tensor:
        return 1.0 + (torch.rand(b, 1, 1, 1, generator=generator) * 2.0 - 1.0) * x

    rgb = img[:, :3]
    grey = rgb.mean(dim=(1, 2, 3), keepdim=True)
    rgb = ((rgb - grey) * uniform(cfg.contrast) + grey) * uniform(cfg.brightness)
    if cfg.colour_cast > 0:
        cast = 1.0 + (torch.rand(b, 3, 1, 1, generator=generator) * 2.0 - 1.0) * cfg.colour_cast
        rgb = rgb * cast
    if cfg.glare > 0:
        alpha = _glare(b, rgb.shape[-2], rgb.shape[-1], cfg.glare, generator)
        rgb = rgb * (1 - alpha) + 255.0 * alpha
    if cfg.blur_px > 0:
        pick = (torch.rand(b, generator=generator) < cfg.blur_p)[:, None, None, None]
        rgb = torch.where(pick, _gaussian_blur(rgb, cfg.blur_px), rgb)
    img[:, :3] = rgb.clamp(0.0, 255.0)
    depth = img[:, 3:4]
    noise = torch.randn(depth.shape, generator=generator) * cfg.depth_noise_m
    depth = torch.where(depth > 0, (depth + noise).clamp(min=0.0), depth)
    if cfg.depth_holes > 0:
        depth = torch.where(_patches(b, depth.shape[-2], depth.shape[-1], cfg.depth_holes,
                                     generator), torch.zeros_like(depth), depth)
    img[:, 3:4] = depth
    out = {**batch, "image": img}
    if cfg.pose_tilt_deg > 0 or cfg.pose_shift_m > 0:
        out.update(perturb_pose(batch["pose"], batch["action"], cfg, generator))
    if cfg.calib_mm > 0 or cfg.calib_deg > 0:
        out.update(miscalibrate(out["pose"], out["action"], out.get("history"), cfg, generator))
        # the scan memory is drawn again from the moved past poses (the cached maps are the
        # recorded ones'): a fifth more step time while this augmentation is on
        out.pop("history_map", None)
    if cfg.crop_shift > 0 or cfg.crop_scale > 0:
        # per sample: window centre offset (fractions of the half window) and log scale, used
        # by a policy with a probe crop; the probe channels move with the view, so the label
        # stays right
        r = torch.rand(b, 3, generator=generator) * 2.0 - 1.0
        out["crop_jitter"] = r * torch.tensor([cfg.crop_shift, cfg.crop_shift, cfg.crop_scale])
    return out


def _gaussian_blur(x: torch.Tensor, sigma_px: float) -> torch.Tensor:
    """Blur images [B, C, H, W] with a Gaussian of sigma_px [px] (separable, edges replicated)."""
    r = max(1, math.ceil(3 * sigma_px))
    t = torch.arange(-r, r + 1, dtype=x.dtype)
    k = torch.exp(-0.5 * (t / sigma_px) ** 2)
    k = k / k.sum()
    c = x.shape[1]
    y = torch.nn.functional.pad(x, (r, r, 0, 0), mode="replicate")
    y = torch.nn.functional.conv2d(y, k.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
    y = torch.nn.functional.pad(y, (0, 0, r, r), mode="replicate")
    return torch.nn.functional.conv2d(y, k.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)


def _glare(b: int, h: int, w: int, share: float, generator: torch.Generator) -> torch.Tensor:
    """Return alpha maps [B, 1, H, W]: one soft white spot a sample, up to `share` of the image.

    White inside half its radius, fading to nothing at 1.5 radii (half-way at one), its area
    drawn in [0, share] (sim_harness.perturber draws its spots alike).
    """
    area = torch.rand(b, generator=generator) * share * h * w
    radius = torch.sqrt(area / math.pi).clamp(min=0.5)
    cu = (0.15 + 0.7 * torch.rand(b, generator=generator)) * w
    cv = (0.15 + 0.7 * torch.rand(b, generator=generator)) * h
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32),
                          torch.arange(w, dtype=torch.float32), indexing="ij")
    d = torch.hypot(u[None] - cu[:, None, None], v[None] - cv[:, None, None]) / radius[:, None,
                                                                                      None]
    return (1.5 - d).clamp(0.0, 1.0)[:, None]


def _patches(b: int, h: int, w: int, share: float, generator: torch.Generator) -> torch.Tensor:
    """Return masks [B, 1, H, W] of smooth blobs, each sample's covering up to `share` of it.

    A coarse random field (an eighth of the image's side) upsampled and cut at its quantile.
    """
    coarse = torch.randn(b, 1, max(2, h // 8), max(2, w // 8), generator=generator)
    field = torch.nn.functional.interpolate(coarse, size=(h, w), mode="bilinear",
                                            align_corners=False)
    target = torch.rand(b, generator=generator) * share
    # quantile with one q per sample gives [q, sample]: each sample's own is the diagonal
    cut = torch.diagonal(torch.quantile(field.flatten(1), 1.0 - target, dim=1))
    return field > cut[:, None, None, None]


def perturb_pose(pose: torch.Tensor, action: torch.Tensor, cfg: AugmentConfig,
                 generator: torch.Generator) -> dict[str, torch.Tensor]:
    """Apply AugmentConfig's pose noise: return {"pose", "action"}.

    A share pose_noise_p of the samples is turned about the tip (random axis, angle uniform up
    to pose_tilt_deg) and shifted (up to pose_shift_m per axis), each label the delta from its
    new pose to the same target pose (pose + action: the N-step delta is a difference of
    components, contract.pose).
    """
    b = pose.shape[0]
    pick, turn = _random_turns(b, cfg.pose_noise_p, cfg.pose_tilt_deg, generator, pose.dtype)
    q = _quat_mul(turn, pose[:, 3:])  # turned in the camera frame, about the tip
    q = torch.where(((q * pose[:, 3:]).sum(1, keepdim=True) < 0), -q, q)  # the pose's sign
    shift = (torch.rand(b, 3, generator=generator, dtype=pose.dtype) * 2 - 1) * (
        cfg.pose_shift_m * pick[:, None])
    new = torch.cat([pose[:, :3] + shift, q], dim=1)
    return {"pose": new, "action": pose + action - new}


def miscalibrate(pose: torch.Tensor, action: torch.Tensor, history: torch.Tensor | None,
                 cfg: AugmentConfig, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """Apply AugmentConfig's camera pose error: return {"pose", "action"} (and "history").

    For a share calib_p of the samples, every pose is told in a camera frame that is off by a
    rigid motion (a turn of up to calib_deg about the camera's origin, then a shift of up to
    calib_mm, random directions): p' = (R p + t, q_err q). The label moves with the target,
    so it stays the delta to the same point of the tissue: dp' = (R dp_xyz, q_err dq) (the
    quaternion product is linear in each factor). The image is not moved: it is the truth.
    """
    b = pose.shape[0]
    pick, q_err = _random_turns(b, cfg.calib_p, cfg.calib_deg, generator, pose.dtype)
    way = _unit_vectors(b, generator, pose.dtype)  # drawn before the length, as always
    shift = way * (torch.rand(b, 1, generator=generator, dtype=pose.dtype)
                   * cfg.calib_mm / 1000.0 * pick[:, None])
    rot = _quat_matrix(q_err)  # [B, 3, 3]

    def moved(p: torch.Tensor) -> torch.Tensor:  # [B, ..., 7], the same error per sample
        lead = p.shape[1:-1]
        flat = p.reshape(b, -1, 7)
        xyz = torch.einsum("bij,bnj->bni", rot, flat[..., :3]) + shift[:, None]
        q = _quat_mul(q_err[:, None].expand(-1, flat.shape[1], -1).reshape(-1, 4),
                      flat[..., 3:].reshape(-1, 4)).reshape(b, -1, 4)
        return torch.cat([xyz, q], dim=-1).reshape(b, *lead, 7)

    out = {"pose": moved(pose[:, None])[:, 0],
           "action": torch.cat([torch.einsum("bij,bj->bi", rot, action[:, :3]),
                                _quat_mul(q_err, action[:, 3:])], dim=1)}
    if history is not None:
        out["history"] = moved(history)
    return out


def _unit_vectors(b: int, generator: torch.Generator, dtype: torch.dtype) -> torch.Tensor:
    """Return b directions [B, 3], uniform on the sphere."""
    v = torch.randn(b, 3, generator=generator, dtype=dtype)
    return v / v.norm(dim=1, keepdim=True).clamp(min=1e-9)


def _random_turns(b: int, share: float, max_deg: float, generator: torch.Generator,
                  dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Return (pick [B] 0/1, turns [B, 4] as quaternions).

    A share of the samples is picked; each picked one is turned about a random axis by an
    angle uniform up to max_deg, the others not at all.
    """
    pick = (torch.rand(b, generator=generator) < share).to(dtype)
    axis = _unit_vectors(b, generator, dtype)
    half = torch.rand(b, generator=generator, dtype=dtype) * pick * (math.radians(max_deg) / 2)
    return pick, torch.cat([torch.cos(half)[:, None], torch.sin(half)[:, None] * axis], dim=1)


def _quat_matrix(q: torch.Tensor) -> torch.Tensor:
    """Return the rotation matrices [B, 3, 3] of unit quaternions [B, 4] (w, x, y, z)."""
    w, x, y, z = q.unbind(1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], dim=1).reshape(-1, 3, 3)


def _quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Return the Hamilton product of quaternions [B, 4] (w, x, y, z).

    contract.pose.quat_multiply's twin for torch batches.
    """
    aw, ax, ay, az = a.unbind(1)
    bw, bx, by, bz = b.unbind(1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], dim=1)


def read_wire_samples(
    path: str | Path, split: str = "test", count: int = 8, seed: int = 0,
    history: tuple[int, int] = (0, 1), counts: bool = False,
) -> dict[str, np.ndarray]:
    """Read `count` observations of a split exactly as the wire carries them, with labels.

    Batched rgb uint8, depth float32 m, mask uint8, pose float32, and with history=(L, stride)
    > 0 the history float32 [B, L, 7] (with `counts` the count_rate float32 [B, L] too,
    contract.spec.count_rates); plus their labels `action` for N from the file.
    """
    rng = np.random.default_rng(seed)
    names = split_demos(path, split)
    n_file = int(dataset_attrs(path).get("action_horizon", 10))
    keys = (("rgb", "depth", "mask", "pose", "action") + (("history",) if history[0] else ())
            + (("count_rate",) if counts else ()))
    dt = 1.0 / spec_from_file(path).control_rate_hz if counts else 0.0
    out: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    with open_h5(path) as f:
        for _ in range(count):
            g = f[f"data/{names[int(rng.integers(len(names)))]}"]
            pose = np.asarray(g["obs/pose"][()], dtype=np.float64)
            t = int(rng.integers(pose.shape[0]))
            out["rgb"].append(np.asarray(g["obs/rgb"][t], dtype=np.uint8))
            out["depth"].append(np.asarray(g["obs/depth"][t], dtype=np.float32))
            out["mask"].append(np.asarray(g["obs/mask"][t], dtype=np.uint8))
            out["pose"].append(pose[t].astype(np.float32))
            if history[0]:
                out["history"].append(pose[history_indices(t, *history)].astype(np.float32))
            if counts:
                out["count_rate"].append(count_rates(g["obs/counts"][()], t, *history, dt))
            out["action"].append(n_step_delta(pose, n_file)[t].astype(np.float32))
    return {k: np.stack(v) for k, v in out.items()}


def scene_names(scenes: list[str | int]) -> list[str]:
    """Return scene names as demonstrations carry them (attribute `scene`).

    A built-in index i (int or digits) is "tissue_<i>", a name stays itself.
    """
    out = []
    for s in scenes:
        text = str(s).strip()
        out.append(f"tissue_{int(text)}" if text.isdigit() else text)
    return out


def demo_scenes(path: str | Path) -> dict[str, str]:
    """Each demonstration's scene name (data/<demo> attribute `scene`; "" when absent)."""
    with open_h5(path) as f:
        return {name: _text(g.attrs.get("scene", "")) for name, g in f["data"].items()}


def select_scenes(paths: list[str | Path], scenes: list[str | int] | None = None,
                  exclude: list[str | int] | None = None) -> list[str] | None:
    """Return the scene names to train on, or None when neither list is given.

    `scenes` (default: every scene in the files) less `exclude`. Refuses a scene none of the
    files holds.
    """
    if scenes is None and not exclude:
        return None
    held = sorted({s for p in paths for s in demo_scenes(p).values()}, key=_natural_key)
    wanted = scene_names(scenes) if scenes is not None else held
    dropped = scene_names(exclude or [])
    unknown = [s for s in wanted + dropped if s not in held]
    if unknown:
        raise ValueError(f"scene {unknown[0]!r} is not in {', '.join(map(str, paths))} "
                         f"(it has {', '.join(held)})")
    kept = [s for s in wanted if s not in dropped]
    if not kept:
        raise ValueError(f"no scene left to train on ({', '.join(wanted) or 'none given'}, "
                         f"less {', '.join(dropped) or 'nothing'})")
    return kept


def _of_scenes(path: str | Path, split: str, names: list[str],
               scenes: list[str | int]) -> list[str]:
    wanted = set(scene_names(scenes))
    of = demo_scenes(path)
    kept = [n for n in names if of.get(n) in wanted]
    if not kept:
        raise DatasetFormatError(
            f"{path}: split {split!r} has no demonstrations of scenes {sorted(wanted)} (its "
            f"scenes: {sorted({of.get(n, '') for n in names})})")
    return kept


def _text(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)
