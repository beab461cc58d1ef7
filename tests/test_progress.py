"""Progress bars: drawn only on a terminal, and an error raised while one is drawn starts a
line of its own instead of ending the bar's. (Off when stderr is not a terminal: every case of
tests/test_bad_input.py and every command of tests/test_docs_run.py checks its stderr.)"""

from __future__ import annotations

import fcntl
import os
import pty
import struct
import subprocess
import sys
import termios
from pathlib import Path

import h5py

from tests.synthetic_h5 import write_synthetic

ROOT = Path(__file__).resolve().parents[1]


def _run_on_a_terminal(argv: list[str], cwd: Path) -> tuple[int, bytes]:
    """Run `python -m gammapilot ARGV` with stderr on a pseudo-terminal; (exit code, what the
    terminal received)."""
    master, slave = pty.openpty()
    # a terminal of 24 x 100 (a fresh pty has 0 columns, where tqdm draws nothing)
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    env.pop("GAMMAPILOT_DEBUG", None)
    proc = subprocess.Popen([sys.executable, "-m", "gammapilot", *argv], cwd=cwd, env=env,
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    received = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # EIO: the child closed its end
            break
        if not chunk:
            break
        received += chunk
    os.close(master)
    return proc.wait(timeout=600), received


def test_an_error_inside_a_progress_bar_starts_its_own_line(tmp_path):
    data = write_synthetic(tmp_path / "d.h5", n_demos=12, steps=8, size=32, seed=3)
    with h5py.File(data, "a") as f:  # the last training demonstration lost its depth
        last = sorted(n.decode() for n in f["mask/train"][()])[-1]
        del f[f"data/{last}/obs/depth"]
    rc, received = _run_on_a_terminal(
        ["train", str(data), "--config", "tiny", "--out", str(tmp_path / "r")], tmp_path)
    text = received.decode(errors="replace")
    assert rc == 1, text
    assert "load train:" in text  # the bar was drawn on the terminal
    at = text.index("gammapilot train: error: ")
    assert text[at - 1] in "\r\n", repr(text[max(0, at - 80):at + 20])
    assert "missing dataset" in text[at:]
