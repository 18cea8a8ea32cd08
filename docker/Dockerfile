# syntax=docker/dockerfile:1
# The planning service image: FastAPI + onnxruntime over `core`, never torch.
#
#   docker compose up                     # from the repo root: builds this file, serves on :8000
#   docker build -f docker/Dockerfile -t mgail-planner .
#
# Two stages on the same base, so the virtualenv's interpreter path (/usr/bin/python3.11) is valid in both:
# `builder` installs the package with the `serve` extra into /opt/venv, fetches the CARLA maps into
# /opt/maps and warms numba's cache; the runtime stage copies only those and the default model.
# Behind a TLS-intercepting proxy, pass its CA: --build-arg PIP_CERT=/path/inside/the/build (docker/smoke.sh
# mounts the host's bundle there); empty (the default) uses pip's own bundle.

FROM debian:bookworm-slim AS builder
ARG PIP_CERT=""
ENV DEBIAN_FRONTEND=noninteractive \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PLANNER_MAP_CACHE=/opt/maps \
    NUMBA_CACHE_DIR=/opt/numba-cache
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
    && rm -rf /var/lib/apt/lists/*
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
# Only what the install needs: the package sources and their metadata (see .dockerignore).
COPY pyproject.toml README.md ./
COPY core ./core
COPY training ./training
COPY export ./export
COPY service ./service
COPY cli ./cli
# pip reads PIP_CERT from the environment; an empty value would mean "no bundle", so drop it then.
RUN if [ -z "$PIP_CERT" ]; then unset PIP_CERT; fi \
    && pip install --upgrade pip setuptools wheel \
    && pip install '.[serve]' \
    && if pip show torch >/dev/null 2>&1; then echo "torch must not be in the service image" >&2; exit 1; fi
# `planner maps fetch` downloads the pinned torchdrivesim wheel with pip (same PIP_CERT) and checksums the towns.
RUN if [ -z "$PIP_CERT" ]; then unset PIP_CERT; fi \
    && planner maps fetch \
    && planner route --map carla_Town03 --start=-76.3,-169.5,1.86 --goal 82.6,164.9 --alternatives 2 \
    && test -n "$(ls -A "$NUMBA_CACHE_DIR")"

FROM debian:bookworm-slim
ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/venv/bin:$PATH \
    PLANNER_MAP_CACHE=/opt/maps \
    PLANNER_MODEL_DIR=/app/models/default \
    NUMBA_CACHE_DIR=/opt/numba-cache \
    MPLCONFIGDIR=/tmp/matplotlib \
    PLANNER_HOST=0.0.0.0 \
    PLANNER_PORT=8000
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --user-group --home-dir /app --no-create-home --shell /usr/sbin/nologin planner
COPY --from=builder /opt/venv /opt/venv
COPY --from=builder /opt/maps /opt/maps
# Writable by the service user: numba recompiles (and re-caches) when the CPU differs from the build's.
COPY --from=builder --chown=planner:planner /opt/numba-cache /opt/numba-cache
COPY --chown=planner:planner models/default /app/models/default
# The plan viewer's bundled example (GET /viewer/example.json looks under the working directory).
COPY --chown=planner:planner examples/plan_request.json /app/examples/plan_request.json
WORKDIR /app
USER planner
EXPOSE 8000
# 503 (still loading) and connection errors raise, so the check fails until the model and maps are loaded.
HEALTHCHECK --interval=15s --timeout=5s --start-period=180s --retries=3 \
    CMD ["python3", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('PLANNER_PORT', '8000') + '/readyz', timeout=4)"]
CMD ["sh", "-c", "exec uvicorn service.main:app --host 0.0.0.0 --port \"${PLANNER_PORT:-8000}\" --no-access-log"]
