"""The refine benchmarks: bad settings end them with the setting named, and a one-episode run
prints the comparison table with the count-aware expert's row."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)


@pytest.mark.parametrize("script, args, message", [
    ("bench_refine.py", ["--near-standoff-cm", "0.5"],
     "refine settings: near_standoff_m: at least the safety filter's 0.01 m"),
    ("bench_physics_limit.py", ["--search-passes", "-1"], "search_passes"),
    ("bench_physics_limit.py", ["--split-mm", "-1"], "--split-mm: must be >= 0"),
])
def test_bad_refine_settings_end_the_benchmark_with_the_setting_named(script, args, message):
    r = run(script, "--episodes", "1", *args)
    assert r.returncode != 0 and message in r.stderr, r.stderr[-2000:]


def test_one_episode_prints_the_raster_and_the_count_aware_rows():
    r = run("bench_refine.py", "--episodes", "1", "--moves", "none", "gain", "--split-mm", "15")
    assert r.returncode == 0, r.stderr[-2000:]
    rows = [line for line in r.stdout.splitlines() if line.startswith(("| none", "| gain"))]
    assert len(rows) == 2, r.stdout
    assert "'gain_options': ('near',)" in r.stdout and "split 15 mm" in r.stdout


def test_the_false_positives_are_listed_with_where_they_lie():
    # the raster alone on the first 12 validation episodes: two false positives
    r = run("bench_refine.py", "--stream", "valid", "--episodes", "12", "--moves", "none",
            "--false-positives")
    assert r.returncode == 0, r.stderr[-2000:]
    table = next(line for line in r.stdout.splitlines() if line.startswith("| none"))
    fp_per_episode = float(table.split("|")[4])
    listed = [line for line in r.stdout.splitlines() if line.startswith("  2 ln LR")]
    head = next(line for line in r.stdout.splitlines() if line.startswith("none: "))
    assert len(listed) >= 1
    assert int(head.split()[1]) == len(listed) == round(12 * fp_per_episode)
    assert all("injection " in line and "nearest node " in line for line in listed)


def test_the_physics_limit_prints_each_shapes_time_against_its_raster():
    r = run("bench_physics_limit.py", "--stream", "valid", "--episodes", "2", "--depths-cm", "1",
            "--activities-mbq", "2", "--moves", "none", "gain")
    assert r.returncode == 0, r.stderr[-2000:]
    shapes = [line for line in r.stdout.splitlines() if line.startswith(("one line:", ">= 2"))]
    assert shapes, r.stdout
    ratios = [float(line.split("median ")[-1].split(" x")[0]) for line in shapes]
    within = [float(line.split("raster, ")[1].split(" %")[0]) for line in shapes]
    half = len(shapes) // 2  # the raster's lines first, then the count-aware expert's
    assert ratios[:half] == [1.0] * half and within[:half] == [100.0] * half
    assert all(x > 1.0 for x in ratios[half:]), shapes  # the passes take their time


def test_the_posterior_benchmark_prints_its_verdicts_and_cost_per_tick():
    r = run("bench_posterior.py", "--episodes", "4")
    assert r.returncode == 0, r.stderr[-2000:]
    rows = [line.split("|") for line in r.stdout.splitlines()
            if line.startswith(("| a detectable", "| only", "| no node"))]
    assert sum(int(row[2]) for row in rows) == 4
    detectable = next(row for row in rows if row[1].strip() == "a detectable node")
    assert detectable[3].strip() == "100 %"  # the first held-out episodes' nodes: all seen
    cost = next(line for line in r.stdout.splitlines() if line.startswith("hypotheses"))
    assert float(cost.split("median ")[-1].split(" ms")[0]) > 0
    assert run("bench_posterior.py", "--episodes", "0").returncode != 0
