"""The user-mesh flags every command that builds worlds shares, and their scene specs.

The commands are `scene show`, `generate`, `rollout` and `dagger`; one function turns the
flags into scene specs.

Standard library only at module level (the cli modules import it when they register).
"""

from __future__ import annotations

import argparse

# flag -> (UserMeshConfig field, its default); a flag left at None was not given
PLACEMENT_FLAGS = {
    "--scale": ("scale", 1.0),
    "--fit-size": ("fit_size_m", None),
    "--rotate-deg": ("rotate_deg", (0.0, 0.0, 0.0)),
    "--offset": ("offset_m", (0.0, 0.0, 0.0)),
    "--max-faces": ("max_faces", 200_000),
}


def _floats3(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(x) for x in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}")
    return (parts[0], parts[1], parts[2])


def add_mesh_arguments(p: argparse.ArgumentParser, repeat: bool = False) -> None:
    """--mesh FILE (repeatable with `repeat`) and the placement flags that apply to it."""
    if repeat:
        p.add_argument(
            "--mesh",
            action="append",
            default=[],
            metavar="FILE",
            help="a user's mesh (OBJ/PLY/GLB/glTF/STL/OFF) as a scene; repeatable, the "
            "placement flags apply to every one",
        )
    else:
        p.add_argument(
            "--mesh",
            default=None,
            metavar="FILE",
            help="a mesh file (OBJ/PLY/GLB/glTF/STL/OFF) to use instead of a built-in scene",
        )
    p.add_argument(
        "--scale",
        type=float,
        default=None,
        help="--mesh: multiply the file's units by this (0.001 for millimetres; default 1)",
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
        default=None,
        metavar="RX,RY,RZ",
        help="--mesh: rotations about x, y, z [deg] so the surface faces +z (default 0,0,0)",
    )
    p.add_argument(
        "--offset",
        type=_floats3,
        default=None,
        metavar="DX,DY,DZ",
        help="--mesh: translation [m] after centring (default 0,0,0)",
    )
    p.add_argument(
        "--max-faces",
        type=int,
        default=None,
        help="--mesh: simplify larger meshes to this many faces (default 200000)",
    )


def mesh_scenes_from_args(args: argparse.Namespace, cache_dir=None) -> tuple:
    """Return the user meshes add_mesh_arguments' flags name, as placed-mesh scene specs.

    The specs are `sim_harness.scenes.UserMeshConfig` (absolute path, placement, the file's
    sha256), each built once into cache_dir (default the worlds' cache, so they find it ready).

    Raises ValueError (SceneError) in one line for a placement flag without --mesh, a missing
    or unreadable file, a bad placement value, or a mesh outside 1 cm .. 2 m after scaling
    (a file in millimetres without --scale / --fit-size).
    """
    import hashlib

    from gammapilot.contract.paths import input_file
    from gammapilot.sim_harness.scenes import DEFAULT_CACHE, UserMeshConfig, user_scene

    meshes = args.mesh or []
    meshes = [meshes] if isinstance(meshes, str) else list(meshes)
    given = {flag: getattr(args, flag[2:].replace("-", "_")) for flag in PLACEMENT_FLAGS}
    given = {flag: value for flag, value in given.items() if value is not None}
    if given and not meshes:
        raise ValueError(f"{', '.join(given)} given without --mesh FILE (they place a user mesh)")
    if "--max-faces" in given and given["--max-faces"] < 4:
        raise ValueError(f"--max-faces: must be >= 4, got {given['--max-faces']}")
    placement = {
        field: given.get(flag, default) for flag, (field, default) in PLACEMENT_FLAGS.items()
    }
    specs = []
    for mesh in meshes:
        path = input_file(mesh, "mesh file", "--mesh")
        spec = UserMeshConfig(
            path=str(path.resolve()),
            sha256=hashlib.sha256(path.read_bytes()).hexdigest(),
            **placement,
        )
        user_scene(spec, DEFAULT_CACHE if cache_dir is None else cache_dir)  # fail here, not later
        specs.append(spec)
    return tuple(specs)


def builtin_scenes(text: str | None, flag: str = "--scenes") -> tuple[int, ...]:
    """'0,1,2' -> (0, 1, 2), each a built-in index; None or '' -> ()."""
    from gammapilot.sim_harness.scenes import N_BUILTIN

    try:
        scenes = tuple(int(s) for s in (text or "").split(",") if s.strip())
    except ValueError:
        msg = f"{flag}: expected built-in scene numbers such as 0,1,2, got {text!r}"
        raise ValueError(msg) from None
    bad = [s for s in scenes if not 0 <= s < N_BUILTIN]
    if bad:
        raise ValueError(f"{flag}: built-in scenes are 0..{N_BUILTIN - 1}, got {bad[0]}")
    return scenes


def check_distinct_names(scenes: tuple) -> None:
    """Refuse two scenes with one name (demonstrations are told apart by it)."""
    from gammapilot.sim_harness.scenes import scene_name

    seen: dict[str, object] = {}
    for s in scenes:
        name = scene_name(s)
        if name in seen:
            raise ValueError(
                f"two scenes are both named {name!r} (scenes are named after the mesh file's "
                "stem or tissue_<i>); rename a file"
            )
        seen[name] = s


MIN_IMAGE_PX = 8  # smaller renders hold too few pixels of the target to draw an area in


_RANGES = {">= 0": lambda v: v >= 0, "> 0": lambda v: v > 0, ">= 1": lambda v: v >= 1,
           "in (0, 179)": lambda v: 0 < v < 179}  # the last: a field of view [deg]


def check_sizes(args: argparse.Namespace, ranges: dict[str, str] | None = None) -> None:
    """Refuse out-of-range image sizes and flags by the flag's name, before a world is built.

    Image sizes (--image-size, --width, --height) below MIN_IMAGE_PX or above
    contract.spec.MAX_IMAGE_PX are refused (a 0-pixel camera fails deep inside, a 4-pixel one
    draws no target, a 99999-pixel one takes all the memory there is), and so is any flag of
    `ranges` ({"--episodes": ">= 1", "--rate-hz": "> 0", ...}) outside its range: by the flag's
    name, not the config field it fills.
    """
    from gammapilot.contract.spec import MAX_IMAGE_PX

    def value_of(flag: str):
        return getattr(args, flag[2:].replace("-", "_"), None)

    for flag in ("--image-size", "--width", "--height"):
        value = value_of(flag)
        if value is not None and value < MIN_IMAGE_PX:
            raise ValueError(f"{flag}: must be >= {MIN_IMAGE_PX} px, got {value}")
        if value is not None and value > MAX_IMAGE_PX:
            raise ValueError(f"{flag}: must be <= {MAX_IMAGE_PX} px, got {value}")
    for flag, rule in (ranges or {}).items():
        value = value_of(flag)
        if value is not None and not _RANGES[rule](value):
            raise ValueError(f"{flag}: must be {rule}, got {value:g}")
