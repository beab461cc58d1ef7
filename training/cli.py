"""`gammapilot train` and `gammapilot evaluate`: imitation learning and open-loop evaluation.

Only the standard library is imported here; torch and the rest load inside the handlers.
"""

from __future__ import annotations

import argparse
import json


def _preset_help() -> str:
    """Return the registry's presets for --help.

    The registry module imports only the standard library and contract.spec, so `--help` stays
    light.
    """
    from gammapilot.training.configuration_gamma import PRESETS

    return "; ".join(f"{p.name} = {p.summary}" for p in PRESETS.values())


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `train` and `evaluate` subcommands to the CLI's subparsers."""
    from gammapilot.contract.paths import declare_outputs

    t = sub.add_parser(
        "train", help="train the policy on a demonstrations HDF5 (also under torchrun)",
        description="Train the gamma-probe policy. Under `torchrun --nproc-per-node K -m "
        "gammapilot train ...` it runs DistributedDataParallel (gloo on CPU, nccl on GPU).",
    )
    t.add_argument("data", help="demonstrations HDF5 (data/demo_i, mask/train|valid|test)")
    t.add_argument("--config", default="cpu", metavar="NAME_OR_FILE",
                   help="a built-in preset or a recipe file (.toml/.json, e.g. "
                   "configs/scan-stop3.toml: a `base` preset and the fields it sets; "
                   "docs/training.md) (default cpu). Presets: "
                   + _preset_help())
    t.add_argument("--out", default=None, help="run directory (default runs/train/<config "
                   "name>)")
    t.add_argument("--epochs", type=int, help="override the preset's number of epochs")
    t.add_argument("--batch-size", type=int, help="override the batch size (per process)")
    t.add_argument("--lr", type=float, help="override the peak learning rate")
    t.add_argument("--seed", type=int, help="override the random seed")
    t.add_argument("--horizon", type=int, help="action horizon N in ticks (default 10)")
    t.add_argument("--no-augment", action="store_true", help="turn off colour/depth augmentation")
    t.add_argument("--probe-channels", action=argparse.BooleanOptionalAction, default=None,
                   help="draw the probe tip and where its axis meets the tissue into the image "
                   "as two extra encoder channels (default: the preset's choice)")
    t.add_argument("--probe-crop-cm", type=float, metavar="CM",
                   help="the encoder sees a window CM wide centred where the probe axis meets "
                   "the tissue (0: the whole image; default: the preset's)")
    t.add_argument("--ensemble", type=int, metavar="M",
                   help="train M independently initialised networks and predict their mean "
                   "(one ONNX graph; M times the training time; default: the preset's)")
    t.add_argument("--select-by", choices=["val_loss", "val_huber", "val_dist_cm"],
                   help="validation figure that picks the best checkpoint (default: the "
                   "preset's)")
    t.add_argument("--pretrained", metavar="PATH",
                   help="local torchvision resnet34 weights (.safetensors or .pth), conv1 "
                   "inflated to 5 channels; needs encoder width and depth 1 (paper config)")
    t.add_argument("--add-train", action="append", default=[], metavar="H5",
                   help="another file whose train split joins the training set (DAgger data); "
                        "repeatable")
    t.add_argument("--scenes", metavar="LIST",
                   help="train and validate only on demonstrations of these scenes: built-in "
                        "indices or scene names, e.g. 0,1,2,3 (default: all)")
    t.add_argument("--exclude-scenes", metavar="LIST",
                   help="leave these scenes out, e.g. 4 (leave-one-scene-out)")
    t.add_argument("--init-from", metavar="RUN",
                   help="start from this run's (or checkpoint's) weights: fine-tuning")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="set any config field, e.g. --set policy.history_length=0 --set "
                        "train.ema_decay=0 (VALUE as JSON, else a string); repeatable, applied "
                        "after the other flags")
    t.add_argument("--device", default="auto", help="auto (GPU if present), cpu, cuda, cuda:1")
    t.add_argument("--resume", action="store_true", help="continue from the run's last checkpoint")
    t.add_argument("--max-demos", type=int, help="use at most this many demos per split")
    t.add_argument("--stop-after-epoch", type=int, metavar="E",
                   help="stop after epoch E (schedule unchanged); continue later with --resume")
    t.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice; "
                   "1 is faster on a machine shared with other jobs)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_train)
    declare_outputs(t, folders=("out",))

    e = sub.add_parser(
        "evaluate", help="open-loop evaluation of a checkpoint: the paper's table + baselines",
    )
    e.add_argument("checkpoint", help="run directory (uses its best checkpoint) or checkpoint dir")
    e.add_argument("--data", help="demonstrations HDF5 (default: the one the model trained on)")
    e.add_argument("--split", default="test", choices=["train", "valid", "test"])
    e.add_argument("--out", help="report folder (default <run>/eval)")
    e.add_argument("--device", default="auto", help="auto, cpu or cuda")
    e.add_argument("--max-demos", type=int, help="evaluate at most this many demonstrations")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=_evaluate)
    declare_outputs(e, folders=("out",))


