# syntax=docker/dockerfile:1.7
# SILICA inference service image. One Dockerfile, two variants chosen by a build arg:
#
#   docker build -t silica:cpu .                                   # CPU  (torch==2.13.0 from the CPU index)
#   docker build -t silica:gpu --build-arg TORCH_VARIANT=cu128 .   # CUDA (torch==2.13.0 from the cu128 index)
#
# The CUDA wheels bundle their CUDA runtime libraries (nvidia-* wheels), so both variants share the
# slim Python base; the GPU driver comes from the host through the NVIDIA container toolkit
# (`docker run --gpus all` or compose's device reservation). Settings are SILICA_* variables
# (app/settings.py; table in README.md ("Deployment and scale-out")). Models go in the /models volume:
#
#   docker run --gpus all -p 8000:8000 -v /srv/models:/models:ro -e SILICA_MODEL=/models/silica silica:gpu

ARG PYTHON_VERSION=3.11

# ---------------------------------------------------------------------------------------------
FROM python:${PYTHON_VERSION}-slim AS build
ARG TORCH_VARIANT=cpu
ARG TORCH_VERSION=2.13.0
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# torch first, from the index of the chosen variant (never an unpinned torch from PyPI)
RUN pip install --upgrade pip \
 && pip install "torch==${TORCH_VERSION}" --index-url "https://download.pytorch.org/whl/${TORCH_VARIANT}"
WORKDIR /src
# dependency layer: only changes when the pins change
COPY pyproject.toml constraints.txt README.md ./
COPY protocol ./protocol
COPY silica_core ./silica_core
COPY app ./app
COPY clients ./clients
RUN pip install -c constraints.txt ./protocol ./clients ".[server,client]" \
 && python -c "import torch, diffusers, fastapi, app, silica_core, silica_protocol; print('torch', torch.__version__, 'cuda', torch.version.cuda)"

# ---------------------------------------------------------------------------------------------
FROM python:${PYTHON_VERSION}-slim AS runtime
ARG TORCH_VARIANT=cpu
LABEL org.opencontainers.image.title="silica" \
      org.opencontainers.image.description="SILICA glass segmentation + glass-aware depth inference service" \
      org.opencontainers.image.licenses="Apache-2.0" \
      ai.silica.torch-variant="${TORCH_VARIANT}"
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
# SILICA_MODEL unset = the embedded tiny default model (random weights, for smoke tests only);
# set it to a checkpoint directory inside the volume, e.g. -e SILICA_MODEL=/models/silica
VOLUME ["/models"]
USER silica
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
