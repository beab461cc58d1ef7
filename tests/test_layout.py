"""The architecture's import rules (which package may import which), checked on the source tree."""

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ROOMS = ("contract", "common", "sim_harness", "training", "export", "service", "client",
         "dagger", "pipeline", "models")
# Which project rooms each room may import.
MAY_IMPORT = {
    "contract": {"contract"},
    # atomic writes and the Zenoh flags: above contract, below every other room
    "common": {"contract", "common"},
    "sim_harness": {"contract", "common", "client", "sim_harness"},
    "training": {"contract", "common", "training"},
    "export": {"contract", "common", "training", "export"},
    "service": {"contract", "common", "service", "models"},  # models: the shipped policy
    "client": {"contract", "common", "client"},
    # DAgger joins the rooms it orchestrates; never the service (it runs the model in-process)
    "dagger": {"contract", "common", "client", "sim_harness", "training", "export", "dagger"},
    # the pipeline runs the other rooms' commands (and reads their configs): the top layer
    "pipeline": {"contract", "common", "client", "sim_harness", "training", "export", "dagger",
                 "pipeline", "models"},
    "models": {"models"},  # the shipped model's files; imports nothing of the project
}
# Third-party packages a room must never import.
NEVER = {"service": {"torch", "onnx", "onnxscript"}, "client": {"torch"}}


def imports_of(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def room_files(room):
    return sorted((ROOT / room).rglob("*.py"))


@pytest.mark.parametrize("room", ROOMS)
def test_room_imports_follow_the_architecture(room):
    bad = []
    for path in room_files(room):
        for name in imports_of(path):
            if name in ROOMS and name not in MAY_IMPORT[room]:
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
            if name in NEVER.get(room, ()):
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not bad, "\n".join(bad)


def test_contract_depends_on_numpy_and_safetensors_only():
    allowed = set(sys.stdlib_module_names) | {"numpy", "safetensors", "contract"}
    bad = [
        f"{p.relative_to(ROOT)}: {n}"
        for p in room_files("contract")
        for n in imports_of(p)
        if n not in allowed
    ]
    assert not bad, bad


def test_rooms_are_layered_without_cycles():
    # a room may import only rooms below it: peeling off the rooms nothing left imports must
    # empty the graph
    left = {room: set(may) - {room} for room, may in MAY_IMPORT.items()}
    while left:
        bottom = [room for room, may in left.items() if not may & left.keys()]
        assert bottom, f"import cycle among {sorted(left)}"
        for room in bottom:
            del left[room]


def test_common_depends_on_the_standard_library_and_contract_only():
    # every image carries common/, the service's included
    allowed = set(sys.stdlib_module_names) | {"contract", "common"}
    bad = [
        f"{p.relative_to(ROOT)}: {n}"
        for p in room_files("common")
        for n in imports_of(p)
        if n not in allowed
    ]
    assert not bad, bad


CLI_MODULES = [ROOT / room / "cli.py" for room in ROOMS if (ROOT / room / "cli.py").exists()]


@pytest.mark.parametrize("path", CLI_MODULES, ids=lambda p: p.parent.name)
def test_cli_modules_import_only_the_standard_library_at_module_level(path):
    # `gammapilot --help` imports every room's cli.py: it must stay light and work in an image
    # that lacks the other rooms' dependencies.
    tree = ast.parse(path.read_text())
    top = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            top.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            top.add(node.module.split(".")[0])
    assert top <= set(sys.stdlib_module_names), top - set(sys.stdlib_module_names)


def test_top_level_layout_exists():
    for name in (*ROOMS, "tests", "docker", "benchmarks", "studies", "docs"):
        assert (ROOT / name).is_dir(), name
    for name in ("pyproject.toml", "README.md", "Makefile", ".ci/run", "docs/wire.md",
                 "configs/scan.toml"):
        assert (ROOT / name).is_file(), name
