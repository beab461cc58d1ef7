"""Each optional group (pyproject's extras service, client, metrics, sim, train, export) runs
alone.

Fast: the CLI runs in subprocesses where a sitecustomize on PYTHONPATH blocks the import of
every dependency the group would not install (the other groups' distributions, less what the
group's own pulls in); each command of the group must start (its --help, and a call that gets
past its imports to a one-line input error), and each foreign command must name its extra.
Also fast: the wheel holds the one package gammapilot (the rooms as its subpackages) and,
installed alone into a fresh venv, nothing else is importable from it.
Slow: each group installed into a fresh venv from pip's cache/index, its commands run there.
"""

from __future__ import annotations

import importlib.metadata as md
import json
import os
import re
import subprocess
import sys
import tomllib
from functools import cache
from pathlib import Path

import pytest
from packaging.requirements import Requirement

import gammapilot

ROOT = Path(__file__).resolve().parents[1]
GROUPS = ("service", "client", "metrics", "sim", "train", "export", "lerobot")

# distribution -> import name, where they differ (checked against pyproject.toml below)
IMPORT_NAME = {
    "eclipse-zenoh": "zenoh", "prometheus-client": "prometheus_client", "pin": "pinocchio",
    "pin-pink": "pink", "opencv-python-headless": "cv2", "pillow": "PIL",
    "fast-simplification": "fast_simplification", "imageio-ffmpeg": "imageio_ffmpeg",
    "rerun-sdk": "rerun",
}

# Each command with a call that gets past its handler's imports and ends in a known one-line
# input error (or succeeds): (arguments, exit code, a fragment of stderr). Every command the
# CLI knows is here (test_every_command_has_a_probe).
PROBES = {
    "spec": ([], 0, ""),
    "wire": (["check", "/nonexistent/x.safetensors"], 1, "message file not found"),
    "serve": (["--model", "/nonexistent/x.onnx", "--metrics-port", "0"], 1, "does not exist"),
    "health": (["--connect", "tcp/127.0.0.1:1", "--timeout", "0.2"], 1, "unhealthy"),
    "router": (["--listen", "tcp/127.0.0.1:99999"], 1, "0..65535"),
    "metrics": (["--connect", "bogus"], 1, "not a Zenoh endpoint"),
    "scene": (["show", "--scene", "9"], 1, "built-in scenes are 0..4"),
    "generate": (["--scenes", "9"], 1, "built-in scenes are 0..4"),
    "rollout": (["--scene", "9", "--policy", "expert"], 1, "built-in scenes are 0..4"),
    "train": (["/nonexistent/x.h5"], 1, "dataset file not found"),
    "evaluate": (["/nonexistent/run"], 1, "not a checkpoint folder"),
    "export": (["/nonexistent/run"], 1, "not a checkpoint folder"),
    "dagger": (["/nonexistent/x.h5", "--init", "/nonexistent/run"], 1, "dataset file not found"),
    "view": (["/nonexistent/x.h5", "--out", "x.rrd"], 1, "dataset file not found"),
    "closed-loop": (["--model", "/nonexistent/x.onnx"], 1, "does not exist"),
    "pipeline": (["/nonexistent/recipe.toml"], 1, "no such file"),
    "dataset": (["export", "/nonexistent/x.h5", "--out", "x"], 1, "dataset file not found"),
}

BLOCKER = '''\
"""Test blocker: imports of the top-level modules in GAMMAPILOT_TEST_BLOCK fail, as if their
distributions were not installed."""
import os
import sys

_BLOCKED = frozenset(filter(None, os.environ.get("GAMMAPILOT_TEST_BLOCK", "").split(",")))


class _Blocker:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in _BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r} (blocked)", name=name)
        return None


sys.meta_path.insert(0, _Blocker())
'''


def norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


@cache
def pyproject_extras() -> dict[str, list[Requirement]]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = {g: [Requirement(r) for r in reqs]
              for g, reqs in project["optional-dependencies"].items()}
    extras["base"] = [Requirement(r) for r in project["dependencies"]]
    return extras


