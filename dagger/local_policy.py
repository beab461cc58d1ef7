"""The learned policy run in-process with PyTorch, as a client-side scan policy.

DAgger rolls out hundreds of episodes and needs no service for it (the same step, stop and
memory rules as `client.scan_policy.ServicePolicy`, only the model call differs).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from gammapilot.client.scan_policy import Guess, ScanPolicy, ScanPolicyConfig
from gammapilot.contract.spec import PolicySpec
from gammapilot.training.checkpoint import load_policy
from gammapilot.training.modeling_gamma import ObservationPolicy, Policy


class TorchPolicy(ScanPolicy):
    """A checkpoint's policy behind the ScanPolicy interface (eval mode, CPU, batch 1)."""

    name = "learner"

    def __init__(self, model: Policy, spec: PolicySpec,
                 config: ScanPolicyConfig | None = None):
        super().__init__(spec, config)
        self.wrapper = ObservationPolicy(model).eval()

    @classmethod
    def from_checkpoint(cls, path: str | Path, config: ScanPolicyConfig | None = None):
        """Load the best checkpoint of a run directory (or a checkpoint folder)."""
        from gammapilot.export.onnx_export import served_spec

        model, state = load_policy(path)
        return cls(model, served_spec(model, PolicySpec.from_dict(state["spec"])), config)

    @torch.no_grad()
    def predict(self, obs: Mapping[str, np.ndarray]) -> Guess:
        """Return the PyTorch model's answer for one observation."""
        args = [torch.from_numpy(np.ascontiguousarray(obs[k]))[None] for k in self.spec.obs_keys]
        out = self.wrapper(*args)
        done = float(out[2][0]) if len(out) > 2 else None
        return Guess(out[0][0].double().numpy(), out[1][0].double().numpy(), done)
