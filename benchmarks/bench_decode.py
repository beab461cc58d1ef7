"""Decoding a split into memory: `prepare_image` per block then one concatenation (the loader
before `decode_into`) against `decode_into` (each channel group pooled, then written into a
preallocated half-precision image), on the same demonstrations, alternated. Prints a table and
checks that the two give the same image bit for bit.

    .venv/bin/python benchmarks/bench_decode.py runs/scan/demos.h5 [--demos 40 --rounds 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from gammapilot.training.dataset import decode_into, open_h5, split_demos
from gammapilot.training.modeling_gamma import prepare_image


def read_frames(path: str, names: list[str]) -> list[tuple[np.ndarray, ...]]:
    with open_h5(path) as f:
        return [(f[f"data/{n}/obs/rgb"][()], f[f"data/{n}/obs/depth"][()],
                 f[f"data/{n}/obs/mask"][()]) for n in names]


def concat(frames, out_hw) -> torch.Tensor:
    blocks = []
    for rgb, depth, mask in frames:
        for s in range(0, len(rgb), 256):
            blocks.append(prepare_image(torch.from_numpy(np.ascontiguousarray(rgb[s:s + 256])),
                                        torch.from_numpy(depth[s:s + 256].astype(np.float32)),
                                        torch.from_numpy(mask[s:s + 256]), out_hw)
                          .to(torch.float16))
    return torch.cat(blocks)


def into(frames, out_hw) -> torch.Tensor:
    out = torch.empty((sum(len(f[0]) for f in frames), 5, *out_hw), dtype=torch.float16)
    at = 0
    for rgb, depth, mask in frames:
        for s in range(0, len(rgb), 256):
            e = min(len(rgb), s + 256)
            decode_into(out[at + s:at + e], rgb[s:e], depth[s:e], mask[s:e], out_hw)
        at += len(rgb)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", help="a demonstrations HDF5 (gammapilot generate)")
    ap.add_argument("--demos", type=int, default=40, help="train-split demonstrations")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--size", type=int, default=64, help="network input side [px]")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    frames = read_frames(a.data, split_demos(a.data, "train")[:a.demos])  # HDF5 read once
    out_hw = (a.size, a.size)
    times: dict[str, list[float]] = {"prepare_image + cat": [], "decode_into": []}
    for _ in range(a.rounds):
        for name, fn in (("prepare_image + cat", concat), ("decode_into", into)):
            t0 = time.perf_counter()
            img = fn(frames, out_hw)
            times[name].append(time.perf_counter() - t0)
            if name == "prepare_image + cat":
                ref = img
            else:
                assert torch.equal(img.view(torch.int16), ref.view(torch.int16))
    n = sum(len(f[0]) for f in frames)
    print(f"{a.demos} demonstrations, {n} frames -> {a.size} x {a.size}, {a.threads} thread(s), "
          f"{a.rounds} alternated rounds; the same image bit for bit")
    print("| decode | median s | ms per frame |\n|---|---|---|")
    for name, ts in times.items():
        med = float(np.median(ts))
        print(f"| {name} | {med:.2f} | {1000 * med / n:.3f} |")


if __name__ == "__main__":
    main()
