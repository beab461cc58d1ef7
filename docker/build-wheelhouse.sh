#!/usr/bin/env bash
# Make the wheelhouse an image installs from: a wheel of gammapilot that carries only the rooms
# the image needs (as gammapilot.<room>, beside the package gammapilot with the CLI entry
# point), and wheels of their dependencies for CPython 3.11 on x86-64 Linux (the image's
# Python, whatever Python runs this script).
#
#   docker/build-wheelhouse.sh [OUT_DIR]      (default: wheelhouse/ at the repository root)
#
# ROOMS (folder names) and EXTRAS choose the image: the service (default) carries contract +
# common + service + models (the shipped policy) with the [service] extra; the rollout harness
# and metrics client image carries ROOMS="contract common sim_harness client" EXTRAS="sim metrics"
# (no torch in either).
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
OUT="$(mkdir -p "${1:-$ROOT/wheelhouse}" && cd "${1:-$ROOT/wheelhouse}" && pwd)"
PY="${PYTHON:-$ROOT/.venv/bin/python}"
[ -x "$PY" ] || PY=python3
STAGE="$(mktemp -d)"
trap 'rm -rf "$STAGE"' EXIT
ROOMS="${ROOMS:-contract common service models}"
EXTRAS="${EXTRAS:-service}"
cp -r "$ROOT/pyproject.toml" "$ROOT/gammapilot" "$STAGE/"
for room in $ROOMS; do cp -r "$ROOT/$room" "$STAGE/"; done
# pyproject.toml lists every room as gammapilot.<room> (package list and package-dir, one line
# each): the staged copy keeps only the rooms staged here.
"$PY" - "$STAGE/pyproject.toml" $ROOMS <<'PYEOF'
import re, sys
path, rooms = sys.argv[1], set(sys.argv[2:])
section, out = "", []
for line in open(path).read().splitlines(keepends=True):
    if line.startswith("["):
        section = line.strip()
    m = re.match(r'\s*"gammapilot\.(\w+)"', line)
    if section in ("[tool.setuptools]", "[tool.setuptools.package-dir]") and m \
            and m.group(1) not in rooms:
        continue
    out.append(line)
open(path, "w").write("".join(out))
PYEOF
[ -f "$ROOT/README.md" ] && cp "$ROOT/README.md" "$STAGE/"
find "$STAGE" -name __pycache__ -prune -exec rm -rf {} +
rm -f "$OUT"/gammapilot-*.whl
# Fixed zip timestamps: the same code gives the same wheel, so an image build that COPYs the
# wheelhouse reuses Docker's layer cache instead of reinstalling (tests/docker_fixtures.py).
export SOURCE_DATE_EPOCH="${SOURCE_DATE_EPOCH:-315532800}"
"$PY" -m pip wheel --quiet --no-deps --wheel-dir "$OUT" "$STAGE"
# The dependencies of the chosen extras, as binary wheels for the image's platform.
DEPS=$("$PY" - "$ROOT/pyproject.toml" $EXTRAS <<'PYEOF'
import sys, tomllib
p = tomllib.load(open(sys.argv[1], "rb"))["project"]
deps = list(p["dependencies"])
for extra in sys.argv[2:]:
    deps += p["optional-dependencies"][extra]
print("\n".join(dict.fromkeys(deps)))
PYEOF
)
mapfile -t DEP_LIST <<< "$DEPS"
"$PY" -m pip download --quiet --dest "$OUT" --only-binary=:all: \
  --python-version 3.11 --implementation cp --abi cp311 --abi abi3 --abi none \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform any \
  "${DEP_LIST[@]}"
echo "wheelhouse: $OUT ($(ls "$OUT" | wc -l) wheels, $(du -sh "$OUT" | cut -f1))"
