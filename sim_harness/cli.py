"""`gammapilot scene ...` and `gammapilot view`: the simulated world and demonstrations, shown.

`view` writes a Rerun recording. Only the standard library is imported at module level (see
gammapilot/cli.py); the handlers import pybullet and friends when they run.
"""

from __future__ import annotations

import argparse


def add_scene_arguments(p: argparse.ArgumentParser) -> None:
    """--scene / --mesh, the user-mesh placement flags and --cache-dir."""
    from gammapilot.sim_harness.scene_args import add_mesh_arguments

    p.add_argument("--scene", type=int, default=0, help="built-in scene index 0-4 (default 0)")
    add_mesh_arguments(p)
    p.add_argument(
        "--cache-dir",
        default="runs/scenes",
        help="where the scene's OBJ/MTL/PNG files and the robot's meshes (under robot/) are "
        "written (default runs/scenes)",
    )


def scene_from_args(args: argparse.Namespace):
    """Return the Scene selected by add_scene_arguments' flags."""
    from gammapilot.sim_harness.scene_args import builtin_scenes, mesh_scenes_from_args
    from gammapilot.sim_harness.scenes import builtin_scene, user_scene

    meshes = mesh_scenes_from_args(args, args.cache_dir)
    if meshes:
        return user_scene(meshes[0], args.cache_dir)
    (index,) = builtin_scenes(str(args.scene), "--scene")
    return builtin_scene(index, args.cache_dir)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `scene` and `view` subcommands to the CLI's subparsers."""
    from gammapilot.contract.paths import declare_outputs

    s = sub.add_parser("scene", help="look at the simulated tissue scenes")
    ssub = s.add_subparsers(dest="scene_command", metavar="ACTION", required=True)
    show = ssub.add_parser(
        "show",
        help="render a scene with the probe over an example target area: RGB, depth "
        "colour map and target mask in one PNG",
    )
    add_scene_arguments(show)
    show.add_argument("--out", default="runs/scene.png", help="PNG to write (default %(default)s)")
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
    declare_outputs(show, files=("out",), folders=("cache_dir",))
    _register_family(ssub)

    from gammapilot.sim_harness import dataset_cli, generate_cli, rollout_cli

    generate_cli.register(sub)
    dataset_cli.register(sub)
    rollout_cli.register(sub)
    _register_view(sub)


def _register_family(ssub: argparse._SubParsersAction) -> None:
    """`scene family NAME`: one draw of a procedural scene family, written as OBJ + MTL + PNG."""
    import textwrap

    from gammapilot.contract.paths import declare_outputs
    from gammapilot.sim_harness.families import FAMILIES  # numpy only: as light as the rest

    listing = "\n".join(
        textwrap.fill(fam.description, 78, initial_indent=f"  {name:<7} ",
                      subsequent_indent=" " * 10, break_on_hyphens=False)
        for name, fam in FAMILIES.items())
    intro = textwrap.fill(
        "Write draw SEED of a procedural scene family as OUT/NAME_SEED.obj (+ .mtl, .png, and "
        ".json with the recipe) and print the OBJ's path. Every command that takes --mesh FILE "
        "uses it as it is: a 15 cm square height field, z up, its lowest point at z = 0.", 78)
    f = ssub.add_parser(
        "family",
        help="write a procedural tissue surface of another family than the built-ins "
        f"({', '.join(FAMILIES)}) as OBJ + MTL + PNG, for --mesh",
        description=f"{intro}\n\nfamilies:\n{listing}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    f.add_argument("name", metavar="NAME", choices=tuple(FAMILIES),
                   help=f"the family: {', '.join(FAMILIES)}")
    f.add_argument("--seed", type=int, default=0,
                   help="which draw of the family (an integer >= 0; default 0)")
    f.add_argument("--out", default="runs/scenes/families",
                   help="folder to write the files into (default %(default)s)")
    f.add_argument("--resolution", type=int, default=96,
                   help="vertices per side of the mesh (default 96: 18,050 triangles)")
    f.add_argument("--texture-px", type=int, default=512,
                   help="side of the texture image [px] (default 512)")
    f.set_defaults(func=_family)
    declare_outputs(f, folders=("out",))


def _family(args: argparse.Namespace) -> int:
    from gammapilot.sim_harness.families import LIMITS, FamilyParams, write_family

    for flag, value in (("--seed", args.seed), ("--resolution", args.resolution),
                        ("--texture-px", args.texture_px)):
        lo, hi = LIMITS[flag[2:].replace("-", "_")]
        if not lo <= value <= hi:
            raise ValueError(f"{flag}: must be in {lo}..{hi}, got {value}")
    params = FamilyParams(seed=args.seed, resolution=args.resolution,
                          texture_px=args.texture_px)
    print(write_family(args.name, args.seed, args.out, params))
    return 0


def _register_view(sub: argparse._SubParsersAction) -> None:
    from gammapilot.contract.paths import declare_outputs

    v = sub.add_parser(
        "view",
        help="write demonstrations as a Rerun recording (open it with `rerun FILE.rrd`)",
        description="Record demonstrations of a dataset for the Rerun viewer: per demonstration "
        "the textured tissue, the target polygon, the planned and the executed tip paths, the "
        "tip frame, the camera frustum with its RGB, depth and mask, the expert's motion as an "
        "arrow, standoff, tilt and the covered area, on the `tick` timeline. Needs the viz "
        "extra (rerun-sdk); the tissue needs the sim extra.",
    )
    v.add_argument("dataset", metavar="DEMOS.h5", help="a dataset of `gammapilot generate`")
    v.add_argument(
        "--demo",
        type=int,
        nargs="+",
        action="extend",
        metavar="I",
        help="demonstration indices (demo_I), repeatable (default: the first)",
    )
    v.add_argument("--out", required=True, metavar="FILE.rrd", help="recording to write")
    v.add_argument(
        "--cache-dir",
        default="runs/scenes",
        help="where rebuilt scene meshes are cached (default runs/scenes)",
    )
    v.set_defaults(func=_view)
    declare_outputs(v, files=("out",), folders=("cache_dir",))


def _show(args: argparse.Namespace) -> int:
    import json

    from gammapilot.sim_harness.scene_args import check_sizes
    from gammapilot.sim_harness.show import ShowConfig, show_scene
    from gammapilot.sim_harness.world import SimWorld, WorldConfig

    check_sizes(args, {"--distance": "> 0", "--fov": "in (0, 179)"})
    scene = scene_from_args(args)
    cfg = ShowConfig(
        width=args.width,
        height=args.height,
        distance_m=args.distance,
        fov_deg=args.fov,
        seed=args.seed,
        sources=not args.no_sources,
    )
    # everything the command writes goes under --cache-dir: the scene's files and the robot's
    world_cfg = WorldConfig(cache_dir=args.cache_dir, robot_cache_dir=f"{args.cache_dir}/robot")
    with SimWorld(scene, world_cfg) as world:
        summary = show_scene(world, args.out, cfg)
    print(json.dumps(summary))
    return 0


def _view(args: argparse.Namespace) -> int:
    from gammapilot.client.recording import import_rerun

    import_rerun()  # the missing extra is said before the dataset is read
    from gammapilot.sim_harness.view import format_rows, view_demos

    if not str(args.out).endswith(".rrd"):
        raise ValueError(f"--out: a recording ends in .rrd, got {args.out!r}")
    if any(i < 0 for i in args.demo or ()):
        raise ValueError(f"--demo: indices are >= 0, got {args.demo}")
    rows = view_demos(args.dataset, args.out, args.demo, args.cache_dir)
    print(format_rows(rows))
    print(f"recording: {args.out} (open it with: rerun {args.out})")
    return 0
