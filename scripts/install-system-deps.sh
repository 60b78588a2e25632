#!/usr/bin/env bash
# Debian packages the project drives for real, by what needs them:
#   test   (default, `make test`): chromium (web demo test), nginx (scale-out test and the compose stack's
#          `nginx -t`), envsubst (gettext-base: the nginx image's template step, replayed on the compose
#          stack's config; tests/deploy)
#   image  (`make image`): buildah (builds and runs the image without a daemon), mmdebstrap (the local
#          Debian base, scripts/make-base-image.sh)
#   bash scripts/install-system-deps.sh [test] [image]
# Idempotent; installs only what is missing. Needs root (or sudo) and the Debian package mirror.
# It starts no service and stops none but its own: packages are installed under a policy-rc.d that
# refuses every service start (Debian's mechanism, kept if the host already has one), and should a
# package still have started an nginx, only that process (the PID in /run/nginx.pid that was not there
# before) is stopped; any nginx the host was already running is left alone.
set -euo pipefail
groups=("$@")
[ ${#groups[@]} -gt 0 ] || groups=(test)

need=()
want() {  # want COMMAND PACKAGE [PATH]: the package when neither the command nor the path is there
  command -v "$1" >/dev/null 2>&1 || { [ -n "${3:-}" ] && [ -x "$3" ]; } || need+=("$2")
}
for g in "${groups[@]}"; do
  case "$g" in
    test)
      want chromium chromium
      want nginx nginx-light /usr/sbin/nginx
      want envsubst gettext-base
      ;;
    image)
      want buildah buildah
      want mmdebstrap mmdebstrap
      ;;
    *) echo "system deps: unknown group '$g' (test, image)" >&2; exit 2 ;;
  esac
done
if [ ${#need[@]} -eq 0 ]; then
  echo "system deps (${groups[*]}): all present"
  exit 0
fi

SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
POLICY=/usr/sbin/policy-rc.d
our_policy=""
cleanup() { if [ -n "$our_policy" ]; then $SUDO rm -f "$POLICY"; fi; }
trap cleanup EXIT
if [ ! -e "$POLICY" ]; then
  printf '#!/bin/sh\n# scripts/install-system-deps.sh: no service starts while it installs\nexit 101\n' \
    | $SUDO tee "$POLICY" >/dev/null
  $SUDO chmod 755 "$POLICY"
  our_policy=1
fi
nginx_pid_before="$(cat /run/nginx.pid 2>/dev/null || true)"

echo "system deps (${groups[*]}): installing ${need[*]}"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null

# belt and braces: an init system that ignored policy-rc.d may have started Debian's nginx on :80
nginx_pid_after="$(cat /run/nginx.pid 2>/dev/null || true)"
if [ -n "$nginx_pid_after" ] && [ "$nginx_pid_after" != "$nginx_pid_before" ] \
   && [ "$(cat "/proc/$nginx_pid_after/comm" 2>/dev/null || true)" = nginx ]; then
  echo "system deps: stopping the nginx the package started (pid $nginx_pid_after)"
  $SUDO kill -QUIT "$nginx_pid_after" || true
fi
echo "system deps: done"
