"""Export a checkpoint to the ONNX model the service runs, and check it against PyTorch.

The graph takes exactly the wire observation -- rgb uint8 [B, H, W, 3] (R, G, B), depth float32
[B, H, W] metres, mask uint8 [B, H, W], pose float32 [B, 7] camera frame, and for a policy with
scan memory history float32 [B, L, 7] -- and returns delta float32 [B, 7] (metres / quaternion
units), std float32 [B, 7], and for a policy with a learned stop done float32 [B]. Pooling to
the network input size, the drawing of the history and all normalisation are inside the graph.
Exported with the torch dynamo exporter.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import importlib.metadata
import json
import logging
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch

from gammapilot.common.atomic import atomic_path
from gammapilot.contract.pose import POSE_LAYOUT
from gammapilot.contract.spec import PolicySpec
from gammapilot.training.checkpoint import MODEL_FILE, load_policy
from gammapilot.training.ensemble import ensemble_of
from gammapilot.training.modeling_gamma import ObservationPolicy, Policy

OPSET = 18
PARITY_TOL_M = 1e-4
PARITY_TOL_DONE = 1e-4  # probability


class ExportError(RuntimeError):
    """The exported graph is invalid or disagrees with PyTorch."""


def model_version(checkpoint_dir: str | Path, members: list[str | Path] | None = None) -> str:
    """Return the first 12 hex digits of the SHA-256 of the weights file.

    For an ensemble put together from several runs (`members`: their checkpoint folders), of
    their files' digests in order.
    """
    if members:
        digests = b"".join(hashlib.sha256((Path(m) / MODEL_FILE).read_bytes()).digest()
                           for m in members)
        return hashlib.sha256(digests).hexdigest()[:12]
    return hashlib.sha256((Path(checkpoint_dir) / MODEL_FILE).read_bytes()).hexdigest()[:12]


def example_inputs(spec: PolicySpec, batch: int = 2, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Random wire inputs in `spec.obs_keys` order.

    history: the pose plus small offsets; count_rate: a background of a few hundred counts/s
    with a node's thousands here and there.
    """
    rng = np.random.default_rng(seed)
    h, w = spec.height, spec.width
    q = rng.normal(size=(batch, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pose = np.concatenate([rng.normal(0, 0.02, (batch, 3)), q], 1).astype(np.float32)
    out = [
        torch.from_numpy(rng.integers(0, 256, (batch, h, w, 3), dtype=np.uint8)),
        torch.from_numpy((0.1 + 0.05 * rng.random((batch, h, w))).astype(np.float32)),
        torch.from_numpy(rng.integers(0, 2, (batch, h, w), dtype=np.uint8)),
        torch.from_numpy(pose),
    ]
    if spec.history_length:
        hist = np.repeat(pose[:, None], spec.history_length, axis=1)
        hist[:, :, :3] += rng.normal(0, 0.01, (batch, spec.history_length, 3))
        out.append(torch.from_numpy(hist.astype(np.float32)))
    if spec.count_input:
        rate = rng.uniform(50.0, 500.0, (batch, spec.history_length))
        rate *= np.where(rng.random(rate.shape) < 0.2, 20.0, 1.0)
        out.append(torch.from_numpy(rate.astype(np.float32)))
    return tuple(out)


def served_spec(model: Policy, spec: PolicySpec) -> PolicySpec:
    """Return the checkpoint's spec completed from the policy itself.

    Memory, stop and the camera K its probe channels project with (checkpoints from before
    these fields lack them).
    """
    c = model.config
    K = (model.probe.camera_K((spec.height, spec.width)).round(9).tolist()
         if model.probe is not None else None)
    return dataclasses.replace(spec, **c.spec_fields(), camera_K=K)


def export_model(
    model: Policy, spec: PolicySpec, target: str | Path, metadata: dict[str, str]
) -> onnx.ModelProto:
    """Export the wire-interface graph of `model` to `target` (atomically); return the proto.

    The graph's encoder stems take zero channels up to a multiple of 8 (`pad_stem`: the same
    values, a faster convolution in onnxruntime); `model` itself is left as it is.
    """
    model = copy.deepcopy(model)
    for encoder in model.encoders():
        encoder.pad_stem()
    wrapper = ObservationPolicy(model).eval()
    batch = torch.export.Dim("batch", min=1, max=4096)
    args = example_inputs(spec)
    # The exporter warns about torchvision ops it cannot register (torchvision is not used
    # here) and about deprecated pytree internals: noise for the user, not a problem.
    logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        warnings.simplefilter("ignore", UserWarning)
        program = torch.onnx.export(
            wrapper, args, dynamo=True, opset_version=OPSET, input_names=list(spec.obs_keys),
            output_names=list(spec.action_keys),
            dynamic_shapes=tuple({0: batch} for _ in spec.obs_keys),
            optimize=True, verbose=False,
        )
    proto = program.model_proto
    for k, v in metadata.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    try:
        onnx.checker.check_model(proto, full_check=True)
    except onnx.checker.ValidationError as e:
        raise ExportError(f"exported graph fails onnx.checker: {e}") from e
    with atomic_path(target) as tmp:  # readable by others (the service container's user)
        onnx.save(proto, str(tmp))
    return proto


def ort_session(path: str | Path, threads: int = 2):
    """Open an onnxruntime CPU session on `path` with `threads` intra-op threads."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def _keys(model: Policy) -> PolicySpec:
    """Return a spec whose obs_keys / action_keys are the policy's graph inputs / outputs."""
    return PolicySpec(**model.config.spec_fields())


@torch.no_grad()
def torch_predict(model: Policy, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, ...]:
    """Run the PyTorch reference on a wire observation batch: delta, std (and done).

    Same preprocessing as the graph; done with a stop head only.
    """
    wrapper = ObservationPolicy(model).eval()
    outs = wrapper(*(torch.from_numpy(np.ascontiguousarray(obs[k]))
                     for k in _keys(model).obs_keys))
    return tuple(o.numpy() for o in outs)


def parity(session: Any, model: Policy, obs: dict[str, np.ndarray]) -> dict[str, float]:
    """Max abs differences onnxruntime vs PyTorch on delta [m], std (and done)."""
    keys = _keys(model)
    ort_out = session.run(list(keys.action_keys), {k: obs[k] for k in keys.obs_keys})
    pt_out = torch_predict(model, obs)
    return {f"{k}_max_abs_diff": float(np.max(np.abs(a - b)))
            for k, a, b in zip(keys.action_keys, ort_out, pt_out, strict=True)}


def resolve_run(path: str | Path) -> Path:
    """Return a run directory or checkpoint folder as given, or a DAgger folder's best run.

    A DAgger folder is one holding dagger.json; its best iteration's run is returned.
    """
    path = Path(path)
    state_file = path / "dagger.json"
    if state_file.is_file():
        best = json.loads(state_file.read_text()).get("best")
        if not best:
            raise ExportError(f"{path}: the DAgger run has not finished (no best iteration)")
        return Path(best["run"])
    return path


def card_dataset(record: dict[str, Any]) -> dict[str, Any]:
    """Return the checkpoint's dataset record as the model card shows it.

    File names and hashes, no paths of the training machine (the card travels with the model,
    to `info` on the wire).
    """
    def name(p: Any) -> str | None:
        return None if p is None else Path(str(p)).name

    out = dict(record)
    out["path"] = name(record.get("path"))
    out["add_train"] = [name(p) for p in record.get("add_train") or []]
    out["init_from"] = name(record.get("init_from"))
    return out


def read_evaluation(eval_json: str | Path | None, ck: Path) -> dict[str, Any] | None:
    """Return the eval.json whose figures go into the card, or None.

    `eval_json` (ExportError naming it when it is missing or no JSON object), else the run's or
    the checkpoint's own when present.
    """
    if eval_json:
        path = Path(eval_json)
        if path.is_dir():
            raise ExportError(f"--eval-json: {path} is a folder, not a JSON file")
        if not path.is_file():
            raise ExportError(f"--eval-json: {path} not found")
    else:
        found = [p for p in (ck.parent.parent / "eval" / "eval.json", ck / "eval" / "eval.json")
                 if p.is_file()]
        if not found:
            return None
        path = found[0]
    try:
        evaluation = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ExportError(f"--eval-json: {path} is not JSON ({e})") from None
    if not isinstance(evaluation, dict):
        raise ExportError(f"--eval-json: {path} holds no JSON object (`gammapilot evaluate` "
                          "writes one)")
    return evaluation


def build_metadata(state: dict[str, Any], ck: Path, spec: PolicySpec,
                   evaluation: dict[str, Any] | None) -> dict[str, str]:
    """Return the ONNX metadata of an export: spec, model version, package and card fields."""
    try:
        pkg = importlib.metadata.version("gammapilot")
    except importlib.metadata.PackageNotFoundError:
        pkg = "0+unknown"
    meta = {
        "gammapilot.spec": spec.to_json(),
        "gammapilot.model_version": model_version(
            ck, [m["checkpoint"] for m in state.get("members", [])]),
        "gammapilot.package_version": pkg,
        "gammapilot.action_horizon": str(spec.action_horizon),
        "gammapilot.image_size": json.dumps([spec.height, spec.width]),
        "gammapilot.units": json.dumps({"position": "m", "depth": "m", "delta": "m / quaternion",
                                        "std": "same as delta"}),
        "gammapilot.pose_layout": json.dumps(list(POSE_LAYOUT)),
        "gammapilot.frame": spec.pose_frame,
        "gammapilot.config": json.dumps(state["config"], sort_keys=True),
        "gammapilot.config_sha256": state["config_sha256"],
        "gammapilot.dataset_sha256": state["dataset"]["sha256"],
        "gammapilot.dataset": json.dumps(card_dataset(state["dataset"]), sort_keys=True),
        "gammapilot.epoch": str(state["epoch"]),
    }
    if "members" in state:  # an ensemble of separately trained runs: each one's identity
        meta["gammapilot.members"] = json.dumps(
            [{**m, "checkpoint": Path(m["checkpoint"]).parent.parent.name} for m in
             state["members"]], sort_keys=True)
    if evaluation is not None:
        keep = {k: evaluation[k] for k in ("model", "zero", "train_mean", "label_mean_abs_dp_cm",
                                           "split", "samples") if k in evaluation}
        meta["gammapilot.evaluation"] = json.dumps(keep, sort_keys=True)
    return meta


def export_checkpoint(
    checkpoint: str | Path | list[str | Path],
    out: str | Path,
    data: str | Path | None = None,
    eval_json: str | Path | None = None,
    samples: int = 16,
    progress: bool = False,
) -> dict[str, Any]:
    """Export a checkpoint (run dir or checkpoint folder) to an ONNX file, parity-checked.

    Returns a summary. A list of several: one ensemble of them, their mean (training.ensemble;
    the card's evaluation only from `eval_json`, no member's own figures stand for the
    ensemble's).

    Parity is checked on `samples` observations of the dataset's test split when `data` (or the
    training file recorded in the checkpoint) exists, else on synthetic observations; raises
    ExportError when delta differs by more than PARITY_TOL_M.
    """
    from tqdm import tqdm

    runs = [checkpoint] if isinstance(checkpoint, (str, Path)) else list(checkpoint)
    if len(runs) == 1:
        model, state = load_policy(resolve_run(runs[0]))
    else:
        model, state = ensemble_of([resolve_run(r) for r in runs])
    ck = Path(state["checkpoint_dir"])
    spec = served_spec(model, PolicySpec.from_dict(state["spec"]))
    evaluation = (read_evaluation(eval_json, ck) if len(runs) == 1 or eval_json else None)
    meta = build_metadata(state, ck, spec, evaluation)
    if model.probe is not None:
        # the probe channels / crop project with this camera: a deployment must use the same
        meta["gammapilot.camera_K"] = json.dumps(
            model.probe.camera_K((spec.height, spec.width)).round(9).tolist()
        )
    # after what fails fast, so an error line is not glued to a bar; off when not a terminal
    with tqdm(total=3, desc="export", disable=None if progress else True, leave=False) as bar:
        result = _export_and_compare(model, spec, out, meta, state, data, samples, bar)
    if not result["delta_max_abs_diff"] <= PARITY_TOL_M:
        raise ExportError(f"onnxruntime and PyTorch differ by {result['delta_max_abs_diff']:.3g} m "
                          f"on delta (tolerance {PARITY_TOL_M} m)")
    if not result.get("done_max_abs_diff", 0.0) <= PARITY_TOL_DONE:
        raise ExportError(f"onnxruntime and PyTorch differ by {result['done_max_abs_diff']:.3g} "
                          f"on done (tolerance {PARITY_TOL_DONE})")
    return {"out": str(out), "model_version": meta["gammapilot.model_version"],
            "opset": OPSET, **result}


def _export_and_compare(model: Policy, spec: PolicySpec, out: str | Path,
                        meta: dict[str, str], state: dict[str, Any], data: str | Path | None,
                        samples: int, bar: Any) -> dict[str, Any]:
    """Write the graph, then check its parity against PyTorch on `samples` observations.

    The observations are of `data`'s (default: the training file's) test split, or synthetic
    ones; returns the parity figures and `parity_samples`, where they came from.
    """
    from gammapilot.training.dataset import read_wire_samples, split_demos

    bar.set_postfix_str("dynamo export + onnx.checker")
    export_model(model, spec, out, meta)
    bar.update()
    bar.set_postfix_str("parity samples")
    data = Path(data) if data else Path(state["dataset"]["path"])
    if data.is_file():
        # the test split; a dataset made without one (generate --splits) gives its valid split
        split = "test" if split_demos(data, "test") else "valid"
        obs = read_wire_samples(data, split, samples, history=(spec.history_length,
                                                               spec.history_stride),
                                counts=spec.count_input)
        source = f"{data} ({split} split)"
    else:
        obs = dict(zip(spec.obs_keys, (t.numpy() for t in example_inputs(spec, samples)),
                       strict=True))
        source = "synthetic observations"
    bar.update()
    bar.set_postfix_str("onnxruntime vs PyTorch")
    result = parity(ort_session(out), model, obs)
    bar.update()
    return {**result, "parity_samples": source}
