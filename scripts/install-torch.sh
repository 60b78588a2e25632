#!/usr/bin/env bash
# Install torch's chosen build into a Python environment, whatever pip's configuration says, and
# prove it: the CPU build (the default) must come out with no CUDA and no nvidia-* package.
# Used by the Makefile (`make run`, `make test`), scripts/check_wheel.sh and the Dockerfile.
#
#   bash scripts/install-torch.sh PYTHON
#
# Settings (environment):
#   TORCH_VARIANT    cpu (default) or a CUDA build such as cu128
#   TORCH_VERSION    2.13.0
#   TORCH_INDEX_URL  PyTorch's index for the variant (https://download.pytorch.org/whl/$TORCH_VARIANT);
#                    empty = only pip's configured sources (a mirror, local wheels)
# The requirement names the build: torch==2.13.0+cpu on Linux x86_64 and Windows (where PyPI's plain
# torch==2.13.0 is a CUDA build), so no index or find-links directory can substitute another build.
# macOS and Linux aarch64 have no +cpu label (their CPU build is the plain version), so there the
# check after the install is what guards. When PyTorch's index cannot be reached, pip's configured
# sources are tried for the same requirement: it installs only if the same build is available there.
set -euo pipefail
PY="${1:?usage: install-torch.sh PYTHON}"
VARIANT="${TORCH_VARIANT:-cpu}"
VERSION="${TORCH_VERSION:-2.13.0}"
INDEX="${TORCH_INDEX_URL-https://download.pytorch.org/whl/$VARIANT}"
HERE="$(cd "$(dirname "$0")" && pwd)"

label="+$VARIANT"
if [ "$VARIANT" = cpu ]; then
  case "$("$PY" -c 'import platform; print(platform.system(), platform.machine())')" in
    "Linux x86_64" | "Linux AMD64" | Windows*) ;;
    *) label="" ;;
  esac
fi
spec="torch==$VERSION$label"

if "$PY" -c "import importlib.metadata as m, sys; sys.exit(0 if m.version('torch') == '$VERSION$label' else 1)" 2>/dev/null; then
  echo "install-torch: $spec already installed"
else
  reachable=""
  if [ -n "$INDEX" ]; then
    # one quick look at the index page (pip itself would retry an unreachable index for every package)
    if "$PY" - "$INDEX" <<'EOF'
import os, ssl, sys, urllib.request
cafile = os.environ.get("PIP_CERT") or None
try:
    ctx = ssl.create_default_context(cafile=cafile)
    urllib.request.urlopen(sys.argv[1].rstrip("/") + "/torch/", timeout=10, context=ctx).close()
except Exception as e:  # noqa: BLE001 (any failure means: not usable from here)
    print(f"install-torch: {sys.argv[1]} is not reachable ({type(e).__name__}: {e})", file=sys.stderr)
    sys.exit(1)
EOF
    then reachable=1; fi
  fi
  if [ -n "$reachable" ]; then
    echo "install-torch: $spec from $INDEX"
    "$PY" -m pip install -q "$spec" --index-url "$INDEX"
  else
    fallback=""
    [ -z "$INDEX" ] || fallback=" (falling back: $INDEX is out of reach)"
    echo "install-torch: $spec from pip's configured sources$fallback"
    if ! "$PY" -m pip install -q "$spec"; then
      echo "install-torch: $spec is not available: reach $INDEX, or set TORCH_INDEX_URL to a mirror of it," \
           "or put the wheel in a find-links directory (pip config)" >&2
      exit 1
    fi
  fi
fi

if [ "$VARIANT" = cpu ]; then
  "$PY" "$HERE/check_no_cuda.py"
fi
