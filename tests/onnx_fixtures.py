"""Small ONNX policies with the service's model interface, built with onnx.helper for tests.

A test fixture, not a policy: delta is a fixed linear function of the pose plus the image means
of rgb, depth and mask (so every output depends on every input), std is a positive constant.
`reference_outputs` computes the same in numpy, so tests can check the service's numbers. The
benchmarks import it too (or take a real exported model with --model).

With a spec that has scan memory (history_length L > 0) the model also takes history
[B, L, 7] and adds H_GAIN * (pose - mean of history over L) to delta: how far the tip moved
from the average of its past poses. With stop_output it also returns done [B] =
sigmoid(DONE_W . (pose - mean history) + DONE_B) (the moved term is 0 without memory).
`reference_done` computes done in numpy.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from gammapilot.contract.spec import PolicySpec

_RNG = np.random.default_rng(1234)
W_POSE = (_RNG.normal(0, 0.1, (7, 7))).astype(np.float32)  # pose [B,7] @ W -> [B,7]
BIAS = np.linspace(-0.01, 0.01, 7, dtype=np.float32)
C_RGB = np.full(7, 0.001, np.float32)  # per-output weight of mean(rgb)/255
C_DEPTH = np.arange(1, 8, dtype=np.float32) * 0.01  # per-output weight of mean depth [m]
C_MASK = np.linspace(0.02, -0.02, 7, dtype=np.float32)  # per-output weight of mask fraction
STD = np.full(7, 0.003, np.float32)
H_GAIN = np.float32(0.5)  # delta += H_GAIN * (pose - mean(history, over L))
DONE_W = np.array([200.0, 0, 0, 0, 0, 0, 0], np.float32)  # done's weight of that moved term
DONE_B = np.float32(0.0)
MODEL_VERSION = "test-fixture-0001"

_ELEM = {np.uint8: TensorProto.UINT8, np.float32: TensorProto.FLOAT}


def _moved(obs: dict[str, np.ndarray]) -> np.ndarray:
    """pose - mean of history over L, [B, 7] (zeros without history)."""
    pose = obs["pose"].reshape(-1, 7).astype(np.float32)
    if "history" not in obs:
        return np.zeros_like(pose)
    hist = obs["history"].reshape(pose.shape[0], -1, 7).astype(np.float32)
    return pose - hist.mean(1)


def reference_outputs(obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """What the fixture model computes, in numpy: (delta [B,7], std [B,7]); the history term
    is included when `obs` has history."""
    pose = obs["pose"].reshape(-1, 7).astype(np.float32)
    b = pose.shape[0]
    m_rgb = obs["rgb"].reshape(b, -1).astype(np.float32).mean(1, keepdims=True) / 255.0
    m_depth = obs["depth"].reshape(b, -1).astype(np.float32).mean(1, keepdims=True)
    m_mask = obs["mask"].reshape(b, -1).astype(np.float32).mean(1, keepdims=True)
    delta = pose @ W_POSE + BIAS + m_rgb * C_RGB + m_depth * C_DEPTH + m_mask * C_MASK
    if "history" in obs:
        delta = delta + H_GAIN * _moved(obs)
    return delta.astype(np.float32), np.broadcast_to(STD, (b, 7)).astype(np.float32)


def reference_done(obs: dict[str, np.ndarray]) -> np.ndarray:
    """The fixture's done [B]: sigmoid(DONE_W . (pose - mean history) + DONE_B)."""
    z = _moved(obs) @ DONE_W + DONE_B
    return (1.0 / (1.0 + np.exp(-z))).astype(np.float32)


