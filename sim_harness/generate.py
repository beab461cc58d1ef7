"""`gammapilot generate`: demonstrations in parallel, sharded, resumable, merged into one HDF5.

Each demonstration is written to its own file in `<out>.parts/` (atomically, so a killed run
leaves only whole files) and depends only on (seed, index): rerun, and the missing ones are
made; use more workers, and the bytes of content stay the same. Once all are there, they are
merged into `<out>`, with the statistics beside it (`<out stem>.stats.json`) and a picture of a
few demonstrations (`<out stem>.preview.png`).
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gammapilot.common.atomic import atomic_write_text
from gammapilot.sim_harness.collect import GeneratorConfig, collect_demo, root_attrs
from gammapilot.sim_harness.dataset import merge, write_demo_file

PAPER_QUARTILES = {
    "trajectory_length_cm": (2.64, 4.82, 9.12),
    "coverage_area_cm2": (5.01, 7.29, 11.22),
}


def parse_shard(text: str | None) -> tuple[int, int]:
    """'i/n' -> (i, n) with 0 <= i < n; None -> (0, 1)."""
    if text is None:
        return 0, 1
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard: expected i/n such as 0/4, got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"--shard: need 0 <= i < n, got {text!r}")
    return i, n


def parts_dir(out: Path) -> Path:
    """Return the folder the per-demonstration files of `out` are written to."""
    return out.with_name(out.name + ".parts")


def part_path(out: Path, index: int) -> Path:
    """Return the file of demonstration `index` among the parts of `out`."""
    return parts_dir(out) / f"demo_{index:05d}.h5"


_WORKER: dict[str, Any] = {}


def _init_worker(cfg_json: str) -> None:
    _WORKER["cfg"] = GeneratorConfig.from_json(cfg_json)
    _WORKER["cache"] = {}


def _make_one(index: int, out: str) -> dict[str, Any]:
    cfg: GeneratorConfig = _WORKER["cfg"]
    demo, info = collect_demo(index, cfg, _WORKER["cache"])
    write_demo_file(part_path(Path(out), index), demo, root_attrs(cfg), cfg.action_horizon)
    return info


def _info_of_part(path: Path) -> dict[str, Any]:
    import h5py

    with h5py.File(path, "r") as f:
        (name,) = list(f["data"])
        return json.loads(f["data"][name].attrs["demo_config"])


def generate(
    cfg: GeneratorConfig,
    out: str | Path,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    keep_parts: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Make the demonstrations of this shard and merge them into `out`; returns the stats."""
    from tqdm import tqdm

    out = Path(out)
    if workers < 1:
        raise ValueError(f"--workers: must be >= 1, got {workers}")
    i_shard, n_shard = shard
    indices = [i for i in range(cfg.n_demos) if i % n_shard == i_shard and cfg.makes(i)]
    parts = parts_dir(out)
    parts.mkdir(parents=True, exist_ok=True)
    cfg_file = parts / "generator_config.json"
    held = _held_parts(parts)
    if held and cfg_file.exists() and cfg_file.read_text() != cfg.to_json():
        raise ValueError(
            f"{parts} holds {len(held)} demonstrations of another config; remove it or pick "
            "another --out"
        )
    atomic_write_text(cfg_file, cfg.to_json())
    todo = [i for i in indices if not part_path(out, i).exists()]
    bar = tqdm(
        total=len(indices),
        initial=len(indices) - len(todo),
        desc="demonstrations",
        unit="demo",
        disable=None if progress else True,  # None: off when stderr is not a terminal
        file=sys.stderr,
    )
    try:
        if todo and workers == 1:
            _init_worker(cfg.to_json())
            for i in todo:
                _make_one(i, str(out))
                bar.update()
        elif todo:
            ctx = multiprocessing.get_context("spawn")  # pybullet and zenoh do not survive fork
            with cf.ProcessPoolExecutor(
                workers, mp_context=ctx, initializer=_init_worker, initargs=(cfg.to_json(),)
            ) as pool:
                futures = [pool.submit(_make_one, i, str(out)) for i in todo]
                try:
                    for fut in cf.as_completed(futures):
                        fut.result()
                        bar.update()
                except BaseException:
                    # Fail now, not after every queued demonstration has run.
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise
    except BaseException:
        if not _held_parts(parts):  # nothing made that a rerun could reuse: leave no trace
            shutil.rmtree(parts, ignore_errors=True)
        raise
    finally:
        for world in _WORKER.pop("cache", {}).values():
            world.close()
        bar.close()

    files = [part_path(out, i) for i in indices]
    counts = merge(files, out, shard=shard)
    infos = [_info_of_part(p) for p in files]
    stats = statistics(infos)
    stats["splits"] = counts
    stats["shard"] = f"{i_shard}/{n_shard}"
    atomic_write_text(stats_path(out), json.dumps(stats, indent=2, sort_keys=True))
    if not keep_parts:
        shutil.rmtree(parts)
    return stats


def _held_parts(parts: Path) -> list[Path]:
    """Return the demonstration files already in a parts folder."""
    return sorted(parts.glob("demo_*.h5"))


def stats_path(out: Path) -> Path:
    """Return the statistics file written beside the dataset `out`."""
    return out.with_name(out.stem + ".stats.json")


def preview_path(out: Path) -> Path:
    """Return the preview picture written beside the dataset `out`."""
    return out.with_name(out.stem + ".preview.png")


def statistics(infos: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Return quartiles of trajectory length [cm] and coverage area [cm²], and rejection counts.

    The quartiles stand beside the paper's.
    """
    lengths = 100.0 * np.array([i["path_length_m"] for i in infos])
    areas = 1e4 * np.array([i["area_m2"] for i in infos])
    out: dict[str, Any] = {"demonstrations": len(infos)}
    for key, values in (("trajectory_length_cm", lengths), ("coverage_area_cm2", areas)):
        q = np.percentile(values, [25, 50, 75]) if len(values) else np.full(3, np.nan)
        paper = np.array(PAPER_QUARTILES[key])
        out[key] = {
            "ours": [round(float(x), 3) for x in q],
            "paper": list(paper),
            "relative_difference": [round(float(x), 3) for x in q / paper - 1],
        }
    rejected: dict[str, int] = {}
    for info in infos:
        for reason, count in info.get("rejected", {}).items():
            rejected[reason] = rejected.get(reason, 0) + int(count)
    out["rejected"] = rejected
    out["ticks"] = int(sum(i["num_samples"] for i in infos))
    return out


def format_stats(stats: dict[str, Any]) -> str:
    """Format the quartile table a person reads after a run."""
    rows = [(f"{label} {who}", stats[key][who])
            for key, label in (("trajectory_length_cm", "trajectory length [cm]"),
                               ("coverage_area_cm2", "coverage area [cm²]"))
            for who in ("ours", "paper")]
    width = max(len(label) for label, _ in rows)
    lines = [
        f"{stats['demonstrations']} demonstrations, {stats['ticks']} ticks; splits "
        f"{stats.get('splits', {})}; rejected and resampled: {stats['rejected'] or 'none'}",
        f"{'':{width}s}{'25th':>8s}{'median':>8s}{'75th':>8s}",
    ]
    lines += [f"{label:{width}s}" + "".join(f"{v:8.2f}" for v in vals) for label, vals in rows]
    return "\n".join(lines)
