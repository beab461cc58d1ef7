"""Run LeRobot's own training script (lerobot.scripts.lerobot_train) with its own arguments.

In LeRobot's venv (tests/lerobot/build-venv.sh), e.g. ACT on `gammapilot dataset export`'s
folder, offline, on the CPU:

    .venv-lerobot/bin/python tests/lerobot/train_with_lerobot.py \
        --dataset.repo_id=local/probe_scan --dataset.root=runs/data/lerobot \
        --dataset.video_backend=pyav --policy.type=act --policy.device=cpu \
        --policy.push_to_hub=false --policy.pretrained_backbone_weights=null \
        --wandb.enable=false --output_dir=runs/act

The only thing added is read_with_lerobot's torchvision.io.VideoReader over PyAV, which
torchvision 0.29 lacks and LeRobot's pyav video backend opens.
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import read_with_lerobot  # noqa: F401  (the VideoReader, installed on import)

if __name__ == "__main__":
    sys.argv = ["lerobot_train", *sys.argv[1:]]
    runpy.run_module("lerobot.scripts.lerobot_train", run_name="__main__")
