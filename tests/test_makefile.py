"""`make demo` honours its sizes: a changed DEMO_* variable rebuilds what depends on it and only
that, saying so. The steps are played by a stand-in `gammapilot` that records its arguments and
writes the files the real one would (the real steps take minutes)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FAKE = r"""#!/bin/sh
echo "$*" >> "$FAKE_LOG"
cmd=$1; shift
out=; prev=
for a in "$@"; do [ "$prev" = "--out" ] && out=$a; prev=$a; done
case $cmd in
  scene|generate|export) mkdir -p "$(dirname "$out")"; echo x > "$out";;
  train) mkdir -p "$out/checkpoints"; echo '{}' > "$out/checkpoints/last.json";;
  evaluate) mkdir -p "$1/eval"; echo '{}' > "$1/eval/eval.json";;
  dagger) mkdir -p "$out"; echo '{}' > "$out/dagger.json";;
  serve) exec sleep 60;;
esac
exit 0
"""

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")


@pytest.fixture
def demo(tmp_path):
    """run(**sizes) -> (make's output, the stand-in's calls by command name)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "gammapilot").write_text(FAKE)
    (bin_dir / "gammapilot").chmod(0o755)
    for name in ("pyproject.toml", "constraints.txt", "stamp"):  # the venv counts as built
        (tmp_path / name).write_text("")
    os.utime(tmp_path / "stamp", ns=(2**62, 2**62))
    log = tmp_path / "calls.log"

    def run(**sizes: int) -> tuple[str, dict[str, list[str]]]:
        log.write_text("")
        args = [f"DEMO_{k.upper()}={v}" for k, v in sizes.items()]
        proc = subprocess.run(
            ["make", "--no-print-directory", "-f", str(ROOT / "Makefile"), "demo",
             f"BIN={bin_dir}", f"STAMP={tmp_path / 'stamp'}", *args],
            cwd=tmp_path, env={**os.environ, "FAKE_LOG": str(log)}, capture_output=True,
            text=True, timeout=120)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        calls: dict[str, list[str]] = {}
        for line in log.read_text().splitlines():
            calls.setdefault(line.split()[0], []).append(line)
        return proc.stdout, calls

    return run


SMALL = {"demos": 6, "epochs": 1, "episodes": 1, "dagger_episodes": 2}
BUILT = ["generate", "train", "evaluate", "dagger", "export"]


def test_a_second_demo_reuses_everything_and_says_so(demo):
    _, calls = demo(**SMALL)
    assert [c for c in BUILT if c in calls] == BUILT
    out, calls = demo(**SMALL)
    assert [c for c in BUILT if c in calls] == []
    assert "closed-loop" in calls
    assert "--shipped" in calls["closed-loop"][0]
    assert ("make demo: rebuilt: nothing; reused: runs/demo/demos.h5 "
            "runs/demo/train/eval/eval.json runs/demo/dagger/dagger.json "
            "runs/demo/policy.onnx") in out


def test_more_demonstrations_and_epochs_rebuild_the_dataset_and_train_afresh(demo):
    demo(**SMALL)
    out, calls = demo(**{**SMALL, "demos": 8, "epochs": 2})
    assert [c for c in BUILT if c in calls] == BUILT
    assert "--n-demos 8" in calls["generate"][0]
    (train,) = calls["train"]
    assert "--epochs 2" in train and "--resume" not in train
    assert ("make demo: DEMO_DEMOS=8 (built with 6): rebuilding runs/demo/demos.h5 and what "
            "follows from it") in out
    assert "make demo: DEMO_EPOCHS=2 (built with 1): rebuilding runs/demo/train" in out
    assert "make demo: rebuilt: runs/demo/demos.h5 runs/demo/train/eval/eval.json" in out


def test_a_dagger_size_rebuilds_only_dagger_and_export(demo):
    demo(**SMALL)
    out, calls = demo(**{**SMALL, "dagger_episodes": 3})
    assert [c for c in BUILT if c in calls] == ["dagger", "export"]
    assert "--episodes 3" in calls["dagger"][0]
    assert ("make demo: rebuilt: runs/demo/dagger/dagger.json runs/demo/policy.onnx; "
            "reused: runs/demo/demos.h5 runs/demo/train/eval/eval.json") in out
    assert "DEMO_DAGGER_EPISODES=3 (built with 2): rebuilding runs/demo/dagger" in out


def test_an_unfinished_training_of_the_same_inputs_is_resumed(demo, tmp_path):
    demo(**SMALL)
    (tmp_path / "runs/demo/train/eval/eval.json").unlink()  # killed after a checkpoint
    out, calls = demo(**SMALL)
    assert "--resume" in calls["train"][0]
    assert "make demo: resuming the unfinished run in runs/demo/train" in out
    assert "generate" not in calls
