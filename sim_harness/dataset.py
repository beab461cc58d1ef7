"""The demonstration dataset: robomimic's HDF5 layout, written one demonstration at a time.

Layout (plain h5py can read it):
  data                 attrs total, env_args, generator_config (JSON), seed, version,
                       action_horizon, control_rate_hz, image_height, image_width
  data/demo_<i>        attrs num_samples, scene, split, index, demo_config (JSON)
    obs/rgb uint8 [T,H,W,3], obs/depth float32 [T,H,W] m, obs/mask uint8 [T,H,W],
    obs/pose float32 [T,7] (tip in the camera frame, sign-continuous, first qw >= 0),
    obs/pose_world float64 [T,7], obs/joints float64 [T,7], obs/time float64 [T] s
    actions float32 [T,7]: n_step_delta(obs/pose, N), attr action_horizon
    camera/K float64 [3,3], camera/T_world_cam float64 [4,4]
    target_polygon float64 [P,2] (world x-y, m), target_polygon_world float64 [P,3],
    planned_path_world float64 [M,7]
    obs/counts int64 [T] (the gamma probe's counts per tick; absent when counts are off)
    obs/posterior_p float64 [T], obs/posterior_mean_world float64 [T,3] m,
      obs/posterior_spread_m float64 [T] (generate --posterior: client/posterior.py's node
      posterior after each tick's counts: p of a node, its mean given one, its x-y spread)
    sources/position_world, surface_world, normal_world float64 [S,3], depth_m, activity_mbq
      float64 [S], kind bytes [S] ("node" | "injection"); attrs background_mbq_per_m3,
      background_cps (the radiotracer of sim_harness/radiotracer.py)
  mask/train|valid|test  byte strings b"demo_<i>"

Every file this module writes (one demonstration, a shard, the merged set) has that layout, so
one merge joins any of them. Files are written elsewhere and renamed when complete.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gammapilot.common.atomic import atomic_path
from gammapilot.contract.pose import align_sign, make_continuous, n_step_delta

DATASET_VERSION = "1"
# Demo.posterior's arrays and their datasets under obs/
POSTERIOR_DATASETS = {"p_present": "posterior_p", "mean_world_m": "posterior_mean_world",
                      "spread_xy_m": "posterior_spread_m"}
SPLITS = ("train", "valid", "test")
PAPER_SPLIT = (120, 40, 90)  # the paper's demonstrations per split, out of 250
_IMG = {"compression": "gzip", "compression_opts": 4}


@dataclasses.dataclass
class Demo:
    """One recorded demonstration (arrays over T ticks) and what produced it."""

    index: int
    scene: str
    rgb: np.ndarray  # uint8 [T,H,W,3]
    depth: np.ndarray  # float32 [T,H,W] m
    mask: np.ndarray  # uint8 [T,H,W]
    pose_cam: np.ndarray  # [T,7] tip pose in the camera frame
    pose_world: np.ndarray  # [T,7]
    joints: np.ndarray  # [T,7] rad
    time_s: np.ndarray  # [T]
    K: np.ndarray  # [3,3]
    T_world_cam: np.ndarray  # [4,4]
    target_polygon: np.ndarray  # [P,2] world x-y (the tissue's parameterisation), m
    target_polygon_world: np.ndarray  # [P,3]
    planned_path_world: np.ndarray  # [M,7]
    demo_config: dict[str, Any] = dataclasses.field(default_factory=dict)
    counts: np.ndarray | None = None  # int64 [T] the probe's counts per tick
    sources: Any = None  # sim_harness.radiotracer.Sources
    # client.posterior.NodePosterior.track's arrays: p_present [T], mean_world_m [T,3],
    # spread_xy_m [T] (None: not recorded)
    posterior: dict[str, np.ndarray] | None = None

    @property
    def name(self) -> str:
        """The demonstration's group name, demo_<index>."""
        return f"demo_{self.index}"

    @property
    def num_samples(self) -> int:
        """The number of recorded ticks T."""
        return len(self.time_s)


def split_of(index: int, total: int, seed: int, proportions: Sequence[int] = PAPER_SPLIT) -> str:
    """Return the split of demonstration `index` out of `total`.

    A seeded permutation cut in the paper's proportions, so it depends only on (seed, total,
    index), never on workers or shards.
    """
    if not 0 <= index < total:
        raise ValueError(f"index: {index} is outside 0..{total - 1}")
    order = np.random.default_rng([seed, 7919]).permutation(total)
    rank = int(np.flatnonzero(order == index)[0])
    p = np.asarray(proportions, float) / np.sum(proportions)
    n_train = round(total * p[0])
    n_valid = round(total * p[1])
    if total >= 3:  # every split gets at least one demonstration
        n_train = min(max(n_train, 1), total - 2)
        n_valid = min(max(n_valid, 1), total - n_train - 1)
    if rank < n_train:
        return "train"
    return "valid" if rank < n_train + n_valid else "test"


