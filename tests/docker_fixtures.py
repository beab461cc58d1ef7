"""The Docker engine and the images the container tests share (tests/test_docker.py,
tests/test_compose_engine.py); the session-scoped fixtures in tests/conftest.py call these, so
one pytest run builds each image once.

The engine: DOCKER_HOST from the environment or from runs/ci-docker.env (written by
.ci/setup-docker.sh, which also names a locally made base image). A missing engine skips the
tests, and fails them when CI is set.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SERVICE_TAG = "gammapilot-service:test"
HARNESS_TAG = "gammapilot-harness:test"


def docker_env() -> tuple[dict[str, str], str]:
    """Environment for the docker CLI (and docker-compose) and the base image to build on."""
    env = dict(os.environ)
    base = os.environ.get("GAMMAPILOT_BASE_IMAGE", "")
    env_file = REPO / "runs" / "ci-docker.env"
    if env_file.is_file():
        for line in env_file.read_text().splitlines():
            key, _, value = line.partition("=")
            if key == "DOCKER_HOST" and value and "DOCKER_HOST" not in os.environ:
                env["DOCKER_HOST"] = value
            if key == "GAMMAPILOT_BASE_IMAGE" and value and not base:
                base = value
    env["DOCKER_BUILDKIT"] = "0"  # the classic builder needs no buildx plugin
    return env, base or "python:3.11-slim"


def docker(env, *args, timeout=120, check=True) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        ["docker", *args], env=env, capture_output=True, text=True, timeout=timeout
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"docker {' '.join(args[:3])} failed: {proc.stderr[-2000:]}")
    return proc


def missing(what: str, hint: str) -> None:
    """Skip the test, or fail it when CI is set (CI runs .ci/setup-docker.sh first)."""
    if os.environ.get("CI"):
        pytest.fail(f"{what} (CI is set; .ci/setup-docker.sh should provide it)")
    pytest.skip(f"{what}; {hint}")


def engine_or_skip() -> tuple[dict[str, str], str]:
    env, base = docker_env()
    ok = (
        shutil.which("docker") is not None
        and subprocess.run(["docker", "info"], env=env, capture_output=True, timeout=30).returncode
        == 0
    )
    if not ok:
        missing("no Docker engine answers", "run .ci/setup-docker.sh to make one")
    return env, base


def build_image(env, base: str, ctx: Path, dockerfile: str, tag: str,
                rooms: str | None = None, extras: str | None = None,
                wheelhouse: str = "wheelhouse") -> str:
    """Build docker/<dockerfile> from a fresh wheelhouse of this checkout (in `ctx`); returns
    the image's id, which the tests use rather than `tag` (another checkout's run may move
    the tag meanwhile). The wheels are reproducible (build-wheelhouse.sh fixes their
    timestamps), so unchanged code reuses Docker's layer cache."""
    wenv = dict(os.environ)
    if rooms is not None:
        wenv.update(ROOMS=rooms, EXTRAS=extras or "")
    subprocess.run(
        [str(REPO / "docker" / "build-wheelhouse.sh"), str(ctx / wheelhouse)],
        check=True, capture_output=True, timeout=600, env=wenv,
    )
    out = docker(
        env, "build", "-q", "-f", str(REPO / "docker" / dockerfile),
        "--build-arg", f"BASE_IMAGE={base}",
        *(["--build-arg", f"WHEELHOUSE={wheelhouse}"] if wheelhouse != "wheelhouse" else []),
        "-t", tag, str(ctx), timeout=1200,
    ).stdout.split()
    assert out and out[-1].startswith("sha256:"), out
    return out[-1]
