# `docker compose up` from the repo root: builds docker/Dockerfile and serves the default model on :8000.
# Settings are PLANNER_* environment variables (service/core/config.py), e.g. add
#   environment: {PLANNER_MAPS: carla_Town03}
# for a faster start on one town.
services:
  planner:
    build:
      context: .
      dockerfile: docker/Dockerfile
    image: mgail-planner:latest
    ports:
      - "8000:8000"
    healthcheck:
      test: ["CMD", "python3", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"]
      interval: 15s
      timeout: 5s
      start_period: 180s
      retries: 3
    restart: unless-stopped
