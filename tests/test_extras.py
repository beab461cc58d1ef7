"""The optional groups keep rerun-sdk (170 MB with its viewer) where it belongs: in the `viz`
extra only, pinned, out of `all` and out of the service and harness images; the client SDK's
group holds zenoh alone, the metrics client's the rest."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXTRAS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]


def test_rerun_is_in_the_viz_extra_only():
    holding = {name for name, deps in EXTRAS.items() if any(d.startswith("rerun") for d in deps)}
    assert holding == {"viz"}
    assert "viz" not in EXTRAS["all"][0]


def test_rerun_is_pinned_to_the_release_the_reader_api_was_checked_on():
    (spec,) = [d for d in EXTRAS["viz"] if d.startswith("rerun-sdk")]
    pin = re.search(r"^rerun-sdk==(\S+)$", (ROOT / "constraints.txt").read_text(), re.M)
    assert pin and pin.group(1).startswith("0.41.") and spec == "rerun-sdk>=0.41,<0.42"


def test_the_images_install_no_viz():
    for name in ("Dockerfile.service", "Dockerfile.harness"):
        installs = re.findall(r'"gammapilot\[([^\]]*)\]"', (ROOT / "docker" / name).read_text())
        assert installs and all("viz" not in i and "all" not in i for i in installs), name


def test_the_client_sdk_group_is_zenoh_alone_and_the_metrics_client_has_its_own():
    # a robot's code installs gammapilot[client] for PolicyClient and the scan policy; the
    # report's plotting, geometry, video and localisation stack is the metrics group's
    assert EXTRAS["client"] == ["eclipse-zenoh>=1.0,<2"]
    names = {re.match(r"[A-Za-z0-9_.\-]+", d).group(0) for d in EXTRAS["metrics"]}
    assert names == {"eclipse-zenoh", "matplotlib", "shapely", "imageio", "imageio-ffmpeg",
                     "tqdm", "scipy", "numba"}


def test_all_holds_every_deployable_group():
    (spec,) = EXTRAS["all"]
    groups = set(re.fullmatch(r"gammapilot\[([^\]]*)\]", spec).group(1).split(","))
    assert groups == set(EXTRAS) - {"all", "viz", "dev"}
