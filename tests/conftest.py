"""Shared fixtures for the training/export tests: small synthetic demonstration files."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

from tests.synthetic_h5 import write_synthetic

# The tiny models gain nothing from a second thread, and on a shared 2-core machine two OpenMP
# pools spinning against each other make them many times slower.
torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]


def pytest_configure(config):
    """The code under test is this checkout's: gammapilot comes from here, and so must each
    room gammapilot.<room>, which an editable install maps to its folders (pyproject's
    package-dir). An install of another checkout would map the rooms there.

    numba's compiled fits (client/_fits.py) are cached under a temporary folder, not beside
    the source (the tests' subprocesses inherit it).
    """
    import os
    import tempfile

    os.environ.setdefault("NUMBA_CACHE_DIR", tempfile.mkdtemp(prefix="gammapilot-numba-"))
    from gammapilot import cli

    wrong = []
    for name in ("gammapilot", *(f"gammapilot.{room}" for room in cli.ROOMS)):
        spec = importlib.util.find_spec(name)
        where = Path(spec.origin).resolve() if spec and spec.origin else None
        if where is None or not where.is_relative_to(ROOT):
            wrong.append(f"{name}: {where or 'not installed'}")
    if wrong:
        raise pytest.UsageError(
            f"not this checkout's code ({ROOT}): " + "; ".join(wrong) + ". Install this "
            "checkout into the venv that runs the tests: pip install -e '.[all,dev]'")


@pytest.fixture(scope="session")
def small_h5(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 demonstrations x 20 frames at 32x32 (6/2/4 split)."""
    return write_synthetic(
        tmp_path_factory.mktemp("data") / "small.h5", n_demos=12, steps=20, size=32, seed=1
    )


@pytest.fixture(scope="session")
def learn_h5(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """40 demonstrations x 20 frames at 32x32: enough for the tiny config to learn."""
    return write_synthetic(
        tmp_path_factory.mktemp("data") / "learn.h5", n_demos=40, steps=20, size=32, seed=2
    )


@pytest.fixture(scope="session")
def sim_cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A working directory for the sim tests: the worlds write their scene and robot caches
    under the relative runs/scenes and runs/robot, so here they land in pytest's tmp dir (one
    per session, shared by the modules), never in the repository's runs/."""
    return tmp_path_factory.mktemp("sim-cwd")


@pytest.fixture(scope="module")
def in_sim_cache_dir(sim_cache_dir: Path):
    """Run the module's tests with `sim_cache_dir` as the working directory."""
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(sim_cache_dir)
        yield sim_cache_dir


@pytest.fixture(scope="session")
def docker_engine():
    """(environment for the docker CLI, base image); skips without an engine unless CI."""
    from tests.docker_fixtures import engine_or_skip

    return engine_or_skip()


@pytest.fixture(scope="session")
def service_image(docker_engine, tmp_path_factory) -> str:
    """The id of docker/Dockerfile.service built from this checkout (once per session)."""
    from tests.docker_fixtures import SERVICE_TAG, build_image

    env, base = docker_engine
    return build_image(env, base, tmp_path_factory.mktemp("ctx-service"),
                       "Dockerfile.service", SERVICE_TAG)


@pytest.fixture(scope="session")
def harness_image(docker_engine, tmp_path_factory) -> str:
    """The id of docker/Dockerfile.harness (rollout harness + metrics client), once per session."""
    from tests.docker_fixtures import HARNESS_TAG, build_image

    env, base = docker_engine
    return build_image(env, base, tmp_path_factory.mktemp("ctx-harness"), "Dockerfile.harness",
                       HARNESS_TAG, rooms="contract common sim_harness client",
                       extras="sim metrics",
                       wheelhouse="wheelhouse-harness")
