"""docker/compose.yaml: readable by Debian's docker-compose 1.29 (no top-level `name`), every
command it runs accepted by the CLI's own parser, every image built by one of its services,
every variable given a default, and the router from the service image itself.

No Docker engine is needed here; tests/test_compose_engine.py runs the file with docker-compose
against the engine, and tests/test_docker.py the service image alone.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import yaml  # the dev extra's pyyaml

from gammapilot import build_parser

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker" / "compose.yaml"
VARIABLE = re.compile(r"\$\{([A-Z0-9_]+)(:-([^}]*))?\}")
# what the Compose file format that docker-compose 1.29 validates allows at the top level
TOP_LEVEL_1_29 = {"version", "services", "networks", "volumes", "secrets", "configs"}


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _defaults(value: str) -> str:
    """${VAR:-default} replaced by its default, as Compose does with VAR unset."""
    return VARIABLE.sub(lambda m: m.group(3) or "", value)


def _entrypoint(dockerfile: str) -> list[str]:
    text = (ROOT / dockerfile).read_text()
    (line,) = [ln for ln in text.splitlines() if ln.startswith("ENTRYPOINT")]
    return json.loads(line.split(None, 1)[1])


def _argv(compose: dict, name: str) -> list[str]:
    """The command line a service's container runs, variables at their defaults."""
    svc = compose["services"][name]
    builders = {s["image"]: s["build"]["dockerfile"] for s in compose["services"].values()
                if "build" in s}
    entry = svc.get("entrypoint") or _entrypoint(builders[svc["image"]])
    return [_defaults(str(a)) for a in [*entry, *svc.get("command", [])]]


def test_the_file_is_in_the_format_docker_compose_1_29_reads(compose):
    assert set(compose) <= TOP_LEVEL_1_29, set(compose) - TOP_LEVEL_1_29
    assert "name" not in compose  # 1.29.2: "'name' does not match any of the regexes"
    assert {"router", "policy-a", "policy-b", "metrics", "rollout"} <= set(compose["services"])


def test_every_variable_has_a_default():
    missing = [m.group(0) for m in VARIABLE.finditer(COMPOSE.read_text()) if m.group(2) is None]
    assert missing == []


def test_every_image_is_built_by_a_service_and_every_dependency_exists(compose):
    services = compose["services"]
    built = {s["image"] for s in services.values() if "build" in s}
    assert {_defaults(i) for i in built} == {"gammapilot-service:latest",
                                             "gammapilot-harness:latest"}
    for name, svc in services.items():
        assert svc["image"] in built, name
        assert set(svc.get("depends_on", [])) <= set(services), name


@pytest.mark.parametrize("name", ["router", "policy-a", "policy-b", "metrics", "rollout"])
def test_each_command_is_accepted_by_the_cli(compose, name):
    argv = _argv(compose, name)
    assert argv[0] == "gammapilot"
    args = build_parser().parse_args(argv[1:])  # SystemExit (exit 2) on any unknown flag
    if name.startswith("policy"):
        assert args.command == "serve" and args.mode == "client"
        assert args.connect == ["tcp/127.0.0.1:7447"]  # the router's listen endpoint
        assert args.instance == name
    if name == "router":
        assert args.command == "router" and args.listen == ["tcp/127.0.0.1:7447"]
    if name in ("metrics", "rollout"):
        # they know only the router (metrics and rollout take one --connect)
        assert args.connect in ("tcp/127.0.0.1:7447", ["tcp/127.0.0.1:7447"])


def test_the_replicas_health_checks_are_cli_commands_and_ports_do_not_collide(compose):
    ports = set()
    for name in ("policy-a", "policy-b"):
        svc = compose["services"][name]
        check = [_defaults(a) for a in svc["healthcheck"]["test"]]
        assert check[:2] == ["CMD", "gammapilot"]
        health = build_parser().parse_args(check[2:])
        assert health.command == "health"
        # its own replica, not whichever answers first through the router
        assert health.instance == name
        ports.add(build_parser().parse_args(_argv(compose, name)[1:]).metrics_port)
    assert len(ports) == 2


def test_the_metrics_client_waits_for_every_summary_the_rollout_publishes(compose):
    """The rollout adds the expert and zero reference runs: 3 summaries per episode."""
    rollout = build_parser().parse_args(_argv(compose, "rollout")[1:])
    metrics = build_parser().parse_args(_argv(compose, "metrics")[1:])
    assert not rollout.no_references and rollout.policy == "service"
    assert metrics.expect == 3 * rollout.episodes
    # the image's user by default; the caller's uid:gid so the report is theirs
    assert _defaults(compose["services"]["metrics"]["user"]) == "10001:10001"