def in_splits(index: int, total: int, seed: int, splits: Sequence[str]) -> bool:
    """Whether demonstration `index` of the draw belongs to one of `splits` (all: always)."""
    return set(splits) >= set(SPLITS) or split_of(index, total, seed) in splits


def _root_attrs(f: h5py.File, attrs: Mapping[str, Any]) -> None:
    data = f.require_group("data")
    for k, v in attrs.items():
        data.attrs[k] = v


def write_demo_file(path: str | Path, demo: Demo, root_attrs: Mapping[str, Any], n: int) -> None:
    """Write one demonstration as a complete dataset file (atomically)."""
    # One sign convention across demonstrations (and the rollout): the first qw >= 0, then
    # sign-continuous.
    raw = np.asarray(demo.pose_cam, np.float64)
    pose_cam = make_continuous(np.concatenate([align_sign(raw[:1]), raw[1:]]))
    actions = n_step_delta(pose_cam, n).astype(np.float32)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        _root_attrs(f, {**root_attrs, "total": demo.num_samples})
        g = f["data"].create_group(demo.name)
        g.attrs.update(
            num_samples=demo.num_samples,
            scene=demo.scene,
            split=str(demo.demo_config.get("split", "")),
            index=demo.index,
            demo_config=json.dumps(demo.demo_config, sort_keys=True),
        )
        obs = g.create_group("obs")
        _t, h, w = demo.depth.shape
        obs.create_dataset("rgb", data=demo.rgb.astype(np.uint8), chunks=(1, h, w, 3), **_IMG)
        obs.create_dataset(
            "depth", data=demo.depth.astype(np.float32), chunks=(1, h, w), shuffle=True, **_IMG
        )
        obs.create_dataset("mask", data=demo.mask.astype(np.uint8), chunks=(1, h, w), **_IMG)
        obs.create_dataset("pose", data=pose_cam.astype(np.float32))
        obs.create_dataset("pose_world", data=np.asarray(demo.pose_world, np.float64))
        obs.create_dataset("joints", data=np.asarray(demo.joints, np.float64))
        obs.create_dataset("time", data=np.asarray(demo.time_s, np.float64))
        act = g.create_dataset("actions", data=actions)
        act.attrs["action_horizon"] = n
        cam = g.create_group("camera")
        cam.create_dataset("K", data=np.asarray(demo.K, np.float64))
        cam.create_dataset("T_world_cam", data=np.asarray(demo.T_world_cam, np.float64))
        g.create_dataset("target_polygon", data=np.asarray(demo.target_polygon, np.float64))
        g.create_dataset(
            "target_polygon_world", data=np.asarray(demo.target_polygon_world, np.float64)
        )
        g.create_dataset("planned_path_world", data=np.asarray(demo.planned_path_world, np.float64))
        if demo.counts is not None:
            obs.create_dataset("counts", data=np.asarray(demo.counts, np.int64))
        if demo.posterior is not None:
            for key, name in POSTERIOR_DATASETS.items():
                obs.create_dataset(name, data=np.asarray(demo.posterior[key], np.float64))
        if demo.sources is not None:
            _write_sources(g.create_group("sources"), demo.sources)
        _write_masks(f, {demo.name: g.attrs["split"]})


def _write_sources(g: h5py.Group, sources) -> None:
    for key in ("position_world", "surface_world", "normal_world"):
        g.create_dataset(key, data=np.asarray(getattr(sources, key), np.float64).reshape(-1, 3))
    for key in ("depth_m", "activity_mbq"):
        g.create_dataset(key, data=np.asarray(getattr(sources, key), np.float64))
    g.create_dataset("kind", data=np.array([k.encode() for k in sources.kind], dtype="S16"))
    g.attrs["background_mbq_per_m3"] = float(sources.background_mbq_per_m3)
    g.attrs["background_cps"] = float(sources.background_cps)


def _write_masks(f: h5py.File, splits: Mapping[str, str]) -> None:
    if "mask" in f:
        del f["mask"]
    m = f.create_group("mask")
    by_index = sorted(splits, key=lambda name: int(name.split("_")[1]))
    for split in SPLITS:
        names = [n.encode() for n in by_index if splits[n] == split]
        m.create_dataset(split, data=np.array(names, dtype="S"))


_SHARED_ATTRS = (
    "generator_config",
    "seed",
    "version",
    "action_horizon",
    "image_height",
    "image_width",
    "control_rate_hz",
)


