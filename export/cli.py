"""`gammapilot export`: a training checkpoint -> the ONNX model the service runs, parity-checked.

Only the standard library is imported here; torch and onnx load inside the handler.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `export` subcommand to the CLI's subparsers."""
    p = sub.add_parser(
        "export", help="export a checkpoint to ONNX (wire interface, normalisation folded in)",
        description="Export with the torch dynamo exporter (opset 18, dynamic batch), check the "
        "graph with onnx.checker (full), write metadata_props, and compare onnxruntime with "
        "PyTorch on dataset samples (fails above 1e-4 m on the delta).",
    )
    p.add_argument("checkpoint", nargs="+", help="run directory (its best checkpoint), "
                   "checkpoint folder, or a `gammapilot dagger` folder (its best iteration's "
                   "run); several: one ensemble of them (the mean of their predictions, one "
                   "graph), for runs of the same network that differ only in their loss or "
                   "labels (other seeds, stop labels)")
    p.add_argument("--out", default="runs/policy.onnx",
                   help="ONNX file to write (default %(default)s)")
    p.add_argument("--data", help="HDF5 for the parity check (default: the training file)")
    p.add_argument("--eval-json", help="eval.json whose figures go into the metadata "
                   "(default: <run>/eval/eval.json when present)")
    p.add_argument("--samples", type=int, default=16, help="observations in the parity check")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_export)
    from gammapilot.contract.paths import declare_outputs

    declare_outputs(p, files=("out",))


def _export(args: argparse.Namespace) -> int:
    import json

    from gammapilot.export.onnx_export import export_checkpoint

    if args.samples < 1:
        raise ValueError(f"--samples must be >= 1, got {args.samples}")
    res = export_checkpoint(args.checkpoint, args.out, args.data, args.eval_json, args.samples,
                            progress=not args.quiet)
    print(json.dumps(res))
    return 0
