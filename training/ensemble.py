"""Several trained runs as one ensemble: the mean of their predictions, one ONNX graph.

Made by `gammapilot export RUN RUN ...`.

`GammaEnsemble` trains its members together; this puts together members trained apart (other
seeds, other stop labels), the deep-ensemble recipe. Members must be the same network reading
the same inputs the same way: their policy configs may differ only in what shapes the loss and
the labels (LOSS_ONLY), and they must share the spec and the normalisation (the same training
data). Everything else is refused by name.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from gammapilot.training.checkpoint import CheckpointError, load_policy
from gammapilot.training.configuration_gamma import ExperimentConfig
from gammapilot.training.modeling_gamma import GammaEnsemble, GammaPolicy

# GammaPolicyConfig fields that change only the training loss or its labels: members may differ
# in these (the ensemble's config keeps the first member's values; state["members"] has each)
LOSS_ONLY = ("huber_weight", "huber_delta", "nll_weight", "quat_norm_weight", "stop_weight",
             "stop_within_m", "stop_label")


def _differences(first: dict[str, Any], other: dict[str, Any]) -> list[str]:
    keys = sorted(set(first) | set(other))
    return [k for k in keys if first.get(k) != other.get(k)]


def ensemble_of(paths: list[str | Path]) -> tuple[GammaEnsemble, dict[str, Any]]:
    """Combine the runs (or checkpoint folders) at `paths` into one GammaEnsemble (eval mode).

    Also returns the state its export reads: the first member's, with ensemble_size set, the
    config's hash recomputed and `members` (each run's checkpoint, config hash and loss-only
    settings). CheckpointError names the member and the field where they cannot be combined.
    """
    if len(paths) < 2:
        raise CheckpointError(f"an ensemble needs at least 2 runs, got {len(paths)}")
    loaded = [load_policy(p) for p in paths]
    first_model, first = loaded[0]
    for (model, _), path in zip(loaded, paths, strict=True):
        if not isinstance(model, GammaPolicy):
            raise CheckpointError(f"{path}: is itself an ensemble; give its members' runs, or "
                                  "export it alone")
    pc0 = first["config"]["policy"]
    for (_, state), path in zip(loaded[1:], paths[1:], strict=True):
        bad = [k for k in _differences(pc0, state["config"]["policy"])
               if k not in LOSS_ONLY]
        if bad:
            raise CheckpointError(f"{path}: its network differs from {paths[0]}'s in "
                                  f"policy.{', policy.'.join(bad)}; members may differ only in "
                                  f"{', '.join(LOSS_ONLY)}")
        if state["spec"] != first["spec"]:
            diff = _differences(first["spec"], state["spec"])
            raise CheckpointError(f"{path}: its spec differs from {paths[0]}'s in "
                                  f"{', '.join(diff)}")
        for key, ref in first["normalization"].items():
            mine = state["normalization"].get(key)
            if mine is None or not np.allclose(np.asarray(mine), np.asarray(ref), rtol=1e-6,
                                               atol=1e-9):
                raise CheckpointError(f"{path}: its normalisation {key} differs from "
                                      f"{paths[0]}'s (trained on other data)")
    config = dataclasses.replace(first_model.config, ensemble_size=len(loaded))
    ensemble = GammaEnsemble(config)
    members = [model.state_dict() for model, _ in loaded]
    merged = {}
    for name in ensemble.state_dict():
        if name.startswith("members."):
            i, _, rest = name[len("members."):].partition(".")
            merged[name] = members[int(i)][rest]
        else:
            merged[name] = members[0][name]  # the shared buffers: statistics and camera
    ensemble.load_state_dict(merged, strict=True)
    ensemble.eval()

    state = json.loads(json.dumps({k: v for k, v in first.items()
                                   if k not in ("optimizer_param_groups", "scheduler")}))
    state["config"]["policy"]["ensemble_size"] = len(loaded)
    state["config_sha256"] = ExperimentConfig.from_dict(state["config"]).sha256()
    state["members"] = [
        {"checkpoint": s["checkpoint_dir"], "config_sha256": s["config_sha256"],
         "epoch": s.get("epoch"),
         **{k: s["config"]["policy"].get(k) for k in LOSS_ONLY}}
        for _, s in loaded
    ]
    return ensemble, state
