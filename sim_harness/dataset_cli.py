"""`gammapilot dataset export|import|compare`: the demonstrations as a LeRobot dataset and back.

Imports only the standard library at module level, like every cli module.
"""

from __future__ import annotations

import argparse
import sys

SPLITS = ("train", "valid", "test")
# what LeRobot's `action` holds in an export (lerobot_format takes it from here: this module
# stays importable where the export's dependencies are not installed)
ACTION_LAYOUTS = ("delta", "tick", "delta+done", "tick+done")


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `dataset` subcommand (export, import, compare) to the CLI's subparsers."""
    from gammapilot.contract.paths import declare_outputs

    d = sub.add_parser(
        "dataset",
        help="the demonstrations as a LeRobot dataset (format v3.0) and back",
        description="Exchange the demonstration dataset with LeRobot: `export` writes the "
        "HDF5 file `generate` made as a LeRobot v3.0 dataset folder that LeRobot's own "
        "LeRobotDataset(repo_id, root=DIR) reads offline; `import` reads such a folder back "
        "into the HDF5 layout; `compare` tells how two HDF5 datasets differ. docs/datasets.md.",
    )
    dsub = d.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)
    e = dsub.add_parser(
        "export", help="write an HDF5 dataset as a LeRobot v3.0 dataset folder",
        description="Write DEMOS.h5 as a LeRobot v3.0 dataset: the camera as an AV1 video, "
        "the target mask as PNG images, depth, tip pose (the state), joints, counts and the "
        "N-step and per-tick pose deltas (the actions) as parquet; the splits as info.json's "
        "episode ranges; cameras, target areas, plans and sources in meta/gammapilot.json. "
        "Only the camera's images are lossy (the codec's loss is printed).")
    e.add_argument("dataset", metavar="DEMOS.h5", help="the dataset `gammapilot generate` wrote")
    e.add_argument("--format", choices=["lerobot"], default="lerobot",
                   help="the format to write (default lerobot: LeRobot's v3.0)")
    e.add_argument("--out", required=True, help="dataset folder to write (must not exist, or "
                   "be empty)")
    e.add_argument("--splits", default=",".join(SPLITS), metavar="SPLIT,...",
                   help="the splits to export, in this order (default %(default)s)")
    e.add_argument("--action", choices=ACTION_LAYOUTS, default="delta",
                   help="what LeRobot's `action` holds, i.e. what a LeRobot policy trained on the "
                   "folder outputs: the N-step delta (default, the wire's), the per-tick delta, "
                   "or either with the stop label appended (+done: 8 components, so the policy "
                   "can end the scan)")
    e.add_argument("--vcodec", default="libsvtav1",
                   help="ffmpeg video encoder (default libsvtav1, LeRobot's; libx264 also works)")
    e.add_argument("--crf", type=int, default=30,
                   help="the encoder's constant rate factor: lower is closer (default 30, "
                   "LeRobot's)")
    e.add_argument("--no-check", action="store_true",
                   help="do not decode the video again to measure the codec's loss")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=_export)
    declare_outputs(e, folders=("out",))
    i = dsub.add_parser(
        "import", help="read a LeRobot dataset folder that `dataset export` wrote into HDF5",
        description="Read a LeRobot v3.0 dataset folder written by `gammapilot dataset export` "
        "back into the HDF5 layout `train` reads: every array as it was, but the camera's "
        "images, which come back through the video codec.")
    i.add_argument("folder", metavar="DIR", help="the LeRobot dataset folder")
    i.add_argument("--out", required=True, help="HDF5 file to write")
    i.add_argument("--quiet", action="store_true", help="no progress bar")
    i.set_defaults(func=_import)
    declare_outputs(i, files=("out",))
    c = dsub.add_parser(
        "compare", help="how two HDF5 datasets differ, array by array",
        description="Compare two HDF5 datasets: every array and attribute must be equal but "
        "obs/rgb, whose difference is measured (PSNR, largest and mean error in 8-bit "
        "levels). Exit 0 when nothing else differs, 1 otherwise.")
    c.add_argument("a", metavar="A.h5")
    c.add_argument("b", metavar="B.h5")
    c.set_defaults(func=_compare)


