"""`gammapilot scene ...`: look at the simulated world from the shell.

Only the standard library is imported at module level (see gammapilot.py); the handlers import
pybullet and friends when they run.
"""

from __future__ import annotations

import argparse


def add_scene_arguments(p: argparse.ArgumentParser) -> None:
    """--scene / --mesh, the user-mesh placement flags and --cache-dir."""
    from sim_harness.scene_args import add_mesh_arguments

    p.add_argument("--scene", type=int, default=0, help="built-in scene index 0-4 (default 0)")
    add_mesh_arguments(p)
    p.add_argument(
        "--cache-dir",
        default="runs/scenes",
        help="where scene OBJ/MTL/PNG files are written (default runs/scenes)",
    )


def scene_from_args(args: argparse.Namespace):
    """The Scene selected by add_scene_arguments' flags."""
    from sim_harness.scene_args import builtin_scenes, mesh_scenes_from_args
    from sim_harness.scenes import builtin_scene, user_scene

    meshes = mesh_scenes_from_args(args, args.cache_dir)
    if meshes:
        return user_scene(meshes[0], args.cache_dir)
    (index,) = builtin_scenes(str(args.scene), "--scene")
    return builtin_scene(index, args.cache_dir)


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
    show.add_argument("--seed", type=int, default=0,
                      help="seed of the example target polygon and its radiotracer")
    show.add_argument("--no-sources", action="store_true",
                      help="do not mark the example sentinel nodes and injection site")
    show.set_defaults(func=_show)

    from sim_harness import generate_cli, rollout_cli

    generate_cli.register(sub)
    rollout_cli.register(sub)


def _show(args: argparse.Namespace) -> int:
    import json

    from sim_harness.scene_args import check_sizes
    from sim_harness.show import ShowConfig, show_scene
    from sim_harness.world import SimWorld, WorldConfig

    check_sizes(args)
    scene = scene_from_args(args)
    cfg = ShowConfig(
        width=args.width,
        height=args.height,
        distance_m=args.distance,
        fov_deg=args.fov,
        seed=args.seed,
        sources=not args.no_sources,
    )
    with SimWorld(scene, WorldConfig(cache_dir=args.cache_dir)) as world:
        summary = show_scene(world, args.out, cfg)
    print(json.dumps(summary))
    return 0
