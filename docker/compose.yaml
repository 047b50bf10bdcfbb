# docker compose -f docker/compose.yaml up -d            (CPU service on port 8000)
# docker compose -f docker/compose.yaml --profile gpu up -d gmac-gpu   (GPU variant, port 8001)
# Paths are relative to this file: the build context is the repository root.
name: gmac

services:
  gmac:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: gmac:latest
    ports:
      - "8000:8000"
    volumes:
      - gmac-data:/data
    environment:
      # passed through from the shell when set; unset means no API key (every route open)
      - GMAC_API_KEY
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys, urllib.request; r = urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4); sys.exit(0 if r.status == 200 else 1)"
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 20s
    restart: unless-stopped
    init: true  # tini as PID 1: forwards signals and reaps exited worker processes

  gmac-gpu:
    profiles: ["gpu"]
    build:
      context: ..
      dockerfile: docker/Dockerfile.gpu
    image: gmac-gpu:latest
    ports:
      - "8001:8000"
    volumes:
      - gmac-gpu-data:/data
    environment:
      - GMAC_API_KEY
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys, urllib.request; r = urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4); sys.exit(0 if r.status == 200 else 1)"
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 30s
    restart: unless-stopped
    init: true  # tini as PID 1: forwards signals and reaps exited worker processes
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

volumes:
  gmac-data:
  gmac-gpu-data:
