"""The ONNX policy as the service runs it: one onnxruntime session, its interface checked once.

The model interface (docs/service.md): inputs rgb uint8 [B,H,W,3], depth float32 [B,H,W],
mask uint8 [B,H,W], pose float32 [B,7], with scan memory (spec history_length L > 0) history
float32 [B,L,7], and for a model that reads the probe's counts (spec count_input) count_rate
float32 [B,L] [counts/s] - exactly the spec's `obs_keys`; outputs delta and std float32 [B,7],
and with a learned stop (spec stop_output) done float32 [B]; metadata "gammapilot.spec"
(PolicySpec JSON) and "gammapilot.model_version".
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from gammapilot.contract.spec import COUNT_KEY, DONE_KEY, HISTORY_KEY, PolicySpec

_ORT_TYPES = {"rgb": "tensor(uint8)", "depth": "tensor(float)", "mask": "tensor(uint8)",
              "pose": "tensor(float)", HISTORY_KEY: "tensor(float)", COUNT_KEY: "tensor(float)"}
META_SPEC = "gammapilot.spec"
META_VERSION = "gammapilot.model_version"


# onnxruntime's own warnings are plain text on stderr; keep the service's log JSON-only.
ort.set_default_logger_severity(3)


class ModelLoadError(RuntimeError):
    """The model file is missing, unreadable, or does not have the policy interface."""


def _file_version(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:12]


def _dims_match(declared: list[Any], expected: tuple[int, ...]) -> bool:
    """Tell whether declared dims after the batch axis equal `expected` (symbolic dims pass)."""
    if len(declared) != len(expected) + 1:
        return False
    pairs = zip(declared[1:], expected, strict=True)
    return all(not isinstance(d, int) or d == e for d, e in pairs)


class PolicyModel:
    """An onnxruntime session for a gammapilot policy; `run` is thread-safe.

    Raises ModelLoadError with one clear sentence when the file or its interface is wrong.

    Args:
        path: The .onnx file.
        intra_threads: onnxruntime's intra-op threads (0: onnxruntime's default).
        inter_threads: onnxruntime's inter-op threads.
        spin: Let the intra-op threads spin between runs (for cores of the service's own).
    """

    def __init__(self, path: str | Path, intra_threads: int = 0, inter_threads: int = 1,
                 spin: bool = False) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise ModelLoadError(
                f"model file {self.path} is a folder; give the .onnx file (`gammapilot export "
                "--out`)"
            )
        if not self.path.is_file():
            raise ModelLoadError(f"model file {self.path} does not exist")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(intra_threads)
        opts.inter_op_num_threads = int(inter_threads)
        # onnxruntime's intra-op threads spin between runs by default: on cores the service
        # shares (the closed loop's harness beside it) that burned 20 ms of CPU a tick, 4x the
        # model's own, and slowed the tick by a fifth
        # (docs/results/2026-12-closed-loop-tick-rate.md); spin=True for cores
        # of its own
        opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
        opts.log_severity_level = 3  # onnxruntime's own warnings would break the JSON log lines
        try:
            self.session = ort.InferenceSession(
                str(self.path), sess_options=opts, providers=["CPUExecutionProvider"]
            )
        except Exception as e:  # onnxruntime raises its own Fail/InvalidProtobuf types
            first = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
            raise ModelLoadError(
                f"model file {self.path} is not a loadable ONNX model: {first}"
            ) from None
        self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        self.spec = self._read_spec()
        self.model_version = self.metadata.get(META_VERSION) or _file_version(self.path)
        self._check_interface()

    def _read_spec(self) -> PolicySpec:
        raw = self.metadata.get(META_SPEC)
        if raw is None:
            raise ModelLoadError(
                f"model {self.path} has no '{META_SPEC}' metadata; export it with gammapilot export"
            )
        try:
            return PolicySpec.from_dict(json.loads(raw))
        except (ValueError, TypeError) as e:
            raise ModelLoadError(
                f"model {self.path}: '{META_SPEC}' metadata is invalid: {e}"
            ) from None

    def _check_interface(self) -> None:
        spec = self.spec
        shapes = spec.obs_shapes()
        inputs = {i.name: i for i in self.session.get_inputs()}
        if set(inputs) != set(spec.obs_keys):
            memory = (f"history_length {spec.history_length}: with scan memory"
                      if spec.history_length else "history_length 0: no scan memory")
            memory += (", count_input: reads count_rate" if spec.count_input
                       else ", no count_input")
            raise ModelLoadError(
                f"model {self.path} inputs are {sorted(inputs)}, expected "
                f"{sorted(spec.obs_keys)} (its '{META_SPEC}' metadata says {memory})"
            )
        for key in spec.obs_keys:
            node = inputs[key]
            if node.type != _ORT_TYPES[key]:
                raise ModelLoadError(
                    f"model {self.path} input '{key}' is {node.type}, expected {_ORT_TYPES[key]}"
                )
            if not _dims_match(list(node.shape), shapes[key]):
                raise ModelLoadError(
                    f"model {self.path} input '{key}' has shape {node.shape}, expected "
                    f"[B, {', '.join(map(str, shapes[key]))}] (from its '{META_SPEC}' metadata)"
                )
        outputs = {o.name: o for o in self.session.get_outputs()}
        for key in spec.action_keys:
            node = outputs.get(key)
            if node is None:
                why = f" (its '{META_SPEC}' metadata says stop_output)" if key == DONE_KEY else ""
                raise ModelLoadError(f"model {self.path} has no output '{key}'{why}")
            per_sample, shown = ((), "[B]") if key == DONE_KEY else ((7,), "[B, 7]")
            if node.type != "tensor(float)" or not _dims_match(list(node.shape), per_sample):
                raise ModelLoadError(
                    f"model {self.path} output '{key}' is {node.type} {node.shape}, "
                    f"expected float {shown}"
                )

    def run(
        self, obs: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Run the model on a batched, validated observation.

        done is None for a model without a learned stop (spec stop_output false).

        Args:
            obs: rgb uint8 [B, H, W, 3], depth float32 [B, H, W] [m], mask uint8 [B, H, W], pose
                float32 [B, 7] (position [m], camera frame), history float32 [B, L, 7] with
                scan memory, and count_rate float32 [B, L] [counts/s] with count input.

        Returns:
            (delta [B, 7], std [B, 7], done [B] or None), float32; delta's translation in [m].
        """
        keys = self.spec.action_keys
        out = self.session.run(list(keys), {k: obs[k] for k in self.spec.obs_keys})
        delta, std = out[0], out[1]
        done = out[2] if len(keys) > 2 else None
        return delta, std, done

    def card(self) -> dict[str, Any]:
        """Return the static part of the model card: file, version, spec, ONNX metadata, I/O."""
        meta = self.session.get_modelmeta()
        return {
            "model_file": self.path.name,
            "model_version": self.model_version,
            "spec": self.spec.to_dict(),
            "metadata": self.metadata,
            "producer": meta.producer_name,
            "graph": meta.graph_name,
            "inputs": {i.name: {"type": i.type, "shape": i.shape}
                       for i in self.session.get_inputs()},
            "outputs": {o.name: {"type": o.type, "shape": o.shape}
                        for o in self.session.get_outputs()},
            "onnxruntime": ort.__version__,
        }