def closure(reqs: list[Requirement]) -> set[str]:
    """The installed distributions `reqs` pull in, transitively (markers evaluated, the extras
    a requirement names followed)."""
    seen: set[tuple[str, frozenset[str]]] = set()
    dists: set[str] = set()
    todo = list(reqs)
    while todo:
        req = todo.pop()
        key = (norm(req.name), frozenset(req.extras))
        if key in seen:
            continue
        seen.add(key)
        try:
            sub = md.requires(req.name) or []
        except md.PackageNotFoundError:
            continue
        dists.add(norm(req.name))
        for text in sub:
            r = Requirement(text)
            if r.marker is None or any(r.marker.evaluate({"extra": e})
                                       for e in (*req.extras, "")):
                todo.append(r)
    return dists


@cache
def modules_of() -> dict[str, set[str]]:
    """distribution (normalised) -> its top-level import names."""
    out: dict[str, set[str]] = {}
    for module, dists in md.packages_distributions().items():
        for d in dists:
            out.setdefault(norm(d), set()).add(module)
    return out


def group_modules(dists: set[str]) -> set[str]:
    return {m for d in dists for m in modules_of().get(d, ())}


def blocked_for(groups: tuple[str, ...]) -> list[str]:
    """What a venv holding only `groups` (and the base dependencies) would lack."""
    extras = pyproject_extras()
    own = closure([r for g in ("base", *groups) for r in extras[g]])
    allowed = group_modules(own) | {m for g in groups for m in gammapilot.EXTRA_MODULES[g]}
    allowed |= set(sys.stdlib_module_names) | {"gammapilot"}  # the rooms are under it
    everything = closure([r for g in (*GROUPS, "viz") for r in extras[g]])
    foreign = group_modules(everything - own)
    foreign |= {m for g in gammapilot.EXTRA_MODULES if g not in groups
                for m in gammapilot.EXTRA_MODULES[g]}
    return sorted(m for m in foreign - allowed if not m.startswith("_"))


def write_blocker(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "sitecustomize.py").write_text(BLOCKER)
    return folder


# Runs gammapilot.main on each argument list of argv[1] (JSON) in this one process, stdout and
# stderr captured, and prints [[args, exit code, stdout, stderr], ...] as JSON: one start-up
# per group instead of one per command (the handlers' imports are what is tested, and a
# blocked module stays blocked however often it is asked for).
DRIVER = """
import contextlib, io, json, sys, traceback
import gammapilot
results = []
for args in json.loads(sys.argv[1]):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = gammapilot.main(args)
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except BaseException:
            traceback.print_exc()
            code = 1
    results.append([args, code, out.getvalue(), err.getvalue()])
print(json.dumps(results))
"""


def cli_env(block: list[str], blocker: Path) -> dict[str, str]:
    env = {**os.environ, "GAMMAPILOT_TEST_BLOCK": ",".join(block),
           "PYTHONPATH": os.pathsep.join([str(blocker), str(ROOT)])}
    env.pop("GAMMAPILOT_DEBUG", None)
    return env


def run_cli(args: list[str], block: list[str], blocker: Path, cwd: Path):
    """`python -m gammapilot ARGS` with `block` blocked."""
    return subprocess.run([sys.executable, "-m", "gammapilot", *args], capture_output=True,
                          text=True, timeout=120, env=cli_env(block, blocker), cwd=cwd)


def run_many(jobs: list[list[str]], block: list[str], blocker: Path, cwd: Path):
    """{tuple(args): CompletedProcess-like} for each job, all in one blocked process."""
    out = subprocess.run([sys.executable, "-c", DRIVER, json.dumps(jobs)], capture_output=True,
                         text=True, timeout=300, env=cli_env(block, blocker), cwd=cwd)
    assert out.returncode == 0, out.stderr[-3000:]
    return {tuple(args): subprocess.CompletedProcess(args, code, so, se)
            for args, code, so, se in json.loads(out.stdout.splitlines()[-1])}


def commands_of(groups: tuple[str, ...]) -> list[str]:
    return [c for c in PROBES if set(gammapilot.COMMAND_EXTRAS.get(c, ())) <= set(groups)]


def installed_groups(help_text: str) -> set[str]:
    """The groups `gammapilot --help` names on its "installed groups:" line."""
    line = next(x for x in help_text.splitlines() if x.startswith("installed groups:"))
    return set(re.findall(r"\w+", line.partition(":")[2])) - {"none", "spec", "and", "wire",
                                                               "only"}


def groups_within(groups: tuple[str, ...], block: list[str]) -> set[str]:
    """`groups` and every other group whose modules they install too (the client SDK's zenoh
    comes with service, metrics and sim): what --help lists as installed."""
    return set(groups) | {g for g, mods in gammapilot.EXTRA_MODULES.items()
                          if not set(mods) & set(block)}