def _splits(text: str) -> tuple[str, ...]:
    got = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in got if s not in SPLITS]
    if bad or not got:
        raise ValueError(f"--splits: choose from {', '.join(SPLITS)}, got {text!r}")
    return got


def _bar(total: int, desc: str, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", disable=True if quiet else None,
                leave=False)


def _frames_of(path: str, splits: tuple[str, ...]) -> int:
    """Return the frames an export of these splits holds (the progress bar's total)."""
    import h5py

    from gammapilot.sim_harness.lerobot_format import ordered_demos

    with h5py.File(path, "r") as f:
        return sum(int(f["data"][n].attrs["num_samples"]) for _s, n in ordered_demos(f, splits)
                   if n in f["data"])


def _export(args: argparse.Namespace) -> int:
    import os
    import tempfile
    from pathlib import Path

    from gammapilot.sim_harness.lerobot_format import (
        ExportOptions,
        compare_datasets,
        export_lerobot,
        import_lerobot,
    )

    if not Path(args.dataset).is_file():
        raise FileNotFoundError(f"{args.dataset}: dataset file not found")
    splits = _splits(args.splits)
    opts = ExportOptions(vcodec=args.vcodec, crf=args.crf, splits=splits, action=args.action)
    with _bar(_frames_of(args.dataset, splits), "export", args.quiet) as bar:
        s = export_lerobot(args.dataset, args.out, opts, progress=bar.update)
    h5 = os.path.getsize(args.dataset)
    print(f"dataset export: {args.out}: {s.episodes} episodes, {s.frames} frames "
          f"(splits {', '.join(f'{k} {v}' for k, v in s.splits.items())}) in {s.seconds:.1f} s")
    print(f"  size {s.bytes_total / 1e6:.1f} MB ({s.bytes_data / 1e6:.1f} MB parquet, "
          f"{s.bytes_videos / 1e6:.1f} MB video) against the HDF5's {h5 / 1e6:.1f} MB "
          f"({s.bytes_total / h5:.2f} x)")
    if not args.no_check:
        with tempfile.TemporaryDirectory(dir=Path(args.out).parent) as tmp:
            back = Path(tmp) / "back.h5"
            with _bar(s.frames, "check", args.quiet) as bar:
                import_lerobot(args.out, back, progress=bar.update)
            diffs, loss = compare_datasets(args.dataset, back, subset=set(splits) != set(SPLITS))
        _print_loss(loss)
        if diffs:
            for d in diffs[:10]:
                print(f"  differs: {d.path}: {d.detail}", file=sys.stderr)
            print(f"dataset export: the round trip differs in {len(diffs)} place(s) besides "
                  "the camera's images", file=sys.stderr)
            return 1
        print("  round trip: every other array and attribute equal")
    return 0


def _print_loss(loss: dict[str, float]) -> None:
    print(f"  camera images through the codec: PSNR {loss['psnr_db']:.1f} dB, mean error "
          f"{loss['mean_abs']:.2f} and largest {loss['max_abs']:.0f} of 255 levels")


def _import(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from gammapilot.sim_harness.lerobot_format import import_lerobot

    info = Path(args.folder) / "meta" / "info.json"
    total = json.loads(info.read_text()).get("total_frames", 0) if info.is_file() else 0
    with _bar(total, "import", args.quiet) as bar:
        counts = import_lerobot(args.folder, args.out, progress=bar.update)
    print(f"dataset import: {args.out}: "
          + ", ".join(f"{n} {s}" for s, n in counts.items() if n))
    return 0


def _compare(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gammapilot.sim_harness.lerobot_format import compare_datasets

    for p in (args.a, args.b):
        if not Path(p).is_file():
            raise FileNotFoundError(f"{p}: dataset file not found")
    diffs, loss = compare_datasets(args.a, args.b)
    _print_loss(loss)
    for d in diffs:
        print(f"differs: {d.path}: {d.detail}")
    print("every other array and attribute equal" if not diffs
          else f"{len(diffs)} difference(s) besides the camera's images")
    return 1 if diffs else 0
