# syntax=docker/dockerfile:1
# CPU image of the GMAC service. Build from the repository root (the build context):
#   docker build -f docker/Dockerfile -t gmac .
# Ignores for this build live in docker/Dockerfile.dockerignore (BuildKit reads <Dockerfile>.dockerignore
# next to the Dockerfile in preference to the context's .dockerignore).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    GMAC_DATA_DIR=/data

# gtsam (OpenMP) and opencv-python-headless (GLib) wheels need shared libraries the slim image lacks.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libglib2.0-0 libgomp1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /src
COPY . /src
RUN pip install ./clients ".[service]" \
    && rm -rf /src/build

# A non-root user owning the data volume.
RUN groupadd --system --gid 10001 gmac \
    && useradd --system --uid 10001 --gid gmac --home-dir /home/gmac --create-home gmac \
    && mkdir -p /data \
    && chown gmac:gmac /data
USER gmac
WORKDIR /home/gmac

EXPOSE 8000
VOLUME /data

HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; r = urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4); sys.exit(0 if r.status == 200 else 1)"]

ENTRYPOINT ["gmac"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