def build_policy_model(
    spec: PolicySpec | None = None,
    model_version: str = MODEL_VERSION,
    metadata: dict[str, str] | None = None,
    input_names: tuple[str, ...] = ("rgb", "depth", "mask", "pose"),
    depth_dtype: type = np.float32,
    image_size: tuple[int, int] | None = None,
    extra_ops: int = 0,
    conv_layers: int = 0,
    graph_spec: PolicySpec | None = None,
) -> onnx.ModelProto:
    """The fixture policy as an ONNX model (opset 17, batch axis named "batch").

    The spec's history_length adds the history input, its stop_output the done output.
    `input_names`, `depth_dtype` and `image_size` (H, W declared in the graph) let tests make
    models that break the interface, and so does `graph_spec`: the graph then has the history
    input and done output of `graph_spec` while the metadata keeps `spec`. `metadata`
    replaces the default metadata_props entirely.
    `extra_ops` adds that many 256x256 MatMul+Tanh layers on a branch weighted by zero, so the
    model costs measurable compute while its outputs stay those of `reference_outputs`.
    `conv_layers` does the same with a small CNN on the RGB image (a stride-2 stem to 32
    channels, then that many 3x3 convolutions at half resolution), so the cost grows with batch
    like a real image policy's.
    """
    spec = spec or PolicySpec()
    gspec = graph_spec or spec
    h, w = image_size or spec.image_shape
    names = dict(zip(("rgb", "depth", "mask", "pose"), input_names, strict=True))
    dtypes = {"rgb": np.uint8, "depth": depth_dtype, "mask": np.uint8, "pose": np.float32}
    shapes = {
        "rgb": ["batch", h, w, 3],
        "depth": ["batch", h, w],
        "mask": ["batch", h, w],
        "pose": ["batch", 7],
    }
    inputs = [helper.make_tensor_value_info(names[k], _ELEM[dtypes[k]], shapes[k]) for k in shapes]
    if gspec.history_length:
        inputs.append(helper.make_tensor_value_info(
            "history", TensorProto.FLOAT, ["batch", gspec.history_length, 7]))
    outputs = [
        helper.make_tensor_value_info("delta", TensorProto.FLOAT, ["batch", 7]),
        helper.make_tensor_value_info("std", TensorProto.FLOAT, ["batch", 7]),
    ]
    if gspec.stop_output:
        outputs.append(helper.make_tensor_value_info("done", TensorProto.FLOAT, ["batch"]))
    inits = [
        numpy_helper.from_array(W_POSE, "W_pose"),
        numpy_helper.from_array(BIAS, "bias"),
        numpy_helper.from_array(C_RGB / 255.0, "c_rgb"),
        numpy_helper.from_array(C_DEPTH, "c_depth"),
        numpy_helper.from_array(C_MASK, "c_mask"),
        numpy_helper.from_array(STD[None, :], "std_row"),
    ]
    nodes = []
    terms = []
    for key, axes in (("rgb", [1, 2, 3]), ("depth", [1, 2]), ("mask", [1, 2])):
        src = names[key]
        if dtypes[key] != np.float32:
            nodes.append(helper.make_node("Cast", [src], [f"{key}_f"], to=TensorProto.FLOAT))
            src = f"{key}_f"
        nodes.append(helper.make_node("ReduceMean", [src], [f"{key}_m"], axes=axes, keepdims=0))
        nodes.append(helper.make_node("Unsqueeze", [f"{key}_m", "ax1"], [f"{key}_m1"]))
        nodes.append(helper.make_node("Mul", [f"{key}_m1", f"c_{key}"], [f"{key}_t"]))
        terms.append(f"{key}_t")
    inits.append(numpy_helper.from_array(np.array([1], np.int64), "ax1"))
    nodes.append(helper.make_node("MatMul", [names["pose"], "W_pose"], ["pose_lin"]))
    nodes.append(helper.make_node("Add", ["pose_lin", "bias"], ["acc0"]))
    acc = "acc0"
    for i, t in enumerate(terms):
        nodes.append(helper.make_node("Add", [acc, t], [f"acc{i + 1}"]))
        acc = f"acc{i + 1}"
    if extra_ops:
        # A cost-only branch: k dense 256x256 layers whose result is multiplied by zero, so the
        # outputs stay equal to reference_outputs while each call does measurable work.
        inits.append(
            numpy_helper.from_array((_RNG.normal(0, 0.05, (7, 256))).astype(np.float32), "Wx_in")
        )
        inits.append(
            numpy_helper.from_array((_RNG.normal(0, 0.05, (256, 256))).astype(np.float32), "Wx")
        )
        inits.append(
            numpy_helper.from_array((_RNG.normal(0, 0.05, (256, 7))).astype(np.float32), "Wx_out")
        )
        inits.append(numpy_helper.from_array(np.zeros(1, np.float32), "zero"))
        nodes.append(helper.make_node("MatMul", [names["pose"], "Wx_in"], ["x0"]))
        x = "x0"
        for i in range(extra_ops):
            nodes.append(helper.make_node("MatMul", [x, "Wx"], [f"xm{i}"]))
            nodes.append(helper.make_node("Tanh", [f"xm{i}"], [f"x{i + 1}"]))
            x = f"x{i + 1}"
        nodes.append(helper.make_node("MatMul", [x, "Wx_out"], ["x_out"]))
        nodes.append(helper.make_node("Mul", ["x_out", "zero"], ["x_zero"]))
        nodes.append(helper.make_node("Add", [acc, "x_zero"], ["acc_x"]))
        acc = "acc_x"
    if conv_layers:
        c = 32
        inits.append(
            numpy_helper.from_array(
                _RNG.normal(0, 0.1, (c, 3, 3, 3)).astype(np.float32), "conv_stem"
            )
        )
        inits.append(
            numpy_helper.from_array(_RNG.normal(0, 0.05, (c, c, 3, 3)).astype(np.float32), "conv_w")
        )
        inits.append(
            numpy_helper.from_array(_RNG.normal(0, 0.05, (c, 7)).astype(np.float32), "conv_out")
        )
        inits.append(numpy_helper.from_array(np.zeros(1, np.float32), "conv_zero"))
        nodes.append(helper.make_node("Cast", [names["rgb"]], ["cnn_f"], to=TensorProto.FLOAT))
        nodes.append(helper.make_node("Transpose", ["cnn_f"], ["cnn_nchw"], perm=[0, 3, 1, 2]))
        nodes.append(
            helper.make_node(
                "Conv", ["cnn_nchw", "conv_stem"], ["c0"], strides=[2, 2], pads=[1, 1, 1, 1]
            )
        )
        x = "c0"
        for i in range(conv_layers):
            nodes.append(helper.make_node("Conv", [x, "conv_w"], [f"cc{i}"], pads=[1, 1, 1, 1]))
            nodes.append(helper.make_node("Relu", [f"cc{i}"], [f"c{i + 1}"]))
            x = f"c{i + 1}"
        nodes.append(helper.make_node("ReduceMean", [x], ["cnn_m"], axes=[2, 3], keepdims=0))
        nodes.append(helper.make_node("MatMul", ["cnn_m", "conv_out"], ["cnn_o"]))
        nodes.append(helper.make_node("Mul", ["cnn_o", "conv_zero"], ["cnn_z"]))
        nodes.append(helper.make_node("Add", [acc, "cnn_z"], ["acc_c"]))
        acc = "acc_c"
    if gspec.history_length or gspec.stop_output:
        # moved = pose - mean(history over L), or 0 * pose without memory
        if gspec.history_length:
            nodes.append(helper.make_node("ReduceMean", ["history"], ["hist_m"], axes=[1],
                                          keepdims=0))
            nodes.append(helper.make_node("Sub", [names["pose"], "hist_m"], ["moved"]))
        else:
            nodes.append(helper.make_node("Mul", [names["pose"], "zero_m"], ["moved"]))
            inits.append(numpy_helper.from_array(np.zeros(1, np.float32), "zero_m"))
    if gspec.history_length:
        inits.append(numpy_helper.from_array(np.array([H_GAIN], np.float32), "h_gain"))
        nodes.append(helper.make_node("Mul", ["moved", "h_gain"], ["hist_t"]))
        nodes.append(helper.make_node("Add", [acc, "hist_t"], ["acc_h"]))
        acc = "acc_h"
    if gspec.stop_output:
        inits.append(numpy_helper.from_array(DONE_W[:, None], "done_w"))
        inits.append(numpy_helper.from_array(np.array([DONE_B], np.float32), "done_b"))
        inits.append(numpy_helper.from_array(np.array([1], np.int64), "sq1"))
        nodes.append(helper.make_node("MatMul", ["moved", "done_w"], ["done_z0"]))
        nodes.append(helper.make_node("Add", ["done_z0", "done_b"], ["done_z"]))
        nodes.append(helper.make_node("Sigmoid", ["done_z"], ["done_p"]))
        nodes.append(helper.make_node("Squeeze", ["done_p", "sq1"], ["done"]))
    nodes.append(helper.make_node("Identity", [acc], ["delta"]))
    # std: the constant row broadcast to [B, 7] via 0 * delta + row.
    nodes.append(helper.make_node("Mul", ["delta", "zero_s"], ["delta0"]))
    nodes.append(helper.make_node("Add", ["delta0", "std_row"], ["std"]))
    inits.append(numpy_helper.from_array(np.zeros(1, np.float32), "zero_s"))
    graph = helper.make_graph(nodes, "gammapilot_fixture", inputs, outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = (
        metadata
        if metadata is not None
        else {
            "gammapilot.spec": spec.to_json(),
            "gammapilot.model_version": model_version,
            "gammapilot.package_version": "0.1.0",
            "gammapilot.config": json.dumps({"fixture": True}),
        }
    )
    for k, v in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(model)
    return model


def write_policy_model(path: str | Path, **kwargs) -> Path:
    """Build the fixture model and save it to `path`; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(build_policy_model(**kwargs), str(path))
    return path
