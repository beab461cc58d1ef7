"""`gammapilot spec` and `gammapilot wire`: the contract, printed and checked from the shell.

`wire example` writes valid request/response/error messages and `wire check` decodes a message
file, so someone writing a client in another language can test their bytes against ours. With
`--history L` the example is of a model with scan memory and a learned stop (protocol 2:
history in the request, done in the response), with `--counts` too of one that reads the
probe's counts (protocol 3: count_rate beside history); the version written is the lowest that
carries the example, as a client's (`contract.wire.request_protocol`), and `--protocol` names
another (1 writes the old version).
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `spec` and `wire` subcommands to the CLI's subparsers."""
    p = sub.add_parser("spec", help="print the observation/action spec as JSON")
    p.add_argument("--height", type=int, default=128, help="image height [px] (default 128)")
    p.add_argument("--width", type=int, default=128, help="image width [px] (default 128)")
    p.add_argument("--horizon", type=int, default=10, help="action horizon N (default 10)")
    p.add_argument("--history", type=int, default=0, metavar="L",
                   help="scan memory: L past poses (default 0: none)")
    p.add_argument("--stride", type=int, default=1, help="ticks between history entries")
    p.add_argument("--stop", action="store_true", help="the policy returns done (learned stop)")
    p.add_argument("--counts", action="store_true",
                   help="the policy reads the probe's counts: count_rate [B, L] (needs --history)")
    p.set_defaults(func=_spec)

    w = sub.add_parser("wire", help="write example wire messages or check a message file")
    wsub = w.add_subparsers(dest="wire_command", metavar="ACTION", required=True)
    e = wsub.add_parser("example", help="write an example request, response and error reply")
    e.add_argument("--out-dir", default="runs/wire-examples",
                   help="folder to write into (default %(default)s)")
    e.add_argument("--batch", type=int, default=1, help="batch size B (default 1)")
    e.add_argument("--height", type=int, default=128, help="image height [px]")
    e.add_argument("--width", type=int, default=128, help="image width [px]")
    e.add_argument("--seed", type=int, default=0, help="random seed of the example content")
    e.add_argument("--history", type=int, default=0, metavar="L",
                   help="a model with scan memory and a learned stop: history [B, L, 7] in the "
                        "request, done [B] in the response (protocol 2; default 0: neither)")
    e.add_argument("--counts", action="store_true",
                   help="a model that reads the probe's counts too: count_rate [B, L] [counts/s] "
                        "beside history in the request (protocol 3; needs --history)")
    e.add_argument("--protocol", choices=["1", "2", "3"], default=None,
                   help="the protocol version to write (default: the lowest that carries the "
                        "example, as a client writes: 2, or 3 with --counts)")
    e.set_defaults(func=_example)
    from gammapilot.contract.paths import declare_outputs

    declare_outputs(e, folders=("out_dir",))
    c = wsub.add_parser("check", help="decode a message file and report what it holds")
    c.add_argument("path", help="a request, response or error-reply file")
    c.add_argument(
        "--kind",
        choices=["auto", "request", "response", "error"],
        default="auto",
        help="what the file should be (default: tell from its content)",
    )
    c.set_defaults(func=_check)


def _spec(args: argparse.Namespace) -> int:
    from gammapilot.contract.spec import PolicySpec

    for flag, least in (("height", 1), ("width", 1), ("horizon", 1), ("history", 0),
                        ("stride", 1)):
        if getattr(args, flag) < least:
            raise ValueError(f"--{flag}: must be >= {least}, got {getattr(args, flag)}")
    if args.counts and not args.history:
        raise ValueError("--counts needs --history L (count_rate has one rate per history entry)")
    _check_image_size(args)
    spec = PolicySpec(height=args.height, width=args.width, action_horizon=args.horizon,
                      history_length=args.history, history_stride=args.stride,
                      stop_output=args.stop, count_input=args.counts)
    print(spec.to_json())
    return 0


def _check_image_size(args: argparse.Namespace) -> None:
    """--height and --width within 1 .. MAX_IMAGE_PX."""
    from gammapilot.contract.spec import MAX_IMAGE_PX

    for flag in ("height", "width"):
        value = getattr(args, flag)
        if value < 1:
            raise ValueError(f"--{flag}: must be >= 1, got {value}")
        if value > MAX_IMAGE_PX:
            raise ValueError(f"--{flag}: must be <= {MAX_IMAGE_PX} px, got {value}")


