"""Where an exported policy graph spends its time: onnxruntime's own profiler over batch-1 runs
of a served model on an observation of its spec, summed by operator type and by node.

    nice -n 5 .venv/bin/python benchmarks/bench_graph_ops.py MODEL.onnx [--runs 30] [--threads 1]

Prints the CPU time per run (time.process_time: robust on a shared machine), the kernels' time
per run, and the top operator types and nodes with their share of the kernels' time (wall
clock inside onnxruntime: on a busy machine every share is inflated alike).
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def observation(spec) -> dict[str, np.ndarray]:
    """A batch-1 observation of the spec: a camera-facing probe 15 cm away, a random image."""
    from gammapilot.contract.spec import example_observation

    obs = example_observation(1, spec.height, spec.width, 0,
                              history_length=spec.history_length)
    pose = np.array([[0.0, 0.0, 0.15, 1.0, 0.0, 0.0, 0.0]], np.float32)
    obs["pose"] = pose
    if spec.history_length:
        obs["history"] = np.repeat(pose[:, None], spec.history_length, axis=1)
    return {k: obs[k] for k in spec.obs_keys}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="an exported policy.onnx")
    ap.add_argument("--runs", type=int, default=30, help="profiled runs (after 5 untimed)")
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    ap.add_argument("--top", type=int, default=12, help="rows of each table")
    args = ap.parse_args()

    import onnxruntime as ort

    from gammapilot.service.model import PolicyModel

    spec = PolicyModel(args.model, args.threads).spec
    feed = observation(spec)
    with tempfile.TemporaryDirectory() as tmp:
        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = args.threads, 1
        so.enable_profiling, so.profile_file_prefix = True, str(Path(tmp) / "ort")
        s = ort.InferenceSession(args.model, so, providers=["CPUExecutionProvider"])
        for _ in range(5):
            s.run(None, feed)
        c0 = time.process_time()
        for _ in range(args.runs):
            s.run(None, feed)
        cpu_ms = 1000 * (time.process_time() - c0) / args.runs
        events = json.loads(Path(s.end_profiling()).read_text())
    by_op, by_node = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            by_op[e["args"]["op_name"]] += e["dur"]
            by_node[e["name"].removesuffix("_kernel_time")] += e["dur"]
    total = sum(by_op.values())
    n = args.runs + 5  # the profiler saw the untimed runs too
    print(f"{Path(args.model).name}: {args.threads} thread(s), CPU {cpu_ms:.2f} ms per run, "
          f"kernels {total / n / 1000:.2f} ms per run (profiled)")
    for title, counter in (("operator", by_op), ("node", by_node)):
        print(f"\n{title:48s} {'ms/run':>8s} {'share':>6s}")
        for k, v in counter.most_common(args.top):
            print(f"{k[:48]:48s} {v / n / 1000:8.3f} {100 * v / total:5.1f}%")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
