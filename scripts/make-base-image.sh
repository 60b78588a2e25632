#!/usr/bin/env bash
# A local stand-in for `python:3.11-slim` where no registry image can be pulled: Debian bookworm
# (python3 is 3.11) made by mmdebstrap from the Debian mirror, imported into buildah's local storage as
# $BASE_IMAGE. The Dockerfile takes it with `--build-arg BASE_IMAGE=localhost/silica-base:bookworm`
# (scripts/build-image.sh does). Cached: an image whose recipe label matches this script and its
# settings is kept, so only the first run on a machine pays for mmdebstrap (about 2-3 minutes).
#
#   bash scripts/make-base-image.sh            (needs root, buildah and mmdebstrap: make image-deps)
#
# Settings (environment): BASE_IMAGE (localhost/silica-base:bookworm), DEBIAN_SUITE (bookworm),
# DEBIAN_MIRROR (http://deb.debian.org/debian), DEBIAN_SECURITY_MIRROR (http://deb.debian.org/debian-security).
set -euo pipefail
BASE_IMAGE="${BASE_IMAGE:-localhost/silica-base:bookworm}"
SUITE="${DEBIAN_SUITE:-bookworm}"
MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
SECURITY_MIRROR="${DEBIAN_SECURITY_MIRROR:-http://deb.debian.org/debian-security}"
# what python:3.11-slim has that the Dockerfile uses: python and venv (pip comes from ensurepip),
# the CA certificates, useradd/groupadd (passwd, in minbase); `python` is python3 (python-is-python3)
PACKAGES="python3,python3-venv,python-is-python3,ca-certificates"

recipe="$( { cat "$0"; echo "$BASE_IMAGE $SUITE $MIRROR $SECURITY_MIRROR $PACKAGES"; } | sha256sum | cut -c1-16)"
have="$(buildah inspect --type image --format '{{index .OCIv1.Config.Labels "ai.silica.base.recipe"}}' \
        "$BASE_IMAGE" 2>/dev/null || true)"
if [ "$have" = "$recipe" ]; then
  echo "base image: $BASE_IMAGE is cached (recipe $recipe)"
  exit 0
fi

WORK="$(mktemp -d /tmp/silica-base.XXXXXX)"
CTR=""
cleanup() {
  if [ -n "$CTR" ]; then buildah rm "$CTR" >/dev/null 2>&1 || true; fi
  rm -rf "$WORK"
}
trap cleanup EXIT

echo "base image: mmdebstrap $SUITE ($PACKAGES) from $MIRROR"
t0=$SECONDS
# slim like Debian's -slim images: no docs, man pages or translations; no apt lists left behind
mmdebstrap --quiet --variant=minbase --include="$PACKAGES" \
  --dpkgopt='path-exclude=/usr/share/doc/*' --dpkgopt='path-include=/usr/share/doc/*/copyright' \
  --dpkgopt='path-exclude=/usr/share/man/*' --dpkgopt='path-exclude=/usr/share/info/*' \
  --dpkgopt='path-exclude=/usr/share/locale/*' --dpkgopt='path-include=/usr/share/locale/locale.alias' \
  --customize-hook='rm -rf "$1"/var/lib/apt/lists/* "$1"/var/cache/apt/*.bin' \
  "$SUITE" "$WORK/rootfs.tar" \
  "deb $MIRROR $SUITE main" "deb $MIRROR $SUITE-updates main" "deb $SECURITY_MIRROR $SUITE-security main"

CTR="$(buildah from scratch)"
buildah add --quiet "$CTR" "$WORK/rootfs.tar" / >/dev/null
python_version="$(buildah run --isolation chroot "$CTR" -- python3 -c 'import platform; print(platform.python_version())')"
buildah config \
  --env LANG=C.UTF-8 \
  --env PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
  --cmd python3 \
  --label org.opencontainers.image.title=silica-base \
  --label "org.opencontainers.image.description=Debian $SUITE minbase + python3 $python_version (mmdebstrap)" \
  --label "org.opencontainers.image.base.name=debian:$SUITE" \
  --label "ai.silica.base.recipe=$recipe" \
  "$CTR"
buildah commit --quiet --rm "$CTR" "$BASE_IMAGE" >/dev/null
CTR=""
echo "base image: $BASE_IMAGE built in $((SECONDS - t0)) s (python $python_version, recipe $recipe)"
