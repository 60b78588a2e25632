#!/usr/bin/env bash
# Build the silica-client wheel (clients/pyproject.toml) from a staged copy: the SDK plus the parts of
# silica_core it speaks (errors, wire/, maths/, ros/), nothing of the model or the service.
#   bash scripts/build_client_wheel.sh [OUT_DIR]     (default: dist/)
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
OUT="$(mkdir -p "${1:-$ROOT/dist}" && cd "${1:-$ROOT/dist}" && pwd)"
PYTHON="${PYTHON:-python3}"
STAGE="$(mktemp -d /tmp/silica-client.XXXXXX)"
trap 'rm -rf "$STAGE"' EXIT
cp "$ROOT/clients/pyproject.toml" "$STAGE/"
cp -r "$ROOT/clients/silica_client" "$STAGE/"
mkdir -p "$STAGE/silica_core"
cp "$ROOT/silica_core/__init__.py" "$ROOT/silica_core/errors.py" "$ROOT/silica_core/jit.py" "$STAGE/silica_core/"
cp -r "$ROOT/silica_core/wire" "$ROOT/silica_core/maths" "$ROOT/silica_core/ros" "$STAGE/silica_core/"
find "$STAGE" -name __pycache__ -prune -exec rm -rf {} +
"$PYTHON" -m pip wheel -q --no-deps -w "$OUT" "$STAGE"
ls "$OUT"/silica_client-*.whl
