#!/usr/bin/env bash
# LeRobot's own venv, for tests/test_lerobot_reader.py: lerobot 0.4.4's dataset reader and its
# training script, offline, on the CPU. Apart from the project's .venv because LeRobot pins
# torch < 2.11 and torchvision; here the torch 2.14.1 and torchvision 0.29.1 this machine holds
# on disk (a CUDA build, about 5.5 GB in the venv, no download), lerobot without its robot,
# logging and GPU dependencies, and only what lerobot.datasets and lerobot_train import.
# `make test` runs this once (VENV/.installed).
#
#   bash tests/lerobot/build-venv.sh [VENV]      # default .venv-lerobot
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
VENV="${1:-.venv-lerobot}"
PY="${PYTHON:-python3}"
rm -rf "$VENV"
"$PY" -m venv "$VENV"
PIP=("$VENV/bin/pip" --disable-pip-version-check -q)
C=(-c "$HERE/constraints.txt")
"${PIP[@]}" install "${C[@]}" torch torchvision
"${PIP[@]}" install "${C[@]}" --no-deps lerobot
"${PIP[@]}" install "${C[@]}" datasets huggingface-hub accelerate av packaging pandas pyarrow \
  numpy pillow setuptools einops jsonlines draccus deepdiff imageio imageio-ffmpeg termcolor
# ... and what its training script imports beyond the datasets (motors, the policy factory)
"${PIP[@]}" install "${C[@]}" pyserial diffusers gymnasium
"$VENV/bin/python" -c "import lerobot.datasets.lerobot_dataset, lerobot.scripts.lerobot_train"
touch "$VENV/.installed"
