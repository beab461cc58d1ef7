"""The architecture's import rules (which package may import which), checked on the source tree.

Each room is the subpackage gammapilot.<room>, kept in the repository as the top-level folder
<room>/ (pyproject.toml maps them with package-dir). Code imports a room only by that name.
"""

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NAMESPACE = "gammapilot"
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
# Top-level folders that are no room (a new package folder beside them is a room to list).
NOT_ROOMS = {NAMESPACE, "tests", "benchmarks", "docs", "docker"}


def _imported_modules(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, absolute module name) of each import; `from gammapilot import x` gives
    gammapilot.x (x may be a room)."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module == NAMESPACE:
                out += [(node.lineno, f"{NAMESPACE}.{a.name}") for a in node.names]
            else:
                out.append((node.lineno, node.module))
    return out


def imports_of(path: Path) -> set[str]:
    """What a file imports: the rooms by their names (for gammapilot.<room>...), `gammapilot`
    for the package itself and its CLI, other packages by their top-level names."""
    names = set()
    for _, module in _imported_modules(ast.parse(path.read_text(), filename=str(path))):
        top, _, rest = module.partition(".")
        room = rest.partition(".")[0]
        names.add(room if top == NAMESPACE and room in ROOMS else top)
    return names


def room_files(room):
    return sorted((ROOT / room).rglob("*.py"))


def python_files() -> list[Path]:
    """Every Python file of the checkout (tracked, or new and not ignored)."""
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "*.py"], cwd=ROOT,
                         capture_output=True, text=True)
    if out.returncode == 0:
        return sorted(ROOT / n for n in out.stdout.split() if (ROOT / n).is_file())
    return sorted(p for p in ROOT.rglob("*.py")
                  if not {".venv", "runs", ".git"} & set(p.relative_to(ROOT).parts))


@pytest.mark.parametrize("room", ROOMS)
def test_room_imports_follow_the_architecture(room):
    bad = []
    for path in room_files(room):
        for name in imports_of(path):
            if name in ROOMS and name not in MAY_IMPORT[room]:
                bad.append(f"{path.relative_to(ROOT)} imports {NAMESPACE}.{name}")
            if name == NAMESPACE:  # the package itself is the CLI, which imports the rooms
                bad.append(f"{path.relative_to(ROOT)} imports {NAMESPACE} (the CLI)")
            if name in NEVER.get(room, ()):
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not bad, "\n".join(bad)


def test_the_rooms_import_each_other_without_cycles():
    """The rooms' actual imports form layers: no room reaches itself again through others."""
    graph = {room: {n for p in room_files(room) for n in imports_of(p)
                    if n in ROOMS and n != room} for room in ROOMS}
    state: dict[str, str] = {}

    def visit(room: str, path: list[str]) -> list[str] | None:
        state[room] = "open"
        for nxt in sorted(graph[room]):
            if state.get(nxt) == "open":
                return [*path, room, nxt]
            if nxt not in state and (cycle := visit(nxt, [*path, room])):
                return cycle
        state[room] = "done"
        return None

    for room in ROOMS:
        if room not in state and (cycle := visit(room, [])):
            pytest.fail("rooms import each other in a cycle: " + " -> ".join(cycle))


def test_no_module_imports_a_room_by_its_bare_name():
    """Everywhere (rooms, tests, benchmarks, any other folder): gammapilot.<room>, never the
    top-level name <room>, which only resolves from inside the checkout and would load the
    room a second time under another name."""
    bad = []
    for path in python_files():
        tree = ast.parse(path.read_text(), filename=str(path))
        for line, module in _imported_modules(tree):
            if module.partition(".")[0] in ROOMS:
                bad.append(f"{path.relative_to(ROOT)}:{line}: imports {module}")
        for node in ast.walk(tree):  # importlib.import_module("room...") and the like
            if isinstance(node, ast.Call) and node.args and \
                    getattr(node.func, "attr", getattr(node.func, "id", None)) in (
                        "import_module", "find_spec", "__import__") and \
                    isinstance(node.args[0], ast.Constant) and \
                    str(node.args[0].value).partition(".")[0] in ROOMS:
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: imports "
                           f"{node.args[0].value}")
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


def test_common_depends_on_the_standard_library_contract_and_zenoh_only():
    # every image carries common/, the service's included; zenoh is imported only where a
    # session is built (common/zenoh_config.py), in images that open one
    allowed = set(sys.stdlib_module_names) | {"contract", "common", "zenoh"}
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


def test_pyproject_maps_every_room_under_the_namespace():
    """pyproject.toml's explicit package list and package-dir: gammapilot and each room (and
    any package folder inside a room) as gammapilot.<room>..., each mapped to its folder; every
    top-level package folder is a listed room; the CLI asks each room with a cli.py."""
    from gammapilot import cli

    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    want = {NAMESPACE} | {
        ".".join((NAMESPACE, room, *p.parent.relative_to(ROOT / room).parts))
        for room in ROOMS for p in (ROOT / room).rglob("__init__.py")
        if "__pycache__" not in p.parts}
    assert set(setuptools["packages"]) == want
    assert setuptools["package-dir"] == {f"{NAMESPACE}.{room}": room for room in ROOMS}
    folders = {p.parent.name for p in ROOT.glob("*/__init__.py")} - NOT_ROOMS
    assert folders == set(ROOMS), f"package folders not listed as rooms: {folders - set(ROOMS)}"
    assert set(cli.ROOMS) == {room for room in ROOMS if (ROOT / room / "cli.py").is_file()}


def test_top_level_layout_exists():
    for name in (*ROOMS, NAMESPACE, "tests", "docker", "benchmarks", "studies", "docs"):
        assert (ROOT / name).is_dir(), name
    for name in ("pyproject.toml", "README.md", "Makefile", ".ci/run", "docs/wire.md",
                 "configs/scan.toml", f"{NAMESPACE}/__init__.py", f"{NAMESPACE}/__main__.py",
                 f"{NAMESPACE}/cli.py"):
        assert (ROOT / name).is_file(), name
    assert not (ROOT / f"{NAMESPACE}.py").exists()  # a module beside the package would shadow it
