"""The optional groups keep rerun-sdk (170 MB with its viewer) where it belongs: in the `viz`
extra only, pinned, out of `all` and out of the service and harness images."""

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
