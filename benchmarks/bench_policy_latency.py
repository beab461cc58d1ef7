"""Batch-1 latency of the policy per config: PyTorch eager vs onnxruntime (2 threads).

Exports each config's network (random weights: latency does not depend on their values) to a
temporary ONNX file with the production exporter, then times the full wire interface (uint8
image in, delta out) on the same observation. Prints a table.

    .venv/bin/python benchmarks/bench_policy_latency.py [--configs tiny cpu memory paper]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch

from gammapilot.contract.spec import PolicySpec
from gammapilot.export.onnx_export import example_inputs, export_model, ort_session, served_spec
from gammapilot.training.configuration_gamma import preset
from gammapilot.training.modeling_gamma import ObservationPolicy, build_policy, count_parameters


def timed(fn, runs: int) -> tuple[float, float]:
    for _ in range(3):
        fn()
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    ts.sort()
    return 1e3 * statistics.median(ts), 1e3 * ts[int(0.9 * (len(ts) - 1))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--configs", nargs="+", default=["tiny", "cpu", "memory", "paper"])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--image", type=int, default=128, help="camera image size (spec) [px]")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.configs:
            cfg = preset(name)
            model = build_policy(cfg.policy).eval()
            spec = served_spec(model, PolicySpec(height=a.image, width=a.image))
            path = Path(tmp) / f"{name}.onnx"
            export_model(model, spec, path, {"gammapilot.spec": spec.to_json()})
            args = example_inputs(spec, batch=1)
            wrapper = ObservationPolicy(model).eval()
            feeds = dict(zip(spec.obs_keys, (t.numpy() for t in args), strict=True))
            sess = ort_session(path, threads=a.threads)

            def eager(wrapper=wrapper, args=args):
                with torch.inference_mode():
                    wrapper(*args)

            def onnx_run(sess=sess, feeds=feeds):
                sess.run(None, feeds)

            e50, e90 = timed(eager, a.runs)
            o50, o90 = timed(onnx_run, a.runs)
            rows.append((name, f"{cfg.policy.input_height}x{cfg.policy.input_width}",
                         count_parameters(model) / 1e6, e50, e90, o50, o90))
    print(f"\nbatch-1 latency, wire image {a.image}x{a.image}, {a.threads} threads, "
          f"{a.runs} runs (median / p90, ms)")
    print("| config | net input | params [M] | PyTorch eager p50 | p90 | onnxruntime p50 | p90 |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.2f} | {r[3]:.2f} | {r[4]:.2f} | {r[5]:.2f} "
              f"| {r[6]:.2f} |")


if __name__ == "__main__":
    main()
