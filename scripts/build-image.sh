#!/usr/bin/env bash
# Build the service image from the Dockerfile with buildah, on a machine with no Docker engine and no
# registry to pull a base from (`make image`). What `docker build .` does, plus what such a machine needs:
#   - the base: a local Debian bookworm image made by scripts/make-base-image.sh (cached), unless
#     BASE_IMAGE names one you have (e.g. python:3.11-slim where a registry is reachable);
#   - pip's sources: this machine's pip configuration (`pip config list`: files and PIP_* variables) as
#     the build secret pip_conf, its CA bundle as the secret ca_bundle, and the local directories that
#     configuration points at (find-links, file:// indexes) mounted read-only into the build. None of it
#     is written into a layer (scripts/check-image.sh looks);
#   - `--format docker`: the OCI format has no HEALTHCHECK, buildah would drop it.
#
#   bash scripts/build-image.sh                 (IMAGE=localhost/silica:cpu)
#
# Settings (environment): IMAGE, TORCH_VARIANT (cpu), BASE_IMAGE, TORCH_INDEX_URL (passed on when set;
# empty = only pip's configured sources), PYTHON (python3: whose pip configuration is used),
# BUILDAH_LAYERS (true: layers are cached between builds), IMAGE_STORE_MAX_GB (12: past it, the
# untagged images earlier builds left are pruned after this one; each change of the source adds about
# 2.6 GB of layers, so a CI machine's disk would otherwise fill; the next build then redoes its pip steps).
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
IMAGE="${IMAGE:-localhost/silica:cpu}"
TORCH_VARIANT="${TORCH_VARIANT:-cpu}"
PYTHON="${PYTHON:-python3}"
export BUILDAH_LAYERS="${BUILDAH_LAYERS:-true}"
WORK="$(mktemp -d /tmp/silica-image.XXXXXX)"
trap 'rm -rf "$WORK"' EXIT

t0=$SECONDS
if [ -z "${BASE_IMAGE:-}" ]; then
  BASE_IMAGE=localhost/silica-base:bookworm
  BASE_IMAGE="$BASE_IMAGE" bash "$ROOT/scripts/make-base-image.sh"
fi
t_base=$((SECONDS - t0))

# this machine's pip configuration, as one file for the build, and what it points at on this disk
"$PYTHON" - "$WORK" <<'EOF'
import os
import shlex
import subprocess
import sys
from urllib.parse import unquote, urlparse

work = sys.argv[1]
out = subprocess.run([sys.executable, "-m", "pip", "config", "list"], check=True, capture_output=True, text=True).stdout
sections = {"global": {}, "install": {}}
env = {}
for line in out.splitlines():
    key, _, value = line.partition("=")
    section, _, name = key.rpartition(".")
    value = shlex.split(value)[0] if value else ""
    if section == ":env:":
        env[name] = value
    elif section in sections:
        sections[section][name] = value
options = {**sections["global"], **sections["install"], **env}
# the CA bundle travels as its own secret; a constraint file of this host's (e.g. a version cap) stays here
cert = options.pop("cert", None) or os.environ.get("PIP_CERT") or "/etc/ssl/certs/ca-certificates.crt"
dropped = [k for k in ("constraint", "client-cert") if options.pop(k, None)]
carried = {k: v for k, v in options.items() if k in {"index-url", "extra-index-url", "find-links", "trusted-host",
                                                      "timeout", "default-timeout", "retries", "no-index", "proxy"}}
with open(os.path.join(work, "pip.conf"), "w") as f:
    f.write("[global]\n" + "".join(f"{k} = {v}\n" for k, v in sorted(carried.items())))
mounts = set()
for key in ("find-links", "index-url", "extra-index-url"):
    for loc in carried.get(key, "").split():
        path = unquote(urlparse(loc).path) if loc.startswith("file:") else loc if loc.startswith("/") else None
        if path and os.path.exists(path):
            path = path.rstrip("/")
            # a file:// simple index links to its files with ../../ (PEP 503 layout): mount its parent
            mounts.add(os.path.dirname(path) if key != "find-links" and os.path.basename(path) == "simple" else path)
with open(os.path.join(work, "mounts"), "w") as f:
    f.write("".join(f"{m}\n" for m in sorted(mounts)))
with open(os.path.join(work, "ca"), "w") as f:
    f.write(cert if os.path.isfile(cert) else "")
print(f"build-image: pip configuration: {', '.join(f'{k}={v}' for k, v in sorted(carried.items())) or 'PyPI defaults'}"
      + (f" (left out: {', '.join(dropped)})" if dropped else ""))
EOF

revision="$(git -C "$ROOT" rev-parse HEAD 2>/dev/null || echo unknown)"
git -C "$ROOT" diff --quiet HEAD 2>/dev/null || revision="$revision-dirty"
args=(--isolation chroot --network host --format docker --layers
      -f "$ROOT/Dockerfile" -t "$IMAGE"
      --build-arg "BASE_IMAGE=$BASE_IMAGE" --build-arg "TORCH_VARIANT=$TORCH_VARIANT"
      --label "org.opencontainers.image.version=$(sed -n 's/^version = "\(.*\)"/\1/p' "$ROOT/pyproject.toml" | head -1)"
      --label "org.opencontainers.image.revision=$revision"
      --label "org.opencontainers.image.created=$(date -u +%Y-%m-%dT%H:%M:%SZ)"
      --secret "id=pip_conf,src=$WORK/pip.conf")
if [ -n "${TORCH_INDEX_URL+set}" ]; then args+=(--build-arg "TORCH_INDEX_URL=$TORCH_INDEX_URL"); fi
ca="$(cat "$WORK/ca")"
if [ -n "$ca" ]; then args+=(--secret "id=ca_bundle,src=$ca"); fi
while read -r m; do [ -z "$m" ] || args+=(-v "$m:$m:ro"); done < "$WORK/mounts"

echo "build-image: buildah bud -t $IMAGE (base $BASE_IMAGE, torch $TORCH_VARIANT)"
t1=$SECONDS
buildah bud "${args[@]}" "$ROOT"
t_build=$((SECONDS - t1))
size="$(buildah images --format '{{.Size}}' "$IMAGE" | head -1)"
store="$(buildah info --format '{{.store.GraphRoot}}')"
store_gb="$(du -s --block-size=1G "$store" 2>/dev/null | cut -f1 || echo 0)"
if [ "${store_gb:-0}" -gt "${IMAGE_STORE_MAX_GB:-12}" ]; then
  echo "build-image: $store holds ${store_gb} GB (> ${IMAGE_STORE_MAX_GB:-12}): pruning untagged images"
  buildah rmi --prune >/dev/null || true
fi
echo "build-image: $IMAGE built: base ${t_base} s, build ${t_build} s, total $((SECONDS - t0)) s; size $size"
