# CPU override: the CPU image (torch's CPU build, no nvidia-* package) and no GPU reservation; the
# service falls back to fp32 on the CPU.
#   docker compose -f docker-compose.yml -f deploy/compose.cpu.yml up -d --build
services:
  silica:
    build:
      args:
        TORCH_VARIANT: cpu
    image: silica:cpu
    deploy:
      resources:
        reservations:
          devices: !reset []
