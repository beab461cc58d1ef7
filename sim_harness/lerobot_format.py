"""The demonstration dataset as a LeRobot dataset (format v3.0), both ways.

`export_lerobot` writes the HDF5 dataset of sim_harness/dataset.py as LeRobot lays one out on
disk, so LeRobot's own `LeRobotDataset(repo_id, root=DIR)` reads it offline:

  meta/info.json                     format, fps, frame and episode totals, splits, features
  meta/stats.json                    min, max, mean, std, count and quantiles per feature
  meta/tasks.parquet                 the task text (one task)
  meta/episodes/chunk-000/file-000.parquet   one row per episode: length, where its frames
                                     and video lie, its per-feature stats
  data/chunk-000/file-NNN.parquet    one row per frame (episodes back to back)
  videos/observation.images.rgb/chunk-000/file-NNN.mp4   the camera, episodes back to back
  meta/gammapilot.json               what LeRobot has no place for: the dataset's attributes
                                     and, per episode, its camera, target area, planned path,
                                     radiotracer sources and config (`import` needs it)

The frame's features (per tick of a demonstration):
  observation.images.rgb   video [H, W, 3] (AV1 as LeRobot encodes it; lossy)
  observation.images.mask  image [H, W, 1], the target-area mask 0/1 (PNG; lossless)
  observation.depth        float32 [1, H, W] m, 0 where no return (lossless)
  observation.state        float32 [7], the tip pose in the camera frame (x, y, z, qw, qx, qy, qz)
and, where the dataset has them (`generate`'s have all; DAgger's aggregated sets lack the
joints and the time):
  observation.pose_world   float64 [7], the tip pose in the world frame
  observation.joints       float64 [7] rad
  observation.time         float64 [1] s, the tick's time as recorded
  observation.counts       int64 [1], the gamma probe's counts this tick
  action                   float32 [7], the N-step pose delta p_{t+N} - p_t (the wire's action)
  action.tick              float32 [7], the per-tick delta p_{t+1} - p_t
  action.done              float32 [1], the stop label: 1 where less than DONE_WITHIN_M of the
                           demonstration's path is left (what the learned stop is trained on;
                           a DAgger demonstration's own `dones`)
`ExportOptions.action` (`--action`) chooses what LeRobot's `action` holds, i.e. what a LeRobot
policy trained on the folder outputs: "delta" (above), "tick" (the per-tick delta), or either
with the stop label appended ("delta+done", "tick+done": float32 [8], so that the policy can end
the scan as the environment's `done` asks). The N-step delta is then also `action.delta`.
and LeRobot's own timestamp, frame_index, episode_index, index and task_index. Episodes are
ordered by split (train, valid, test, each by demonstration index), so info.json's `splits`
gives each split as a range of episodes as LeRobot's are given.

`import_lerobot` reads such a folder back into the HDF5 layout: everything equal to the
original but the RGB images, which come back through the video codec (the export reports the
loss as PSNR and the largest pixel error).

Written by hand with pyarrow and ffmpeg rather than through LeRobot's own writer: that needs
torch < 2.11, torchvision and torchcodec, which clash with this project's pins; the layout
follows LeRobot 0.4's (lerobot/datasets/utils.py) and a test reads it with LeRobot itself.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import shutil
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gammapilot.contract.pose import POSE_LAYOUT, n_step_delta
from gammapilot.contract.spec import DONE_WITHIN_M, remaining_path_m
from gammapilot.sim_harness.dataset import _plain, plain_value
from gammapilot.sim_harness.dataset_cli import ACTION_LAYOUTS  # what LeRobot's `action` holds

CODEBASE_VERSION = "v3.0"
TASK = ("Scan the target area with the drop-in gamma probe, 3 cm above the tissue and "
        "perpendicular to it")
ROBOT_TYPE = "kuka_iiwa14_gamma_probe"
CHUNK_SIZE = 1000  # files per chunk folder, LeRobot's default
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
SIDECAR = "meta/gammapilot.json"
RGB, MASK, DEPTH = "observation.images.rgb", "observation.images.mask", "observation.depth"
SPLIT_ORDER = ("train", "valid", "test")
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
_JOINTS = tuple(f"joint_{i}" for i in range(1, 8))

__all__ = ["ACTION_LAYOUTS", "ExportOptions", "LeRobotFormatError", "compare_datasets",
           "export_lerobot", "import_lerobot"]


@dataclasses.dataclass
class ExportOptions:
    """How the export writes: file sizes as LeRobot's defaults, the video codec's settings."""

    data_file_mb: float = 100.0  # a data file is closed past this size (LeRobot: 100)
    video_file_mb: float = 200.0  # ... a video file past this (LeRobot: 200)
    vcodec: str = "libsvtav1"  # LeRobot's default; libx264 and libaom-av1 also work
    crf: int = 30  # LeRobot's default quality
    gop: int = 2  # a key frame every 2 frames (LeRobot's g=2: random access is cheap)
    splits: tuple[str, ...] = SPLIT_ORDER
    action: str = "delta"  # what LeRobot's `action` holds: one of ACTION_LAYOUTS

    def __post_init__(self) -> None:
        if self.action not in ACTION_LAYOUTS:
            raise ValueError(f"action: one of {', '.join(ACTION_LAYOUTS)}, got {self.action!r}")
        if self.data_file_mb <= 0 or self.video_file_mb <= 0:
            raise ValueError("data_file_mb and video_file_mb must be > 0")
        if not 0 <= self.crf <= 63:
            raise ValueError(f"crf: must be in [0, 63], got {self.crf!r}")
        if self.gop < 1:
            raise ValueError(f"gop: must be >= 1, got {self.gop!r}")
        bad = [s for s in self.splits if s not in SPLIT_ORDER]
        if bad or not self.splits:
            raise ValueError(f"splits: choose from {', '.join(SPLIT_ORDER)}, got {self.splits!r}")



class LeRobotFormatError(ValueError):
    """A folder that is not a LeRobot dataset this module can read, or an export it refuses."""


# ---------------------------------------------------------------------------------------------
# the features


# The per-tick arrays that are frame features when a dataset has them (generate's have all;
# DAgger's aggregated sets lack joints and time): HDF5 path -> (feature, dtype, shape, names)
OPTIONAL = {
    "obs/pose_world": ("observation.pose_world", "float64", [7], list(POSE_LAYOUT)),
    "obs/joints": ("observation.joints", "float64", [7], list(_JOINTS)),
    "obs/time": ("observation.time", "float64", [1], None),
    "obs/counts": ("observation.counts", "int64", [1], None),
}
REQUIRED = ("obs/rgb", "obs/mask", "obs/depth", "obs/pose", "actions")


def frame_features(h: int, w: int, optional: Sequence[str] = tuple(OPTIONAL),
                   action: str = "delta") -> dict[str, dict[str, Any]]:
    """Return info.json's `features` for H x W images: ours, then LeRobot's own five.

    `optional`: the OPTIONAL arrays (HDF5 paths) the dataset has; `action`: what LeRobot's
    `action` holds (ACTION_LAYOUTS).
    """
    pose = list(POSE_LAYOUT)
    delta = [f"d{n}" for n in pose]
    hwc = ["height", "width", "channels"]
    feats: dict[str, dict[str, Any]] = {
        RGB: {"dtype": "video", "shape": [h, w, 3], "names": hwc},
        MASK: {"dtype": "image", "shape": [h, w, 1], "names": hwc},
        DEPTH: {"dtype": "float32", "shape": [1, h, w], "names": ["channels", "height", "width"]},
        "observation.state": {"dtype": "float32", "shape": [7], "names": pose},
    }
    for path, (key, dtype, shape, names) in OPTIONAL.items():
        if path in optional:
            feats[key] = {"dtype": dtype, "shape": shape, "names": names}
    main = delta + (["done"] if action.endswith("+done") else [])
    feats["action"] = {"dtype": "float32", "shape": [len(main)], "names": main}
    if not action.startswith("delta"):
        feats["action.delta"] = {"dtype": "float32", "shape": [7], "names": delta}
    feats["action.tick"] = {"dtype": "float32", "shape": [7], "names": delta}
    feats["action.done"] = {"dtype": "float32", "shape": [1], "names": None}
    for name, dtype in (("timestamp", "float32"), ("frame_index", "int64"),
                        ("episode_index", "int64"), ("index", "int64"), ("task_index", "int64")):
        feats[name] = {"dtype": dtype, "shape": [1], "names": None}
    return feats


def _arrow_type(ft: Mapping[str, Any]):
    """Return the Arrow type of a feature's column in LeRobot's parquet (as `datasets` has it)."""
    import pyarrow as pa

    if ft["dtype"] == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    t = pa.from_numpy_dtype(np.dtype(ft["dtype"]))
    shape = list(ft["shape"])
    if shape == [1]:
        return t
    if len(shape) == 1:
        return pa.list_(t, shape[0])  # datasets.Sequence(length=n): a fixed-size list
    for _ in shape:  # datasets.ArrayND: nested lists, outermost first
        t = pa.list_(t)
    return t


def _hf_feature(ft: Mapping[str, Any]) -> dict[str, Any]:
    """Return the feature as `datasets` describes it in the parquet's `huggingface` metadata."""
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    shape = list(ft["shape"])
    if shape == [1]:
        return {"dtype": ft["dtype"], "_type": "Value"}
    if len(shape) == 1:
        return {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": shape[0],
                "_type": "List"}
    return {"shape": shape, "dtype": ft["dtype"], "_type": f"Array{len(shape)}D"}


def _schema(features: Mapping[str, Mapping[str, Any]]):
    """Return the data parquet's schema: every non-video feature, with `datasets`' metadata."""
    import pyarrow as pa

    cols = {k: ft for k, ft in features.items() if ft["dtype"] != "video"}
    meta = {"info": {"features": {k: _hf_feature(ft) for k, ft in cols.items()}}}
    return pa.schema([(k, _arrow_type(ft)) for k, ft in cols.items()],
                     metadata={"huggingface": json.dumps(meta)})


# ---------------------------------------------------------------------------------------------
# statistics, as LeRobot's compute_stats gives them


def _stats(x: np.ndarray, axes: tuple[int, ...], keep: bool) -> dict[str, np.ndarray]:
    """min, max, mean, std, count and the quantiles of x over `axes` (kept as size 1 if keep)."""
    x = np.asarray(x, np.float64)
    out = {"min": x.min(axis=axes, keepdims=keep), "max": x.max(axis=axes, keepdims=keep),
           "mean": x.mean(axis=axes, keepdims=keep), "std": x.std(axis=axes, keepdims=keep),
           "count": np.array([x.shape[0]])}
    qs = np.quantile(x, QUANTILES, axis=axes, keepdims=keep)
    for q, v in zip(QUANTILES, qs, strict=True):
        out[f"q{round(q * 100):02d}"] = v
    return out