def _example(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from gammapilot.contract import ContractError, ErrorCode
    from gammapilot.contract.spec import PolicySpec, example_observation
    from gammapilot.contract.wire import (
        DEFAULT_MAX_BYTES,
        encode_error,
        encode_request,
        encode_response,
        request_bytes,
        request_protocol,
    )

    if args.batch < 1:
        raise ValueError(f"--batch must be >= 1, got {args.batch}")
    if args.history < 0:
        raise ValueError(f"--history must be >= 0, got {args.history}")
    if args.counts and not args.history:
        raise ValueError("--counts needs --history L (count_rate has one rate per history entry)")
    if args.counts and args.protocol in ("1", "2"):
        raise ValueError(f"--counts needs protocol 3 (protocol {args.protocol} has no count_rate "
                         "tensor)")
    if args.history and args.protocol == "1":
        raise ValueError("--history needs protocol 2 (protocol 1 has no history tensor)")
    _check_image_size(args)
    spec = PolicySpec(height=args.height, width=args.width, history_length=args.history,
                      count_input=args.counts)
    size = request_bytes(spec, args.batch)
    if size > DEFAULT_MAX_BYTES:  # before the example takes that much memory
        raise ValueError(
            f"--batch {args.batch}: a request of {args.batch} observations of {args.height} x "
            f"{args.width} (--history {args.history}{' --counts' if args.counts else ''}) takes "
            f"{size / 2**20:.0f} MiB, over the wire's {DEFAULT_MAX_BYTES // 2**20} MiB payload "
            "limit")
    out = Path(args.out_dir)
    obs = example_observation(args.batch, args.height, args.width, args.seed,
                              history_length=args.history, counts=args.counts)
    protocol = args.protocol or request_protocol(obs)  # the reply's is its request's
    rid = f"example-{args.seed}"
    delta = np.zeros((args.batch, 7), np.float32)
    delta[:, 0] = 0.01
    std = np.full((args.batch, 7), 0.002, np.float32)
    done = np.full(args.batch, 0.25, np.float32) if args.history else None
    files = {
        "request.safetensors": encode_request(obs, request_id=rid, spec=spec, protocol=protocol),
        "response.safetensors": encode_response(delta, std, rid, "example-model", done=done,
                                                protocol=protocol),
        "error.json": encode_error(
            ContractError(
                ErrorCode.BAD_SHAPE, "expected shape [128, 128, 3], got [64, 64, 3]", "rgb"
            ),
            rid,
        ),
    }
    # plain writes: contract imports nothing of the other rooms (common.atomic included), and
    # an example cut short by a crash is simply written again
    out.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (out / name).write_bytes(data)
        print(f"wrote {out / name} ({len(data)} bytes)")
    return 0


def _check(args: argparse.Namespace) -> int:
    import json
    import sys

    from gammapilot.contract import ContractError
    from gammapilot.contract.paths import input_file
    from gammapilot.contract.wire import decode_error, decode_request, decode_response, peek_kind

    data = input_file(args.path, "message file").read_bytes()
    kind = args.kind
    if kind == "auto":
        kind = peek_kind(data)
        kind = kind if kind in ("error", "response") else "request"
    try:
        if kind == "request":
            req = decode_request(data)
            shapes = {k: f"{v.dtype.name}{list(v.shape)}" for k, v in req.obs.items()}
            print(json.dumps({"kind": "request", "protocol": req.protocol,
                              "request_id": req.request_id, "tensors": shapes}))
        elif kind == "response":
            res = decode_response(data)
            print(
                json.dumps(
                    {
                        "kind": "response",
                        "protocol": res.protocol,
                        "request_id": res.request_id,
                        "model_version": res.model_version,
                        "delta": res.delta.tolist(),
                        "std": res.std.tolist(),
                        "done": None if res.done is None else res.done.tolist(),
                    }
                )
            )
        else:
            err = decode_error(data)
            print(json.dumps({"kind": "error", **err.__dict__}))
    except ContractError as e:
        print(f"gammapilot wire: error: {args.path}: invalid {kind}: [{e.code.value}] {e}",
              file=sys.stderr)
        return 1
    return 0
