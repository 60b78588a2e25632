# Sourced (POSIX sh) by the Dockerfile's pip steps: pip's sources for this build, from its build args
# and secrets. An empty build arg means "not set" (pip would take an empty PIP_INDEX_URL literally).
# Secrets are files under /run/secrets only while the RUN step runs: never in a layer.
#   ca_bundle  the CA bundle pip trusts (PIP_CERT), e.g. a mirror behind a private CA
#   pip_conf   a whole pip configuration file (PIP_CONFIG_FILE), e.g. the build machine's own
for _var in PIP_INDEX_URL PIP_EXTRA_INDEX_URL PIP_FIND_LINKS PIP_TRUSTED_HOST; do
  eval "_val=\${$_var:-}"
  if [ -z "$_val" ]; then unset "$_var"; else export "$_var"; fi
done
unset _var _val
if [ -s /run/secrets/ca_bundle ]; then export PIP_CERT=/run/secrets/ca_bundle; fi
if [ -s /run/secrets/pip_conf ]; then export PIP_CONFIG_FILE=/run/secrets/pip_conf; fi