def merge(
    inputs: Iterable[str | Path], out: str | Path, shard: tuple[int, int] = (0, 1)
) -> dict[str, int]:
    """Join dataset files (single demonstrations, shards) into one; returns demos per split.

    Inputs must come from the same generator config, seed and version; a demonstration present
    twice is an error, and so is one of `shard` (i, n: the indices i mod n of the config's
    n_demos; (0, 1) is the whole set) that no input holds - the error names the shard files
    missing when the inputs are shards. An output that is itself a shard (n > 1) records it in
    the `shard` attribute. Written atomically: a failed merge leaves no output.
    """
    inputs = [Path(p) for p in inputs]
    if not inputs:
        raise ValueError("merge: no input files")
    for path in inputs:  # every input looked at before the output is begun
        if path.is_dir():
            raise IsADirectoryError(f"merge: {path}: is a folder, not a shard file")
        if not path.is_file():
            raise FileNotFoundError(f"merge: {path}: shard file not found")
    ref: dict[str, Any] | None = None
    splits: dict[str, str] = {}
    shards_in: set[str] = set()
    total = 0
    with atomic_path(out) as tmp, h5py.File(tmp, "w") as dst:
        data = dst.create_group("data")
        for path in inputs:
            with _read(path) as src:
                if "data" not in src:
                    raise ValueError(f"merge: {path} is not a gammapilot dataset (no 'data')")
                attrs = dict(src["data"].attrs)
                shared = {k: attrs.get(k) for k in _SHARED_ATTRS}
                if "shard" in attrs:
                    shards_in.add(_plain(attrs)["shard"])
                if ref is None:
                    ref = shared
                    for k, v in attrs.items():
                        if k not in ("total", "shard"):
                            data.attrs[k] = v
                elif json.dumps(_plain(shared), sort_keys=True) != json.dumps(
                    _plain(ref), sort_keys=True
                ):
                    raise ValueError(
                        f"merge: {path} was generated with another config, seed or version"
                    )
                for name in src["data"]:
                    if name in data:
                        raise ValueError(f"merge: {name} appears in more than one input")
                    src.copy(src["data"][name], data, name=name)
                    splits[name] = str(src["data"][name].attrs["split"])
                    total += int(src["data"][name].attrs["num_samples"])
        _check_complete(splits, ref or {}, shard, shards_in)
        data.attrs["total"] = total
        if shard[1] > 1:
            data.attrs["shard"] = f"{shard[0]}/{shard[1]}"
        _write_masks(dst, splits)
    return {s: sum(1 for v in splits.values() if v == s) for s in SPLITS}


def _read(path: Path) -> h5py.File:
    """Open an HDF5 file read-only; raise ValueError naming it when it is not one."""
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"{path}: not a readable HDF5 file ({e})") from None


def _check_complete(
    names: Iterable[str], shared: Mapping[str, Any], shard: tuple[int, int], shards_in: set[str]
) -> None:
    """Refuse a merge that lacks demonstrations of its generator config, naming the missing shards.

    The count is the config's n_demos (those of its `splits`); a config without one, as in
    hand-made files, is not checked.
    """
    try:
        gen = json.loads(_plain(shared).get("generator_config") or "{}")
        n_demos = int(gen["n_demos"])
    except (KeyError, TypeError, ValueError):
        return
    i, n = shard
    made, seed = gen.get("splits", SPLITS), int(gen.get("seed", 0))
    have = {int(name.split("_")[1]) for name in names}
    missing = [k for k in range(i, n_demos, n)
               if k not in have and in_splits(k, n_demos, seed, made)]
    if not missing:
        return
    counts = {int(s.split("/")[1]) for s in shards_in}
    if len(counts) == 1 and n == 1:
        (m,) = counts
        gone = sorted({k % m for k in missing})
        raise ValueError(
            f"merge: incomplete: shard {', '.join(f'{g}/{m}' for g in gone)} missing "
            f"({len(missing)} of {n_demos} demonstrations); give every shard's file"
        )
    shown = ", ".join(f"demo_{k}" for k in missing[:5]) + (", ..." if len(missing) > 5 else "")
    raise ValueError(
        f"merge: incomplete: {len(missing)} of {n_demos} demonstrations missing ({shown})"
    )


def plain_value(v: Any) -> Any:
    """Return an HDF5 attribute's value as plain Python (numpy scalars, bytes, arrays)."""
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def _plain(d: Mapping[str, Any]) -> dict[str, Any]:
    return {k: plain_value(v) for k, v in d.items()}


def demo_names(path: str | Path, split: str | None = None) -> list[str]:
    """Demonstration names of a dataset, all or one split's, in index order."""
    with _read(Path(path)) as f:
        if split is None:
            return sorted(f["data"], key=lambda n: int(n.split("_")[1]))
        if split not in SPLITS:
            raise ValueError(f"split: must be one of {SPLITS}, got {split!r}")
        return [n.decode() for n in f["mask"][split][()]]
