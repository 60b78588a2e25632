# SILICA inference service image. One Dockerfile, two variants chosen by a build arg:
#
#   docker build -t silica:cpu .                                   # CPU  (torch==2.13.0+cpu from PyTorch's CPU index)
#   docker build -t silica:gpu --build-arg TORCH_VARIANT=cu128 .   # CUDA (torch==2.13.0+cu128 from the cu128 index)
#
# The CUDA wheels bundle their CUDA runtime libraries (nvidia-* wheels), so both variants share the
# slim Python base; the GPU driver comes from the host through the NVIDIA container toolkit
# (`docker run --gpus all` or compose's device reservation). The CPU variant is checked to hold no
# nvidia-* package. Settings are SILICA_* variables (app/settings.py; table in docs/service.md,
# "Configuration"). Models go in the /models volume:
#
#   docker run --gpus all -p 8000:8000 -v /srv/models:/models:ro -e SILICA_MODEL=/models/silica silica:gpu
#
# Air-gapped or mirrored builds (every default is the plain build above; docs/deployment.md):
#   --build-arg BASE_IMAGE=...          a Python 3.11 Debian base from your registry (python:3.11-slim)
#   --build-arg TORCH_INDEX_URL=...     a mirror of PyTorch's index; empty = only pip's configured sources
#   --build-arg PIP_INDEX_URL=... PIP_EXTRA_INDEX_URL=... PIP_FIND_LINKS=... PIP_TRUSTED_HOST=...
#   --secret id=ca_bundle,src=/etc/ssl/certs/ca-certificates.crt   the CA bundle pip trusts (a private CA)
#   --secret id=pip_conf,src=pip.conf   a whole pip configuration file
# The secrets are mounted only while pip runs and never land in a layer; the build args live only in
# the build stage, not in the image. On a machine without a Docker engine, scripts/build-image.sh builds
# this file with buildah on a local Debian base (`make image`).

ARG BASE_IMAGE=python:3.11-slim

# ---------------------------------------------------------------------------------------------
FROM ${BASE_IMAGE} AS build
ARG TORCH_VARIANT=cpu
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/${TORCH_VARIANT}
ARG PIP_INDEX_URL=
ARG PIP_EXTRA_INDEX_URL=
ARG PIP_FIND_LINKS=
ARG PIP_TRUSTED_HOST=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# the build's helpers: pip's sources and secrets (image-pip-env.sh), torch's install and its CPU check
COPY scripts/image-pip-env.sh scripts/install-torch.sh scripts/check_no_cuda.py /usr/local/lib/silica-build/
# torch first, the chosen build only (never PyPI's unpinned CUDA torch); its own layer
RUN --mount=type=secret,id=ca_bundle,required=false --mount=type=secret,id=pip_conf,required=false \
    . /usr/local/lib/silica-build/image-pip-env.sh \
 && pip install -q --upgrade pip \
 && TORCH_VARIANT="$TORCH_VARIANT" TORCH_VERSION="$TORCH_VERSION" TORCH_INDEX_URL="$TORCH_INDEX_URL" \
    bash /usr/local/lib/silica-build/install-torch.sh python
WORKDIR /src
# dependency layer: only changes when the pins change
COPY pyproject.toml constraints.txt README.md ./
COPY protocol ./protocol
COPY silica_core ./silica_core
COPY app ./app
COPY clients ./clients
RUN --mount=type=secret,id=ca_bundle,required=false --mount=type=secret,id=pip_conf,required=false \
    . /usr/local/lib/silica-build/image-pip-env.sh \
 && pip install -q -c constraints.txt ./protocol ./clients ".[server,client]" \
 && python -c "import torch, diffusers, fastapi, app, silica_core, silica_protocol; print('torch', torch.__version__, 'cuda', torch.version.cuda)" \
 && if [ "$TORCH_VARIANT" = cpu ]; then python /usr/local/lib/silica-build/check_no_cuda.py; fi

# ---------------------------------------------------------------------------------------------
FROM ${BASE_IMAGE} AS runtime
ARG TORCH_VARIANT=cpu
# unprivileged user with a fixed uid (k8s runAsNonRoot / runAsUser: 10001)
RUN groupadd --system --gid 10001 silica \
 && useradd --system --uid 10001 --gid silica --home-dir /home/silica --create-home --shell /usr/sbin/nologin silica \
 && mkdir -p /models && chown silica:silica /models
COPY --from=build /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    HF_HOME=/home/silica/.cache/huggingface \
    NUMBA_CACHE_DIR=/home/silica/.cache/numba \
    SILICA_HOST=0.0.0.0 \
    SILICA_PORT=8000
# SILICA_MODEL unset = the embedded tiny default (a toy trained on synthetic scenes: for smoke tests and
# demos, not robots; silica_core/weights/default/MODEL_CARD.md); set it to a checkpoint directory inside
# the volume, e.g. -e SILICA_MODEL=/models/silica
VOLUME ["/models"]
# numeric, so a runtime can tell it is not root without reading /etc/passwd (k8s runAsNonRoot)
USER 10001:10001
WORKDIR /home/silica
EXPOSE 8000
# ready = model loaded and warmed, not draining (503 otherwise): exactly what a balancer needs.
# The slim image has no curl; the venv's Python does the probe.
HEALTHCHECK --interval=10s --timeout=3s --start-period=120s --retries=3 \
  CMD ["python", "-c", "import os,sys,urllib.request as u; sys.exit(0 if u.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('SILICA_PORT','8000'), timeout=2).status == 200 else 1)"]
# SIGTERM drains (readyz 503, queued + in-flight answered, exit within SILICA_DRAIN_TIMEOUT_S);
# give the runtime's stop timeout more than that (compose: stop_grace_period, k8s: terminationGracePeriodSeconds)
STOPSIGNAL SIGTERM
ENTRYPOINT ["silica"]
CMD ["serve"]
ARG BASE_IMAGE
# Provenance that changes with every build (version, revision, created, source) is given at build time,
# as labels on the command line (scripts/build-image.sh does:
#   docker build --label org.opencontainers.image.revision=$(git rev-parse HEAD) ...):
# a build arg here would be frozen by the layer cache at its first value.
LABEL org.opencontainers.image.title="silica" \
      org.opencontainers.image.description="SILICA glass segmentation + glass-aware depth inference service" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.base.name="${BASE_IMAGE}" \
      ai.silica.torch-variant="${TORCH_VARIANT}"