def _image_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of uint8 images [T, H, W, C] in [0, 1], each shaped [C, 1, 1].

    From each channel's histogram of its 256 levels: exact, and many times faster than
    sorting the pixels (the quantiles are np.quantile's inverted_cdf ones).
    """
    c = x.shape[-1]
    hist = np.stack([np.bincount(x[..., i].ravel(), minlength=256) for i in range(c)])
    levels = np.arange(256, dtype=np.float64)
    n = hist.sum(axis=1)
    mean = hist @ levels / n
    std = np.sqrt(np.maximum(hist @ levels ** 2 / n - mean ** 2, 0.0))
    cdf = np.cumsum(hist, axis=1) / n[:, None]
    present = hist > 0
    out = {"min": present.argmax(axis=1).astype(np.float64),
           "max": 255.0 - present[:, ::-1].argmax(axis=1), "mean": mean, "std": std}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = (cdf >= q - 1e-12).argmax(axis=1).astype(np.float64)
    out = {k: (v / 255.0).reshape(c, 1, 1) for k, v in out.items()}
    out["count"] = np.array([x.shape[0]])
    return out


def episode_stats(columns: Mapping[str, np.ndarray], features: Mapping[str, Mapping[str, Any]],
                  ) -> dict[str, dict[str, np.ndarray]]:
    """Per-feature stats of one episode's frames, as LeRobot computes them.

    Images and videos (uint8 [T, H, W, C]) per channel in [0, 1], shaped [C, 1, 1]; the depth
    image (our only float image) per channel too, in metres, shaped [1, 1, 1], where LeRobot
    would give one per pixel (a normalisation needs the channel's); vectors per component.
    """
    out = {}
    for key, x in columns.items():
        ft = features[key]
        if ft["dtype"] in ("image", "video"):
            out[key] = _image_stats(x)
        elif key == DEPTH:
            s = _stats(x, (0, 2, 3), keep=True)
            out[key] = {k: (v if k == "count" else v[0]) for k, v in s.items()}
        else:
            out[key] = _stats(x.reshape(len(x), -1), (0,), keep=False)
    return out


def aggregate_stats(per_episode: Sequence[Mapping[str, Mapping[str, np.ndarray]]],
                    ) -> dict[str, dict[str, np.ndarray]]:
    """Return the dataset's stats from its episodes'.

    As LeRobot's aggregate_stats: the min of the minima, the count-weighted mean, the pooled
    variance and the count-weighted mean of each quantile.
    """
    out: dict[str, dict[str, np.ndarray]] = {}
    for key in per_episode[0]:
        eps = [e[key] for e in per_episode]
        n = np.array([float(e["count"][0]) for e in eps])
        w = (n / n.sum()).reshape((-1,) + (1,) * np.ndim(eps[0]["mean"]))
        means = np.stack([e["mean"] for e in eps])
        mean = (means * w).sum(axis=0)
        var = ((np.stack([e["std"] for e in eps]) ** 2 + (means - mean) ** 2) * w).sum(axis=0)
        agg = {"min": np.min([e["min"] for e in eps], axis=0),
               "max": np.max([e["max"] for e in eps], axis=0),
               "mean": mean, "std": np.sqrt(var), "count": np.array([int(n.sum())])}
        for q in eps[0]:
            if q.startswith("q"):
                agg[q] = (np.stack([e[q] for e in eps]) * w).sum(axis=0)
        out[key] = agg
    return out


def _jsonable(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


# ---------------------------------------------------------------------------------------------
# export


@dataclasses.dataclass
class ExportSummary:
    """What an export wrote, for the CLI's table and the record."""

    out: Path
    episodes: int
    frames: int
    splits: dict[str, str]
    bytes_total: int
    bytes_data: int
    bytes_videos: int
    seconds: float


def _png(mask: np.ndarray) -> bytes:
    """Encode a 0/1 mask as an 8-bit grey PNG of 0/255 (LeRobot reads it as 0.0/1.0)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray((mask > 0).astype(np.uint8) * 255, mode="L").save(buf, format="PNG")
    return buf.getvalue()


class _VideoFile:
    """One MP4 of one camera feature, its episodes back to back as LeRobot's v3.0 has them.

    Each episode is encoded to a part of its own and the parts joined without re-encoding
    when the file is closed (as LeRobot does): a part's size is known when it is written, so
    a file ends past its size limit exactly, and every episode starts on a key frame.
    """

    def __init__(self, path: Path, w: int, h: int, fps: float, opts: ExportOptions) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.size, self.fps, self.opts = path, (w, h), fps, opts
        self.parts: list[Path] = []
        self.frames = self.bytes = 0

    def add(self, frames: np.ndarray) -> None:
        import imageio_ffmpeg

        part = self.path.with_name(f".{self.path.stem}.part{len(self.parts):05d}.mp4")
        writer = imageio_ffmpeg.write_frames(
            str(part), self.size, fps=self.fps, codec=self.opts.vcodec, pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p", macro_block_size=1, ffmpeg_log_level="error", quality=None,
            output_params=["-g", str(self.opts.gop), "-crf", str(self.opts.crf)])
        # SVT-AV1 prints its settings to stderr whatever ffmpeg's log level; SVT_LOG=1 keeps
        # its errors only (read as ffmpeg starts, which is on the first send)
        saved = os.environ.get("SVT_LOG")
        os.environ["SVT_LOG"] = "1"
        try:
            writer.send(None)
        finally:
            if saved is None:
                os.environ.pop("SVT_LOG", None)
            else:
                os.environ["SVT_LOG"] = saved
        for frame in frames:
            writer.send(np.ascontiguousarray(frame))
        writer.close()
        self.parts.append(part)
        self.frames += len(frames)
        self.bytes += part.stat().st_size

    def size_mb(self) -> float:
        return self.bytes / 1e6

    def close(self) -> None:
        import subprocess

        import imageio_ffmpeg

        if len(self.parts) == 1:
            os.replace(self.parts[0], self.path)
            return
        listing = self.path.with_name(f".{self.path.stem}.parts.txt")
        listing.write_text("".join(f"file '{p.name}'\n" for p in self.parts))
        run = subprocess.run(
            [imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-loglevel", "error", "-f",
             "concat", "-safe", "0", "-i", str(listing), "-c", "copy", "-y", str(self.path)],
            capture_output=True, text=True)
        if run.returncode != 0:
            raise RuntimeError(f"ffmpeg could not join the episodes' videos into {self.path}: "
                               f"{run.stderr.strip()[-500:]}")
        for p in (*self.parts, listing):
            p.unlink()


def _optional_in(g: h5py.Group) -> list[str]:
    """Return the OPTIONAL arrays a demonstration group has."""
    return [p for p in OPTIONAL if p in g]


def stop_label(g: h5py.Group) -> np.ndarray:
    """Return a demonstration's stop label, float32 [T] in {0, 1}.

    Its own `dones` where it has them (DAgger's), else 1 where less than DONE_WITHIN_M of its
    path is left: the label training.dataset gives the learned stop.
    """
    if "dones" in g:
        return (np.asarray(g["dones"][()], np.float64) > 0.5).astype(np.float32)
    pose = np.asarray(g["obs/pose"][()], np.float64)
    return (remaining_path_m(pose[:, :3]) < DONE_WITHIN_M).astype(np.float32)


def _episode_columns(g: h5py.Group, action: str = "delta") -> dict[str, np.ndarray]:
    """Return a demonstration's frames as the features' arrays (images uint8 [T, H, W, C]).

    `action`: what LeRobot's `action` holds (ACTION_LAYOUTS).
    """
    missing = [p for p in REQUIRED if p not in g]
    if missing:
        raise LeRobotFormatError(f"{g.file.filename}: {g.name} lacks {', '.join(missing)}")
    pose = g["obs/pose"][()]
    cols = {
        RGB: g["obs/rgb"][()],
        MASK: g["obs/mask"][()][..., None],
        DEPTH: g["obs/depth"][()][:, None],
        "observation.state": pose,
        **{OPTIONAL[p][0]: g[p][()] for p in _optional_in(g)},
    }
    n_step = np.asarray(g["actions"][()], np.float32)
    tick = n_step_delta(pose.astype(np.float64), 1).astype(np.float32)
    done = stop_label(g)
    main = n_step if action.startswith("delta") else tick
    cols["action"] = (np.concatenate([main, done[:, None]], axis=1)
                      if action.endswith("+done") else main)
    if not action.startswith("delta"):
        cols["action.delta"] = n_step
    cols["action.tick"] = tick
    cols["action.done"] = done
    if cols[MASK].max(initial=0) > 1:
        raise LeRobotFormatError(f"{g.file.filename}: {g.name}/obs/mask holds values above 1; "
                                 "the target mask is 0/1")
    return cols


# a demonstration's per-tick arrays, each a frame feature; everything else in its group goes
# to the sidecar as it is
FRAME_ARRAYS = {"obs/rgb": RGB, "obs/mask": MASK, "obs/depth": DEPTH,
                "obs/pose": "observation.state", "actions": "action",
                **{path: spec[0] for path, spec in OPTIONAL.items()}}


def _episode_record(g: h5py.Group) -> dict[str, Any]:
    """Return what LeRobot has no place for, of one demonstration (the sidecar's entry).

    The group's attributes, every array that is not a frame feature (camera, target area,
    plan, sources) with its dtype, and the attributes of every member (actions'
    action_horizon, the sources' background).
    """
    rec: dict[str, Any] = {"name": g.name.rsplit("/", 1)[-1],
                           "attrs": _plain(g.attrs),
                           "arrays": {}, "member_attrs": {}}

    def visit(path: str, obj) -> None:
        if obj.attrs:
            rec["member_attrs"][path] = _plain(obj.attrs)
        if isinstance(obj, h5py.Dataset) and path not in FRAME_ARRAYS:
            x = obj[()]
            rec["arrays"][path] = {"dtype": x.dtype.str, "shape": list(x.shape),
                                   "data": x.astype(str).tolist() if x.dtype.kind == "S"
                                   else x.tolist()}

    g.visititems(visit)
    return rec


def ordered_demos(f: h5py.File, splits: Sequence[str]) -> list[tuple[str, str]]:
    """(split, name) of the demonstrations to export: by split, then by index."""
    out = []
    for split in SPLIT_ORDER:
        if split not in splits:
            continue
        names = [n.decode() for n in f["mask"][split][()]] if split in f.get("mask", {}) else []
        out += [(split, n) for n in sorted(names, key=lambda n: int(n.split("_")[1]))]
    return out


def _fresh_folder(out: Path) -> Path:
    """Make a temporary folder beside `out`, renamed onto it when the export is complete."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise LeRobotFormatError(f"{out}: exists and is not an empty folder; remove it or choose "
                                 "another --out")
    out.parent.mkdir(parents=True, exist_ok=True)
    # mkdir, not tempfile.mkdtemp: the folder gets the umask's mode (mkdtemp's is private)
    tmp = out.parent / f".{out.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    tmp.mkdir()
    return tmp


def export_lerobot(h5_path: str | Path, out: str | Path, opts: ExportOptions | None = None,
                   progress: Callable[[int], None] | None = None) -> ExportSummary:
    """Write the HDF5 dataset at h5_path as a LeRobot v3.0 dataset in the folder `out`.

    The folder is written beside `out` and renamed when complete, so a failed export leaves
    nothing; an existing non-empty `out` is refused. `progress(frames)` is called per episode.
    """
    import pyarrow.parquet as pq

    opts = opts or ExportOptions()
    h5_path, out = Path(h5_path), Path(out)
    t0 = time.perf_counter()
    try:
        f = h5py.File(h5_path, "r")
    except OSError as e:
        raise LeRobotFormatError(f"{h5_path}: not a readable HDF5 file ({e})") from None
    tmp = None
    with f:
        if "data" not in f or "mask" not in f:
            raise LeRobotFormatError(f"{h5_path}: not a gammapilot dataset (no 'data' or 'mask')")
        attrs = _plain(f["data"].attrs)
        demos = ordered_demos(f, opts.splits)
        if not demos:
            raise LeRobotFormatError(f"{h5_path}: no demonstrations in the splits "
                                     f"{', '.join(opts.splits)}")
        fps = float(attrs.get("control_rate_hz", 10.0))
        g0 = f["data"][demos[0][1]]
        _t, h, w = g0["obs/depth"].shape
        optional = _optional_in(g0)
        features = frame_features(h, w, optional, opts.action)
        schema = _schema(features)
        tmp = _fresh_folder(out)
        try:
            rows, ep_stats, sidecar_eps = [], [], []
            writer = video = writer_path = None
            data_file = video_file = -1
            index = 0
            for ep, (split, name) in enumerate(demos):
                g = f["data"][name]
                cols = _episode_columns(g, opts.action)
                if _optional_in(g) != optional:
                    raise LeRobotFormatError(
                        f"{h5_path}: {name} has {', '.join(_optional_in(g)) or 'none'} of "
                        f"{', '.join(OPTIONAL)}, {demos[0][1]} {', '.join(optional) or 'none'}: "
                        "a LeRobot dataset has one feature set for every episode")
                n = len(cols["observation.state"])
                if writer is None or writer_path.stat().st_size / 1e6 >= opts.data_file_mb:
                    if writer is not None:
                        writer.close()
                    data_file += 1
                    writer_path = tmp / _chunked(DATA_PATH, data_file)
                    writer_path.parent.mkdir(parents=True, exist_ok=True)
                    writer = pq.ParquetWriter(writer_path, schema, compression="zstd")
                if video is None or video.size_mb() >= opts.video_file_mb:
                    if video is not None:
                        video.close()
                    video_file += 1
                    video = _VideoFile(tmp / _chunked(VIDEO_PATH, video_file, video_key=RGB),
                                       w, h, fps, opts)
                from_ts = video.frames / fps
                video.add(cols[RGB])
                frame = np.arange(n)
                lerobot_cols = {"timestamp": (frame / fps).astype(np.float32),
                                "frame_index": frame, "episode_index": np.full(n, ep),
                                "index": index + frame, "task_index": np.zeros(n, np.int64)}
                writer.write_table(_frame_table(schema, {**cols, **lerobot_cols}))
                stats = episode_stats({k: v for k, v in cols.items() if k in features}, features)
                for k, v in lerobot_cols.items():
                    stats[k] = _stats(v.reshape(n, 1), (0,), keep=False)
                ep_stats.append(stats)
                rows.append({
                    "episode_index": ep, "tasks": [TASK], "length": n,
                    "data/chunk_index": data_file // CHUNK_SIZE,
                    "data/file_index": data_file % CHUNK_SIZE,
                    "dataset_from_index": index, "dataset_to_index": index + n,
                    f"videos/{RGB}/chunk_index": video_file // CHUNK_SIZE,
                    f"videos/{RGB}/file_index": video_file % CHUNK_SIZE,
                    f"videos/{RGB}/from_timestamp": from_ts,
                    f"videos/{RGB}/to_timestamp": from_ts + n / fps,
                    "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                })
                sidecar_eps.append({"episode_index": ep, "split": split, **_episode_record(g)})
                index += n
                if progress is not None:
                    progress(n)
            writer.close()
            video.close()
            features[RGB]["info"] = _video_info(video.path, fps)
            _write_meta(tmp, features, attrs, demos, rows, ep_stats, sidecar_eps, fps, index,
                        opts, sorted(f["mask"]))
            if out.exists():
                out.rmdir()  # empty: _fresh_folder refused anything else
            os.replace(tmp, out)
        except BaseException:
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)
            raise
    sizes = {p: p.stat().st_size for p in out.rglob("*") if p.is_file()}
    return ExportSummary(
        out=out, episodes=len(demos), frames=index, splits=_split_ranges(demos),
        bytes_total=sum(sizes.values()),
        bytes_data=sum(v for p, v in sizes.items() if p.parts[len(out.parts)] == "data"),
        bytes_videos=sum(v for p, v in sizes.items() if p.parts[len(out.parts)] == "videos"),
        seconds=time.perf_counter() - t0)


def _chunked(template: str, file: int, **keys: str) -> str:
    """Return a data or video file's path: file number `file` over chunks of CHUNK_SIZE."""
    return template.format(chunk_index=file // CHUNK_SIZE, file_index=file % CHUNK_SIZE, **keys)


def _frame_table(schema, cols: Mapping[str, np.ndarray]):
    """One episode's rows of the data parquet (the mask encoded as PNG, arrays as lists)."""
    import pyarrow as pa

    arrays = []
    for field in schema:
        x = cols[field.name]
        t = field.type
        if field.name == MASK:
            arrays.append(pa.array([{"bytes": _png(m), "path": None} for m in x[..., 0]], t))
        elif pa.types.is_fixed_size_list(t):
            arrays.append(pa.FixedSizeListArray.from_arrays(
                pa.array(np.ascontiguousarray(x, t.value_type.to_pandas_dtype()).ravel()),
                t.list_size))
        elif pa.types.is_list(t):  # ArrayND: one list level per dimension, built bottom up
            flat = pa.array(np.ascontiguousarray(x).ravel())
            for size in reversed(x.shape[1:]):
                flat = pa.ListArray.from_arrays(
                    pa.array(np.arange(0, len(flat) + 1, size, dtype=np.int32)), flat)
            arrays.append(flat.cast(t))
        else:
            arrays.append(pa.array(np.asarray(x).reshape(len(x)), t))
    return pa.Table.from_arrays(arrays, schema=schema)


def _split_ranges(demos: Sequence[tuple[str, str]]) -> dict[str, str]:
    """info.json's `splits`: each split as 'first:end' episodes (ours are contiguous)."""
    out: dict[str, str] = {}
    for i, (split, _) in enumerate(demos):
        lo = int(out[split].split(":")[0]) if split in out else i
        out[split] = f"{lo}:{i + 1}"
    return out


def _video_info(path: Path, fps: float) -> dict[str, Any]:
    """Return the video feature's `info` as LeRobot records it, read back from the file."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    reader.close()
    codec = str(meta.get("codec", "")).split(" ")[0] or "av1"
    w, h = meta["size"]
    return {"video.height": h, "video.width": w, "video.codec": codec,
            "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
            "video.channels": 3, "has_audio": False}


def _number(x: float) -> int | float:
    """Return x as an int when it is whole (LeRobot's info.json has 10, not 10.0)."""
    return int(x) if float(x).is_integer() else float(x)


def _write_meta(root: Path, features: dict[str, dict[str, Any]], attrs: Mapping[str, Any],
                demos: Sequence[tuple[str, str]], rows: list[dict[str, Any]],
                ep_stats: list[dict[str, dict[str, np.ndarray]]],
                sidecar_eps: list[dict[str, Any]], fps: float, frames: int,
                opts: ExportOptions, split_lists: list[str]) -> None:
    """meta/: info.json, stats.json, tasks.parquet, the episodes' parquet and our sidecar."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    meta = root / "meta"
    for row, stats in zip(rows, ep_stats, strict=True):
        for key, d in stats.items():
            for s, v in d.items():
                row[f"stats/{key}/{s}"] = np.asarray(v).tolist()
    episodes = pa.Table.from_pylist(rows)
    path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(episodes, path)
    # tasks.parquet as pandas writes a frame indexed by the task text (LeRobot reads it with
    # pandas.read_parquet and looks a task up by its index)
    tasks = pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([TASK])})
    pandas_meta = {
        "index_columns": ["task"], "column_indexes": [{
            "name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    pq.write_table(tasks.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}),
                   meta / "tasks.parquet")
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE,
        "total_episodes": len(demos), "total_frames": frames, "total_tasks": 1,
        "chunks_size": CHUNK_SIZE, "data_files_size_in_mb": _number(opts.data_file_mb),
        "video_files_size_in_mb": _number(opts.video_file_mb),
        "fps": _number(fps),
        "splits": _split_ranges(demos), "data_path": DATA_PATH, "video_path": VIDEO_PATH,
        "features": features,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    (meta / "stats.json").write_text(json.dumps(_jsonable(aggregate_stats(ep_stats)),
                                                indent=4) + "\n")
    (root / SIDECAR).write_text(json.dumps(
        {"format": "gammapilot-lerobot-sidecar", "version": 1, "action": opts.action,
         "dataset_attrs": attrs,
         "split_lists": split_lists, "episodes": sidecar_eps}, indent=1) + "\n")


# ---------------------------------------------------------------------------------------------
# import


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise LeRobotFormatError(f"{path.parent.parent}: no {path.relative_to(path.parent.parent)}"
                                 f" ({what})") from None
    except (OSError, ValueError) as e:
        raise LeRobotFormatError(f"{path}: not readable JSON ({e})") from None


def _frames(path: Path, w: int, h: int) -> Iterator[np.ndarray]:
    """Decode an MP4's frames in order, as uint8 [H, W, 3]."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path), pix_fmt="rgb24")
    meta = next(reader)
    if tuple(meta["size"]) != (w, h):
        reader.close()
        raise LeRobotFormatError(f"{path}: frames of {meta['size']}, the features say {(w, h)}")
    try:
        for buf in reader:
            yield np.frombuffer(buf, np.uint8).reshape(h, w, 3)
    finally:
        reader.close()


def import_lerobot(folder: str | Path, out: str | Path,
                   progress: Callable[[int], None] | None = None) -> dict[str, int]:
    """Read a folder `export_lerobot` wrote back into the HDF5 layout at `out` (atomically).

    Returns demonstrations per split. Every array comes back as it was but obs/rgb, which
    went through the video codec; a folder without our sidecar (meta/gammapilot.json: the
    cameras, target areas and plans LeRobot has no place for) is refused, naming it.
    """
    import pyarrow.parquet as pq

    from gammapilot.common.atomic import atomic_path
    from gammapilot.sim_harness.dataset import _IMG, _write_masks

    folder = Path(folder)
    if not folder.is_dir():
        raise LeRobotFormatError(f"{folder}: not a folder")
    info = _read_json(folder / "meta" / "info.json", "a LeRobot dataset has meta/info.json")
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise LeRobotFormatError(f"{folder}: LeRobot format {info.get('codebase_version')!r}; "
                                 f"this reads {CODEBASE_VERSION}")
    side = _read_json(folder / SIDECAR, "written by `gammapilot dataset export`: import needs "
                      "the cameras, target areas and plans it holds")
    feats = info["features"]
    layout = side.get("action", "delta")
    if layout not in ACTION_LAYOUTS:
        raise LeRobotFormatError(f"{folder}: {SIDECAR} names the action {layout!r}; this reads "
                                 f"{', '.join(ACTION_LAYOUTS)}")
    n_step_key = "action" if layout.startswith("delta") else "action.delta"
    missing = [k for k in (RGB, MASK, DEPTH, "observation.state", n_step_key) if k not in feats]
    if missing:
        raise LeRobotFormatError(f"{folder}: features missing: {', '.join(missing)}")
    h, w, _c = feats[RGB]["shape"]
    ep_files = sorted((folder / "meta" / "episodes").glob("*/*.parquet"))
    if not ep_files:
        raise LeRobotFormatError(f"{folder}: no meta/episodes/*/*.parquet")
    episodes = [r for p in ep_files for r in pq.read_table(
        p, columns=["episode_index", "length", "data/chunk_index", "data/file_index",
                    "dataset_from_index", "dataset_to_index", f"videos/{RGB}/chunk_index",
                    f"videos/{RGB}/file_index", f"videos/{RGB}/from_timestamp"]).to_pylist()]
    records = {e["episode_index"]: e for e in side["episodes"]}
    fps = float(info["fps"])
    cols = [k for k in feats if feats[k]["dtype"] != "video"]
    splits: dict[str, str] = {}
    data_key = video_key = None
    table = frames = None
    with atomic_path(out) as tmp, h5py.File(tmp, "w") as dst:
        data = dst.create_group("data")
        for k, v in side["dataset_attrs"].items():
            data.attrs[k] = v
        data.attrs["total"] = int(info["total_frames"])
        for ep in sorted(episodes, key=lambda e: e["episode_index"]):
            rec = records.get(ep["episode_index"])
            if rec is None:
                raise LeRobotFormatError(f"{folder}: episode {ep['episode_index']} is not in "
                                         f"{SIDECAR}")
            key = DATA_PATH.format(chunk_index=ep["data/chunk_index"],
                                   file_index=ep["data/file_index"])
            if key != data_key:
                data_key, table = key, pq.read_table(folder / key, columns=cols)
                first = table.column("index")[0].as_py()
            lo = ep["dataset_from_index"] - first
            rows = table.slice(lo, ep["length"])
            vkey = VIDEO_PATH.format(video_key=RGB, chunk_index=ep[f"videos/{RGB}/chunk_index"],
                                     file_index=ep[f"videos/{RGB}/file_index"])
            if vkey != video_key:
                video_key, frames, at = vkey, _frames(folder / vkey, w, h), 0
            start = round(ep[f"videos/{RGB}/from_timestamp"] * fps)
            if start < at:
                raise LeRobotFormatError(f"{folder}: episode {ep['episode_index']} starts at "
                                         f"frame {start} of {vkey}, before the last one's end")
            for _ in range(start - at):
                next(frames)
            rgb = np.stack([next(frames) for _ in range(ep["length"])])
            at = start + ep["length"]
            _write_episode(data, rec, rows, rgb, _IMG, n_step_key, feats[n_step_key]["shape"][0])
            splits[rec["name"]] = rec["split"]
            if progress is not None:
                progress(ep["length"])
        _write_masks(dst, splits)
        for split in set(dst["mask"]) - set(side.get("split_lists", SPLIT_ORDER)):
            del dst["mask"][split]  # a file that had no list of that split (DAgger's)
    return {s: sum(1 for v in splits.values() if v == s) for s in SPLIT_ORDER}


def _column(rows, key: str, dtype, shape: tuple[int, ...]) -> np.ndarray:
    """Return a column of frames as an array [T, *shape] (a scalar feature's as [T])."""
    import pyarrow as pa

    col = rows.column(key).combine_chunks()
    while pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or \
            pa.types.is_large_list(col.type):
        col = col.flatten()
    x = np.asarray(col.to_numpy(zero_copy_only=False), dtype)
    return x.reshape(len(rows)) if shape == (1,) else x.reshape((len(rows), *shape))


def _write_episode(data: h5py.Group, rec: Mapping[str, Any], rows, rgb: np.ndarray,
                   img: Mapping[str, Any], n_step_key: str = "action", width: int = 7) -> None:
    """One demonstration group in sim_harness/dataset.py's layout, from its frames and record.

    `n_step_key`: the column holding the N-step delta in its first 7 of `width` components.
    """
    from PIL import Image

    g = data.create_group(rec["name"])
    for k, v in rec["attrs"].items():
        g.attrs[k] = v
    _t, h, w, _c = rgb.shape
    obs = g.create_group("obs")
    obs.create_dataset("rgb", data=rgb, chunks=(1, h, w, 3), **img)
    depth = _column(rows, DEPTH, np.float32, (1, h, w))[:, 0]
    obs.create_dataset("depth", data=depth, chunks=(1, h, w), shuffle=True, **img)
    mask = np.stack([np.asarray(Image.open(io.BytesIO(m["bytes"]))) > 127
                     for m in rows.column(MASK).to_pylist()]).astype(np.uint8)
    obs.create_dataset("mask", data=mask, chunks=(1, h, w), **img)
    g.create_dataset("obs/pose", data=_column(rows, "observation.state", np.float32, (7,)))
    n_step = _column(rows, n_step_key, np.float32, (width,))
    g.create_dataset("actions", data=np.ascontiguousarray(n_step[:, :7]))
    for path, (key, dtype, shape, _names) in OPTIONAL.items():
        if key in rows.column_names:
            g.create_dataset(path, data=_column(rows, key, np.dtype(dtype), tuple(shape)))
    for path, a in rec["arrays"].items():
        dtype = np.dtype(a["dtype"])
        x = (np.array([v.encode() for v in np.ravel(a["data"])], dtype)
             if dtype.kind == "S" else np.asarray(a["data"], dtype))
        g.create_dataset(path, data=x.reshape(a["shape"]))
    for path, attrs in rec["member_attrs"].items():
        obj = g[path] if path in g else g.require_group(path)
        for k, v in attrs.items():
            obj.attrs[k] = v


# ---------------------------------------------------------------------------------------------
# comparison


@dataclasses.dataclass
class Difference:
    """How one dataset or attribute of two HDF5 files compares."""

    path: str
    equal: bool
    detail: str = ""


def compare_datasets(a: str | Path, b: str | Path, lossy: Sequence[str] = ("obs/rgb",),
                     subset: bool = False) -> tuple[list[Difference], dict[str, float]]:
    """Compare two HDF5 datasets array by array and attribute by attribute.

    Arrays whose path ends in one of `lossy` are measured rather than required equal: the
    second value is {"psnr_db", "max_abs", "mean_abs"} over all of them (uint8 levels).
    With `subset`, b holds some of a's demonstrations (an export of some splits): only those
    are compared, and not the totals and split lists. Returns every difference found (a path
    in one file only counts as one) and that measure.
    """
    diffs: list[Difference] = []
    sq = absum = count = 0.0
    worst = 0
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        names: list[str] = []
        fa.visit(names.append)
        if subset:
            names = [p for p in names if not p.startswith("mask") and (
                p.count("/") < 1 or p.split("/")[1] in fb["data"])]
        seen = set(names)
        other: list[str] = []
        fb.visit(other.append)
        diffs += [Difference(p, False, f"only in {b}") for p in other
                  if p not in seen and not (subset and p.startswith("mask"))]
        for path in ["/", *names]:
            oa = fa[path]
            if path not in fb:
                diffs.append(Difference(path, False, f"only in {a}"))
                continue
            ob = fb[path]
            for k in set(oa.attrs) | set(ob.attrs):
                if subset and path == "data" and k == "total":
                    continue
                va, vb = oa.attrs.get(k), ob.attrs.get(k)
                if plain_value(va) != plain_value(vb):
                    diffs.append(Difference(f"{path}@{k}", False, f"{va!r} != {vb!r}"))
            if not isinstance(oa, h5py.Dataset):
                continue
            xa, xb = oa[()], ob[()]
            if xa.shape != xb.shape or xa.dtype != xb.dtype:
                diffs.append(Difference(path, False, f"{xa.shape} {xa.dtype} != "
                                                     f"{xb.shape} {xb.dtype}"))
            elif any(path.endswith(s) for s in lossy):
                d = np.abs(xa.astype(np.int32) - xb.astype(np.int32))
                sq += float((d.astype(np.float64) ** 2).sum())
                absum += float(d.sum())
                count += d.size
                worst = max(worst, int(d.max(initial=0)))
            elif not np.array_equal(xa, xb):
                diffs.append(Difference(path, False, "values differ"))
    mse = sq / count if count else 0.0
    loss = {"psnr_db": float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse),
            "max_abs": float(worst), "mean_abs": absum / count if count else 0.0}
    return diffs, loss
