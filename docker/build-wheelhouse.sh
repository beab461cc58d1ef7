#!/usr/bin/env bash
# Make the wheelhouse the service image installs from: a wheel of gammapilot that carries only
# contract/ and service/ (plus the CLI entry point), and wheels of their dependencies for
# CPython 3.11 on x86-64 Linux (the image's Python, whatever Python runs this script).
#
#   docker/build-wheelhouse.sh [OUT_DIR]      (default: wheelhouse/ at the repository root)
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
OUT="$(mkdir -p "${1:-$ROOT/wheelhouse}" && cd "${1:-$ROOT/wheelhouse}" && pwd)"
PY="${PYTHON:-$ROOT/.venv/bin/python}"
[ -x "$PY" ] || PY=python3
STAGE="$(mktemp -d)"
trap 'rm -rf "$STAGE"' EXIT
cp -r "$ROOT/pyproject.toml" "$ROOT/gammapilot.py" "$ROOT/contract" "$ROOT/service" "$STAGE/"
[ -f "$ROOT/README.md" ] && cp "$ROOT/README.md" "$STAGE/"
find "$STAGE" -name __pycache__ -prune -exec rm -rf {} +
rm -f "$OUT"/gammapilot-*.whl
"$PY" -m pip wheel --quiet --no-deps --wheel-dir "$OUT" "$STAGE"
# The dependencies of the [service] extra, as binary wheels for the image's platform.
DEPS=$("$PY" - "$ROOT/pyproject.toml" <<'PYEOF'
import sys, tomllib
p = tomllib.load(open(sys.argv[1], "rb"))["project"]
print("\n".join(p["dependencies"] + p["optional-dependencies"]["service"]))
PYEOF
)
mapfile -t DEP_LIST <<< "$DEPS"
"$PY" -m pip download --quiet --dest "$OUT" --only-binary=:all: \
  --python-version 3.11 --implementation cp --abi cp311 --abi abi3 --abi none \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform any \
  "${DEP_LIST[@]}"
echo "wheelhouse: $OUT ($(ls "$OUT" | wc -l) wheels, $(du -sh "$OUT" | cut -f1))"
