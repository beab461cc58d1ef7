"""Read a LeRobot dataset folder with LeRobot's own LeRobotDataset, offline; print what it gives.

Run by tests/test_lerobot_reader.py in LeRobot's venv (tests/lerobot/build-venv.sh), never in
the project's: `python read_with_lerobot.py ROOT FRAME [FRAME ...]` prints one JSON object with
the metadata LeRobot read (frames, episodes, fps, tasks, splits, features, stats keys) and, for
each FRAME index, every feature of `dataset[FRAME]` as a list, plus the camera image one and two
frames back through `delta_timestamps` (LeRobot's own seek into the episodes' shared video).

torchvision 0.29 (the release that imports beside the torch this machine holds for LeRobot) no
longer has torchvision.io.VideoReader, which LeRobot 0.4's "pyav" video backend opens; the
class below gives that interface over PyAV, as LeRobot's decode_video_frames_torchvision uses
it (open, seek to a key frame, iterate frames with their time), so LeRobot's own frame choice
and its timestamp tolerance check still decide what comes back.
"""

from __future__ import annotations

import json
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import av
import torch
import torchvision.io


class PyAVVideoReader:
    """torchvision.io.VideoReader's interface, as far as LeRobot's pyav path calls it."""

    def __init__(self, path: str, stream: str = "video") -> None:
        if stream != "video":
            raise ValueError(f"only the video stream, not {stream!r}")
        self.container = av.open(path)
        self._stream = self.container.streams.video[0]
        self._frames = self.container.decode(self._stream)

    def seek(self, time_s: float, keyframes_only: bool = True) -> PyAVVideoReader:
        # PyAV seeks to the key frame at or before the time; frames are then decoded onward
        target = max(0, int(time_s / self._stream.time_base))
        self.container.seek(target, backward=True, any_frame=False, stream=self._stream)
        self._frames = self.container.decode(self._stream)
        return self

    def __iter__(self) -> PyAVVideoReader:
        return self

    def __next__(self) -> dict:
        frame = next(self._frames)  # StopIteration at the end of the stream
        rgb = torch.from_numpy(frame.to_ndarray(format="rgb24")).permute(2, 0, 1)
        return {"data": rgb, "pts": float(frame.pts * frame.time_base)}


if not hasattr(torchvision.io, "VideoReader"):
    torchvision.io.VideoReader = PyAVVideoReader

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

RGB = "observation.images.rgb"


def as_list(v):
    return v.tolist() if isinstance(v, torch.Tensor) else v


def main(root: str, frames: list[int]) -> None:
    ds = LeRobotDataset("local/probe_scan", root=root, video_backend="pyav")
    fps = ds.meta.fps
    past = LeRobotDataset("local/probe_scan", root=root, video_backend="pyav",
                          delta_timestamps={RGB: [-2 / fps, -1 / fps, 0.0]})
    out = {
        "len": len(ds), "episodes": ds.meta.total_episodes, "fps": fps,
        "tasks": list(ds.meta.tasks.index), "splits": ds.meta.info["splits"],
        "video_keys": ds.meta.video_keys, "image_keys": ds.meta.image_keys,
        "features": {k: {"dtype": f["dtype"], "shape": list(f["shape"])}
                     for k, f in ds.meta.features.items()},
        "stats_keys": sorted(ds.meta.stats) if ds.meta.stats is not None else None,
        "frames": {},
    }
    for i in frames:
        item = ds[i]
        row = {k: as_list(v) for k, v in item.items()}
        back = past[i]
        row["rgb_history"] = back[RGB].tolist()
        row["rgb_history_is_pad"] = back[f"{RGB}_is_pad"].tolist()
        out["frames"][str(i)] = row
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1], [int(a) for a in sys.argv[2:]])
