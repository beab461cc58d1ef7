"""Join a raster policy and a count-aware policy into one stateless ONNX graph, gated per tick:
the count-aware policy's delta, std and done where the raster policy's done is >= GATE on this
tick's observation, else the raster policy's delta and std and done 0. Served as any model (the
count-aware policy's inputs and spec: wire protocol 3).

    .venv/bin/python studies/gated_composite.py models/scan-v1.onnx runs/scan-count/model.onnx \\
        --gate 0.5 --out runs/scan-count/gated.onnx
    gammapilot closed-loop --stream valid --refine gain --episodes 60 --no-references \\
        --model gated=runs/scan-count/gated.onnx:done:policy:0.2 --out runs/scan-count/gated

Both graphs run every tick (onnx.compose prefixes their names; the shared inputs feed both).
The output is checked against the two models run apart on random observations with the gate
open and shut.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import onnx
from onnx import TensorProto, compose, helper

from gammapilot.common.atomic import atomic_write_bytes


def gated(raster: onnx.ModelProto, refine: onnx.ModelProto, gate: float) -> onnx.ModelProto:
    """Return the gated graph of the two models (refine's inputs, outputs and metadata)."""
    r, c = compose.add_prefix(raster, "raster/"), compose.add_prefix(refine, "refine/")
    nodes = [helper.make_node("Identity", [i.name.split("/", 1)[1]], [i.name])
             for m in (r, c) for i in m.graph.input]
    nodes += list(r.graph.node) + list(c.graph.node)
    init = list(r.graph.initializer) + list(c.graph.initializer) + [
        helper.make_tensor("gate/threshold", TensorProto.FLOAT, [], [gate]),
        helper.make_tensor("gate/zero", TensorProto.FLOAT, [], [0.0]),
        helper.make_tensor("gate/axis", TensorProto.INT64, [1], [1])]
    nodes += [
        helper.make_node("GreaterOrEqual", ["raster/done", "gate/threshold"], ["gate/open"]),
        helper.make_node("Unsqueeze", ["gate/open", "gate/axis"], ["gate/open_b7"]),
        helper.make_node("Where", ["gate/open_b7", "refine/delta", "raster/delta"], ["delta"]),
        helper.make_node("Where", ["gate/open_b7", "refine/std", "raster/std"], ["std"]),
        helper.make_node("Where", ["gate/open", "refine/done", "gate/zero"], ["done"])]
    outputs = {o.name: o for o in refine.graph.output}
    graph = helper.make_graph(nodes, "gated", list(refine.graph.input),
                              [outputs[k] for k in ("delta", "std", "done")], init,
                              value_info=list(r.graph.value_info) + list(c.graph.value_info))
    model = helper.make_model(graph, opset_imports=refine.opset_import,
                              ir_version=refine.ir_version)
    for p in refine.metadata_props:
        model.metadata_props.add(key=p.key, value=p.value)
    onnx.checker.check_model(model, full_check=True)
    return model


def check(raster_path: str, refine_path: str, model: onnx.ModelProto, gate: float) -> float:
    """Return the largest difference between the gated graph and the two models run apart."""
    import onnxruntime as ort

    def session(path_or_bytes):
        return ort.InferenceSession(path_or_bytes, providers=["CPUExecutionProvider"])

    rs, cs = session(raster_path), session(refine_path)
    gs = session(model.SerializeToString())
    rng = np.random.default_rng(0)
    b = 4
    # the sizes are the count-aware model's inputs (the batch axis named, the rest fixed)
    shape = {i.name: [b, *i.shape[1:]] for i in gs.get_inputs()}
    h, w = shape["depth"][1:]
    pose = np.tile(np.array([0, 0, 0.12, 1, 0, 0, 0], np.float32), (b, 1))
    feed = {"rgb": rng.integers(0, 255, (b, h, w, 3), dtype=np.uint8),
            "depth": rng.uniform(0.12, 0.2, (b, h, w)).astype(np.float32),
            "mask": (rng.uniform(size=(b, h, w)) > 0.5).astype(np.uint8), "pose": pose,
            "history": np.repeat(pose[:, None], shape["history"][1], axis=1),
            "count_rate": rng.uniform(0, 500, shape["count_rate"]).astype(np.float32)}

    def run(s):
        return s.run(None, {i.name: feed[i.name] for i in s.get_inputs()})

    (rd, _, rdone), (cd, _, cdone), (gd, _, gdone) = run(rs), run(cs), run(gs)
    on = rdone >= gate
    return float(max(np.abs(np.where(on[:, None], cd, rd) - gd).max(),
                     np.abs(np.where(on, cdone, 0.0) - gdone).max()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("raster", help="the raster policy's ONNX (e.g. models/scan-v1.onnx)")
    ap.add_argument("refine", help="the count-aware policy's ONNX")
    ap.add_argument("--gate", type=float, default=0.5,
                    help="the raster policy's done from which the count-aware one drives")
    ap.add_argument("--out", required=True, help="the gated ONNX to write")
    args = ap.parse_args()
    raster, refine = onnx.load(args.raster), onnx.load(args.refine)
    model = gated(raster, refine, args.gate)
    diff = check(args.raster, args.refine, model, args.gate)
    # with the gate open on every sample (0) the count-aware branch is checked too
    diff = max(diff, check(args.raster, args.refine, gated(raster, refine, 0.0), 0.0))
    atomic_write_bytes(args.out, model.SerializeToString())
    print(f"{args.out}: {len(model.graph.node)} nodes, max difference to the models apart "
          f"{diff:.3g}")
    return 0 if diff <= 1e-5 else 1


if __name__ == "__main__":
    sys.exit(main())