def test_extra_modules_match_pyproject():
    extras = pyproject_extras()
    for g in (*GROUPS, "viz"):
        names = {IMPORT_NAME.get(norm(r.name), norm(r.name).replace("-", "_"))
                 for r in extras[g]}
        assert names == set(gammapilot.EXTRA_MODULES[g]), g
    # viz (Rerun recordings) is an extra outside the deployable groups the matrix installs
    assert set(gammapilot.EXTRA_MODULES) == set(GROUPS) | {"viz"}


def test_every_command_has_a_probe():
    parser = gammapilot.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert set(sub.choices) | set(parser.missing_commands) == set(PROBES)
    assert set(gammapilot.COMMAND_EXTRAS) == set(PROBES) - {"spec", "wire"}


def test_the_blocker_blocks(tmp_path):
    blocker = write_blocker(tmp_path / "blocker")
    out = run_cli(["serve", "--model", "x.onnx"], ["zenoh"], blocker, tmp_path)
    assert out.returncode == 1
    assert out.stderr.strip() == ("gammapilot serve: not installed here: it needs the "
                                  "'service' extra (missing: zenoh); pip install "
                                  "'gammapilot[service]'")


def test_light_modules_stay_light():
    """health and router need zenoh, not onnxruntime; DAgger's in-process rollouts use
    client.scan_policy without zenoh; the Zenoh config builder imports neither."""
    code = ("import sys, gammapilot.service.health, gammapilot.service.router, "
            "gammapilot.client.scan_policy, gammapilot.common.zenoh_config; "
            "print(sorted({'onnxruntime', 'torch', 'prometheus_client'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr
    code = ("import sys, gammapilot.client.scan_policy, gammapilot.common.zenoh_config; "
            "print('zenoh' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    assert out.stdout.strip() == "False", out.stdout + out.stderr


def test_the_client_sdk_imports_with_numpy_and_zenoh_alone(tmp_path):
    """PolicyClient and the scan policy import where only the `client` group (zenoh) is
    installed: the metrics client's dependencies blocked, and every other group's."""
    metrics_only = ["matplotlib", "shapely", "imageio", "scipy", "tqdm"]
    block = sorted(set(blocked_for(("client",))) | set(metrics_only))
    blocker = write_blocker(tmp_path / "blocker")
    code = ("import sys, client, client.policy_client, client.scan_policy; client.PolicyClient; "
            f"print(sorted(set({metrics_only!r}) & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, env=cli_env(block, blocker), cwd=tmp_path)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr


# the installs a user makes: each group alone, none, and what DAgger needs
MATRIX = [(), *((g,) for g in GROUPS), ("sim", "train")]


@pytest.mark.parametrize("groups", MATRIX, ids=lambda g: "+".join(g) or "base")
def test_each_group_runs_alone(groups, tmp_path):
    block = blocked_for(groups)
    blocker = write_blocker(tmp_path / "blocker")
    mine = commands_of(groups)
    foreign = [c for c in PROBES if c not in mine]

    jobs = [["--version"]]
    jobs += [[c, "--help"] for c in mine] + [[c, *PROBES[c][0]] for c in mine]
    jobs += [[c] for c in foreign]
    results = run_many(jobs, block, blocker, tmp_path)
    results[("--help",)] = run_cli(["--help"], block, blocker, tmp_path)  # the real entry
    problems = []
    for args, out in results.items():
        text = out.stdout + out.stderr
        if "Traceback" in text or "internal error" in text or "needs the module" in text:
            problems.append(f"{list(args)}: {text.strip()[-400:]}")
    help_text = results[("--help",)].stdout
    assert installed_groups(help_text) == groups_within(groups, block)
    for c in mine:
        assert results[(c, "--help")].returncode == 0, (c, results[(c, "--help")].stderr)
        assert re.search(rf"^    {c}\b", help_text, re.M), f"{c} not listed in --help"
        args, rc, fragment = PROBES[c]
        out = results[(c, *args)]
        if out.returncode != rc or fragment not in out.stderr:
            problems.append(f"{c} {args}: exit {out.returncode}: {out.stderr.strip()[-400:]}")
    for c in foreign:
        out = results[(c,)]
        hint = gammapilot.install_hint(c)
        assert out.returncode == 1 and hint in out.stderr and out.stderr.count("\n") == 1, (
            c, out.stderr)
        assert not re.search(rf"^    {c}\b", help_text, re.M), f"{c} listed though missing"
        assert c in help_text.partition("not installed here")[2], f"{c} not named in --help"
    assert not problems, "\n".join(problems)


# --- the real thing: each group in its own fresh venv ---------------------------------------

def _sh(cmd: list[str], cwd: Path, timeout: float = 900, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout, env=env)


@pytest.fixture(scope="module")
def project_wheel(tmp_path_factory) -> Path:
    """gammapilot's wheel, built once from the tracked files (the work tree stays clean)."""
    src = tmp_path_factory.mktemp("src")
    files = _sh(["git", "ls-files", "-co", "--exclude-standard"], ROOT).stdout.split()
    for name in files:
        if (ROOT / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            (src / name).write_bytes((ROOT / name).read_bytes())
    out = tmp_path_factory.mktemp("wheel")
    res = _sh([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
               "-w", out, src], src)  # this venv's setuptools: nothing fetched for the build
    assert res.returncode == 0, res.stderr[-3000:]
    (wheel,) = out.glob("gammapilot-*.whl")
    return wheel


def fresh_venv(where: Path, wheel: Path, groups: str) -> Path:
    """A new venv holding gammapilot[groups] and nothing else; its bin/ folder."""
    res = _sh([sys.executable, "-m", "venv", "--without-pip", where], ROOT)
    assert res.returncode == 0, res.stderr
    # this venv's pip installs into the new one (no ensurepip: a minute saved per venv)
    # --no-compile: byte-compiling torch and sympy is most of an install's time here
    pip = [sys.executable, "-m", "pip", "--python", where / "bin" / "python", "install", "-q",
           "--no-compile", "--disable-pip-version-check"]
    res = _sh([*pip, "-c", ROOT / "constraints.txt", f"gammapilot[{groups}] @ {wheel.as_uri()}"],
              ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    return where / "bin"


# Run by the fresh venv's python outside the checkout: which of the rooms (argv[1], JSON) are
# found under gammapilot, which by their bare names, and whether the entry point resolves.
FIND_ROOMS = """
import importlib.util, json, sys
rooms = json.loads(sys.argv[1])
from gammapilot import main
print(json.dumps({
    "namespaced": [r for r in rooms if importlib.util.find_spec("gammapilot." + r)],
    "bare": [r for r in rooms if importlib.util.find_spec(r)],
    "main": callable(main),
    "where": importlib.util.find_spec("gammapilot").origin,
}))
"""


def test_the_wheel_installs_one_namespace(project_wheel, tmp_path):
    """The wheel holds the package gammapilot (every module of every room under it, the CLI)
    and its dist-info, nothing else; installed alone (no dependencies) into a fresh venv, each
    room is found as gammapilot.<room> from outside the checkout, and none by its bare name."""
    import zipfile

    rooms = gammapilot.ROOMS
    names = zipfile.ZipFile(project_wheel).namelist()
    dist_info = re.compile(r"gammapilot-[^/]+\.dist-info/")
    assert [n for n in names if not (n.startswith("gammapilot/") or dist_info.match(n))] == []
    want = {"gammapilot/__init__.py", "gammapilot/__main__.py", "gammapilot/cli.py"}
    for room in rooms:
        want |= {f"gammapilot/{p.relative_to(ROOT).as_posix()}"
                 for p in (ROOT / room).rglob("*.py") if "__pycache__" not in p.parts}
    assert want - set(names) == set()
    meta = {n.rpartition("/")[2]: n for n in names if dist_info.match(n)}
    wheel = zipfile.ZipFile(project_wheel)
    assert wheel.read(meta["top_level.txt"]).decode().split() == ["gammapilot"]
    assert "gammapilot = gammapilot:main" in wheel.read(meta["entry_points.txt"]).decode()

    venv = tmp_path / "venv"
    assert _sh([sys.executable, "-m", "venv", "--without-pip", venv], tmp_path).returncode == 0
    res = _sh([sys.executable, "-m", "pip", "--python", venv / "bin" / "python", "install",
               "-q", "--no-deps", "--no-compile", "--disable-pip-version-check", project_wheel],
              tmp_path, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert (venv / "bin" / "gammapilot").is_file()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    out = _sh([venv / "bin" / "python", "-c", FIND_ROOMS, json.dumps(rooms)], tmp_path,
              timeout=60, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    found = json.loads(out.stdout)
    assert found["namespaced"] == list(rooms)
    assert found["bare"] == []
    assert found["main"] is True
    assert Path(found["where"]).is_relative_to(venv)


@pytest.mark.slow
@pytest.mark.timeout(3600)
@pytest.mark.skipif(os.environ.get("GAMMAPILOT_SKIP_INSTALL_TEST") == "1",
                    reason="GAMMAPILOT_SKIP_INSTALL_TEST=1")
def test_each_group_installs_into_a_fresh_venv_and_runs(project_wheel, tmp_path):
    """train -> export -> service -> client -> metrics -> sim, each in its own venv: a tiny
    model is trained in the train venv, exported in the export venv, served and health-checked
    in the service venv; the client venv imports the SDK; the metrics venv's metrics client
    listens and reports that nothing came; the sim venv renders a scene. Each venv also runs
    every probe of its commands."""
    import shutil

    from tests.service_fixtures import endpoint, free_port
    from tests.synthetic_h5 import write_synthetic

    data = write_synthetic(tmp_path / "small.h5", n_demos=6, steps=12, size=32, seed=1)
    run, onnx = tmp_path / "run", tmp_path / "policy.onnx"
    failures = []

    def check(bin_: Path, args: list, rc: int = 0, fragment: str = "", timeout: float = 300):
        out = _sh([bin_ / "gammapilot", *args], tmp_path, timeout)
        if out.returncode != rc or fragment not in out.stdout + out.stderr or \
                "Traceback" in out.stderr:
            failures.append(f"{bin_.parent.name}: gammapilot {' '.join(map(str, args))}: exit "
                            f"{out.returncode}: {(out.stdout + out.stderr).strip()[-600:]}")
        return out

    for group in ("train", "export", "service", "client", "metrics", "sim"):
        venv = tmp_path / f"venv-{group}"
        bin_ = fresh_venv(venv, project_wheel, group)
        listed = check(bin_, ["--help"], 0, "installed groups:").stdout
        if group not in installed_groups(listed):
            failures.append(f"{group}: --help does not list it as installed: {listed[-600:]}")
        for c in commands_of((group,)):
            args, rc, fragment = PROBES[c]
            check(bin_, [c, *args], rc, fragment)
        for c in PROBES:
            if c not in commands_of((group,)):
                check(bin_, [c], 1, gammapilot.install_hint(c))
                assert f"\n    {c} " not in listed, (group, c)
        if group == "train":
            check(bin_, ["train", data, "--config", "tiny", "--epochs", "1", "--out", run,
                         "--quiet", "--threads", "1"], 0, "run_dir")
        elif group == "export":
            check(bin_, ["export", run, "--out", onnx, "--samples", "2", "--quiet"], 0, "onnx")
        elif group == "service":
            port = free_port()
            serve = subprocess.Popen([bin_ / "gammapilot", "serve", "--model", onnx, "--listen",
                                      endpoint(port), "--metrics-port", "0", "--log-level",
                                      "warning"], cwd=tmp_path, stderr=subprocess.PIPE, text=True)
            try:
                check(bin_, ["health", "--connect", endpoint(port), "--wait", "60"], 0,
                      '"healthy": true', timeout=90)
            finally:
                serve.terminate()
                _, err = serve.communicate(timeout=30)
            if serve.returncode != 0:
                failures.append(f"service: serve exited {serve.returncode}: {err[-600:]}")
        elif group == "client":
            sdk = _sh([bin_ / "python", "-c", "import gammapilot.client.policy_client, "
                       "gammapilot.client.scan_policy"], tmp_path)
            if sdk.returncode != 0:
                failures.append(f"client: the SDK does not import: {sdk.stderr[-600:]}")
        elif group == "metrics":
            check(bin_, ["metrics", "--connect", endpoint(free_port()), "--timeout-s", "1",
                         "--out-dir", tmp_path / "report"], 1, "no episode summaries arrived")
        elif group == "sim":
            check(bin_, ["scene", "show", "--out", tmp_path / "scene.png", "--cache-dir",
                         tmp_path / "scenes"], 0, "scene")
        shutil.rmtree(venv)  # a venv with torch is about 1 GB
    assert not failures, "\n".join(failures)