def build_config(args: argparse.Namespace):  # -> ExperimentConfig
    """Return the preset named by --config with the command-line overrides applied."""
    from gammapilot.training.config_file import load_config

    cfg = load_config(args.config)
    if args.epochs is not None:
        cfg.train.epochs = args.epochs
    if args.batch_size is not None:
        cfg.train.batch_size = args.batch_size
    if args.lr is not None:
        cfg.train.lr = args.lr
    if args.seed is not None:
        cfg.train.seed = args.seed
    if args.horizon is not None:
        cfg.policy.action_horizon = args.horizon
    if args.no_augment:
        cfg.train.augment.enabled = False
    if args.probe_channels is not None:
        cfg.policy.probe_channels = args.probe_channels
    if args.probe_crop_cm is not None:
        if args.probe_crop_cm < 0:
            raise ValueError(f"--probe-crop-cm: must be >= 0, got {args.probe_crop_cm}")
        cfg.policy.probe_crop_m = args.probe_crop_cm / 100
    if args.ensemble is not None:
        if args.ensemble < 1:
            raise ValueError(f"--ensemble: must be >= 1, got {args.ensemble}")
        cfg.policy.ensemble_size = args.ensemble
    if args.select_by is not None:
        cfg.train.select_by = args.select_by
    for flag, value in (("--epochs", cfg.train.epochs), ("--batch-size", cfg.train.batch_size),
                        ("--horizon", cfg.policy.action_horizon)):
        if value < 1:
            raise ValueError(f"{flag}: must be >= 1, got {value}")
    return apply_overrides(cfg, getattr(args, "set", []) or [])


def apply_overrides(cfg, items: list[str]):  # -> ExperimentConfig
    """Return `cfg` with `KEY=VALUE` pairs applied.

    KEY is a dotted path into the config dict, VALUE parsed as JSON, else kept as a string. The
    config is rebuilt, so every field is validated again and an unknown key is refused by name
    (training.config_file.set_fields, as for recipe files).
    """
    from gammapilot.common.settings import parse_set
    from gammapilot.training.config_file import set_fields

    return set_fields(cfg, parse_set(items), "--set")


def _train(args: argparse.Namespace) -> int:
    from gammapilot.contract.paths import input_file
    from gammapilot.training.dataset import select_scenes
    from gammapilot.training.train import train


    cfg = build_config(args)  # a misspelt preset or recipe field first: it names the flag
    input_file(args.data, "dataset file")
    for flag in ("max_demos", "threads", "stop_after_epoch"):
        if getattr(args, flag) is not None and getattr(args, flag) < 1:
            raise ValueError(f"--{flag.replace('_', '-')}: must be >= 1, got "
                             f"{getattr(args, flag)}")
    scenes = select_scenes([args.data, *args.add_train], _items(args.scenes),
                           _items(args.exclude_scenes))
    out = args.out or f"runs/train/{cfg.name}"
    summary = train(args.data, out, cfg, device=args.device, resume=args.resume,
                    pretrained=args.pretrained, max_demos=args.max_demos, progress=not args.quiet,
                    stop_after_epoch=args.stop_after_epoch, threads=args.threads,
                    add_train=args.add_train, init_from=args.init_from, scenes=scenes)
    if summary:
        print(json.dumps({k: summary[k] for k in ("run_dir", "epoch", "val_loss", "val_dist_cm",
                                                    "select_by", "best_val") if k in summary}))
    return 0


def _items(text: str | None) -> list[str] | None:
    return None if text is None else [s.strip() for s in text.split(",") if s.strip()]


def _evaluate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gammapilot.contract.paths import input_file
    from gammapilot.training.checkpoint import read_state, resolve
    from gammapilot.training.evaluate import evaluate, markdown_report

    if args.max_demos is not None and args.max_demos < 1:
        raise ValueError(f"--max-demos: must be >= 1, got {args.max_demos}")
    ck = resolve(args.checkpoint)
    data = args.data or read_state(ck)["dataset"]["path"]
    try:
        input_file(data, "dataset file")
    except ValueError as e:
        raise ValueError(f"{e} (pass --data)") from None
    run = Path(args.checkpoint)
    out = args.out or str((run if (run / "checkpoints").is_dir() else ck) / "eval")
    res = evaluate(ck, data, out, args.split, args.device, args.max_demos, not args.quiet)
    print(markdown_report(res, f"open-loop evaluation ({res['config_name']})"))
    print(f"wrote {out}/eval.json, eval.md, trajectories.png")
    return 0
