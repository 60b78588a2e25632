# SILICA behind nginx, N replicas, one command:
#
#   SILICA_REPLICAS=2 docker compose up -d --build         # GPU image; http://localhost:8080/
#   docker compose -f docker-compose.yml -f deploy/compose.cpu.yml up -d --build   # CPU image, no GPU
#
# Every override file in deploy/ is merged with this one and checked in CI (tests/deploy/test_compose.py:
# podman-compose's merge, the Compose Specification's schema, nginx -t on the rendered nginx config).
# Replicas are stateless; nginx (deploy/nginx/nginx.conf.template, the same file the reliability
# suite runs on loopback via scripts/cluster.py) balances them, upgrades WebSockets and caps bodies.
# Put checkpoints in ./models (or SILICA_MODELS_DIR) and set SILICA_MODEL=/models/<dir>.
name: silica

x-silica-env: &silica-env
  SILICA_MODEL: ${SILICA_MODEL:-}
  SILICA_DEVICE: ${SILICA_DEVICE:-}
  SILICA_DTYPE: ${SILICA_DTYPE:-}
  SILICA_MAX_BATCH_SIZE: ${SILICA_MAX_BATCH_SIZE:-4}
  SILICA_MAX_QUEUE: ${SILICA_MAX_QUEUE:-64}
  SILICA_MAX_UPLOAD_BYTES: ${SILICA_MAX_UPLOAD_BYTES:-33554432}
  SILICA_DRAIN_TIMEOUT_S: ${SILICA_DRAIN_TIMEOUT_S:-30}
  SILICA_API_KEYS: ${SILICA_API_KEYS:-}
  SILICA_LOG_LEVEL: ${SILICA_LOG_LEVEL:-info}
  # replicas are only exposed to nginx, so its X-Forwarded-For is trusted (the client address for fairness)
  SILICA_FORWARDED_ALLOW_IPS: ${SILICA_FORWARDED_ALLOW_IPS:-*}
  HF_HUB_OFFLINE: ${HF_HUB_OFFLINE:-1}

services:
  silica:
    build:
      context: .
      args:
        TORCH_VARIANT: ${TORCH_VARIANT:-cu128}
    image: silica:${TORCH_VARIANT:-cu128}
    environment: *silica-env
    volumes:
      - ${SILICA_MODELS_DIR:-./models}:/models:ro
    expose:
      - "8000"
    # longer than SILICA_DRAIN_TIMEOUT_S: SIGTERM drains, SIGKILL only after this
    stop_grace_period: 45s
    restart: unless-stopped
    healthcheck:
      # same probe as the image's HEALTHCHECK (repeated so an override file can tune it)
      test: ["CMD", "python", "-c", "import sys,urllib.request as u; sys.exit(0 if u.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status == 200 else 1)"]
      interval: 10s
      timeout: 3s
      start_period: 120s
      retries: 3
    deploy:
      replicas: ${SILICA_REPLICAS:-2}
      resources:
        limits:
          memory: ${SILICA_MEMORY_LIMIT:-16g}
        reservations:
          devices:
            # each replica gets SILICA_GPUS GPUs (1 = one GPU per replica; replicas > GPUs
            # needs explicit device_ids per service instead)
            - driver: nvidia
              count: ${SILICA_GPUS:-1}
              capabilities: [gpu]
    ulimits:
      nofile: 65536

  nginx:
    image: nginx:1.27-alpine
    depends_on:
      silica:
        condition: service_healthy
    ports:
      - "${SILICA_HTTP_PORT:-8080}:8080"
    volumes:
      - ./deploy/nginx/nginx.conf.template:/etc/nginx/templates/nginx.conf.template:ro
    environment:
      # the image's entrypoint runs envsubst on the template into /etc/nginx/nginx.conf,
      # substituting only SILICA_NGINX_* (nginx's own $variables stay as they are)
      NGINX_ENVSUBST_OUTPUT_DIR: /etc/nginx
      NGINX_ENVSUBST_FILTER: SILICA_NGINX_
      SILICA_NGINX_WORKERS: auto
      SILICA_NGINX_LISTEN: "8080"
      # Docker's DNS resolves the service name to every replica when nginx starts; after
      # `docker compose up --scale silica=N` run `docker compose restart nginx` to pick up new ones.
      SILICA_NGINX_UPSTREAM_SERVERS: "server silica:8000 max_fails=1 fail_timeout=5s;"
      SILICA_NGINX_MAX_BODY: ${SILICA_NGINX_MAX_BODY:-32m}
      SILICA_NGINX_READ_TIMEOUT: 310s
      SILICA_NGINX_ACCESS_LOG: /dev/stdout
    restart: unless-stopped
