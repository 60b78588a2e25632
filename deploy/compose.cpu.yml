# CPU override: `TORCH_VARIANT=cpu docker compose -f docker-compose.yml -f deploy/compose.cpu.yml up -d --build`
# (no GPU reservation; the service falls back to fp32 on CPU).
services:
  silica:
    deploy:
      resources:
        reservations:
          devices: !reset []
