# Cluster mode (issue 14): PostgreSQL, a Ray head, Ray workers and two stateless API replicas.
#   docker compose -f docker/compose.cluster.yaml up -d --scale ray-worker=3
# API replicas on ports 8000 and 8001 (put any load balancer in front); a rig's worker is a Ray
# actor on any ray-worker. Payloads and records live on the shared volume gmac-blobs, mounted by
# every API replica and Ray node (across several hosts: an NFS mount there, or GMAC_BLOBS=s3://...
# with s3fs installed in the image). Written for this repository, not built here: the machine it
# was written on has no Docker engine (see README, "Cluster mode").
name: gmac-cluster

x-gmac: &gmac
  build:
    context: ..
    dockerfile: docker/Dockerfile.cluster
  image: gmac-cluster:latest
  volumes:
    - gmac-blobs:/blobs
  environment: &gmac-env
    GMAC_STORE: postgresql://gmac:gmac@postgres:5432/gmac
    GMAC_BLOBS: /blobs
    GMAC_WORKERS: ray
    GMAC_RAY_ADDRESS: ray-head:6379
    GMAC_API_KEY: ${GMAC_API_KEY:-}
  init: true
  restart: unless-stopped

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: gmac
      POSTGRES_PASSWORD: gmac
      POSTGRES_DB: gmac
    volumes:
      - gmac-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "gmac"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  ray-head:
    <<: *gmac
    # the head schedules no rig (num-cpus 0): losing a worker node never loses the cluster
    entrypoint: ["ray", "start", "--head", "--block", "--port=6379", "--num-cpus=0", "--include-dashboard=false"]
    command: []
    shm_size: 1gb

  ray-worker:
    <<: *gmac
    entrypoint: ["ray", "start", "--address=ray-head:6379", "--block"]
    command: []
    shm_size: 1gb
    depends_on: [ray-head, postgres]

  api-1:
    <<: *gmac
    command: ["serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/blobs"]
    ports: ["8000:8000"]
    depends_on:
      postgres: { condition: service_healthy }
      ray-head: { condition: service_started }

  api-2:
    <<: *gmac
    command: ["serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/blobs"]
    ports: ["8001:8000"]
    depends_on:
      postgres: { condition: service_healthy }
      ray-head: { condition: service_started }

volumes:
  gmac-pg:
  gmac-blobs:
