"""`gammapilot scene ...`: look at the simulated world from the shell.

Only the standard library is imported at module level (see gammapilot.py); the handlers import
pybullet and friends when they run.
"""

from __future__ import annotations

import argparse


def _floats3(text: str) -> tuple[float, float, float]:
    parts = [float(x) for x in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}")
    return (parts[0], parts[1], parts[2])


def add_scene_arguments(p: argparse.ArgumentParser) -> None:
    """--scene / --mesh and the user-mesh placement flags (shared with other commands)."""
    p.add_argument("--scene", type=int, default=0, help="built-in scene index 0-4 (default 0)")
    p.add_argument(
        "--mesh",
        default=None,
        help="a mesh file (OBJ/PLY/GLB/STL) to use instead of a built-in scene",
    )
    p.add_argument(
        "--scale",
        type=float,
        default=1.0,
        help="--mesh: multiply the file's units by this (0.001 for millimetres)",
    )
    p.add_argument(
        "--fit-size",
        type=float,
        default=None,
        metavar="M",
        help="--mesh: scale so the larger x-y extent is M metres (overrides --scale)",
    )
    p.add_argument(
        "--rotate-deg",
        type=_floats3,
        default=(0.0, 0.0, 0.0),
        metavar="RX,RY,RZ",
        help="--mesh: rotations about x, y, z [deg] so the surface faces +z",
    )
    p.add_argument(
        "--offset",
        type=_floats3,
        default=(0.0, 0.0, 0.0),
        metavar="DX,DY,DZ",
        help="--mesh: translation [m] after centring",
    )
    p.add_argument(
        "--max-faces",
        type=int,
        default=200_000,
        help="--mesh: simplify larger meshes to this many faces",
    )
    p.add_argument(
        "--cache-dir",
        default="runs/scenes",
        help="where scene OBJ/MTL/PNG files are written (default runs/scenes)",
    )


def scene_from_args(args: argparse.Namespace):
    """The Scene selected by add_scene_arguments' flags."""
    from sim_harness.scenes import UserMeshConfig, builtin_scene, user_scene

    if args.mesh:
        cfg = UserMeshConfig(
            path=args.mesh,
            scale=args.scale,
            fit_size_m=args.fit_size,
            rotate_deg=args.rotate_deg,
            offset_m=args.offset,
            max_faces=args.max_faces,
        )
        return user_scene(cfg, args.cache_dir)
    return builtin_scene(args.scene, args.cache_dir)


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("scene", help="look at the simulated tissue scenes")
    ssub = s.add_subparsers(dest="scene_command", metavar="ACTION", required=True)
    show = ssub.add_parser(
        "show",
        help="render a scene with the probe over an example target area: RGB, depth "
        "colour map and target mask in one PNG",
    )
    add_scene_arguments(show)
    show.add_argument("--out", default="runs/scene.png", help="PNG to write")
    show.add_argument("--width", type=int, default=128, help="image width [px] (default 128)")
    show.add_argument("--height", type=int, default=128, help="image height [px] (default 128)")
    show.add_argument(
        "--distance",
        type=float,
        default=0.18,
        help="camera distance from the scene centre [m] (default 0.18)",
    )
    show.add_argument("--fov", type=float, default=60.0, help="vertical field of view [deg]")
    show.add_argument("--seed", type=int, default=0, help="seed of the example target polygon")
    show.set_defaults(func=_show)

    from sim_harness import generate_cli, rollout_cli

    generate_cli.register(sub)
    rollout_cli.register(sub)


def _show(args: argparse.Namespace) -> int:
    import json

    from sim_harness.show import ShowConfig, show_scene
    from sim_harness.world import SimWorld, WorldConfig

    if args.width < 8 or args.height < 8:
        raise ValueError(f"image size must be at least 8x8, got {args.width}x{args.height}")
    scene = scene_from_args(args)
    cfg = ShowConfig(
        width=args.width,
        height=args.height,
        distance_m=args.distance,
        fov_deg=args.fov,
        seed=args.seed,
    )
    with SimWorld(scene, WorldConfig(cache_dir=args.cache_dir)) as world:
        summary = show_scene(world, args.out, cfg)
    print(json.dumps(summary))
    return 0
