"""The planning service as N Ray Serve replicas: ``planner serve --ray [--replicas N] [--ray-address ADDR]``.

Each replica is the same FastAPI app as ``uvicorn service.main:app`` (``serve.ingress`` of
``service.main.create_app``, built on the replica), with its own maps, models, admission limit
(``service.admission``) and metrics; Ray Serve's HTTP proxy on ``PLANNER_HOST:PLANNER_PORT`` spreads the
requests over them. Differences from the single process, and why:

* the replica's lifespan loads everything in the foreground (``foreground_load``): Ray Serve routes to a
  replica once its lifespan has started, so a replica still loading its maps must not have started;
  ``/readyz`` through the proxy is 200 once one replica is up;
* ``max_ongoing_requests`` per replica is its admitted plans plus ``PROBE_HEADROOM`` (probes, /metrics,
  small requests), so the replica's own admission answers an overload with 503 + ``Retry-After`` (Ray's
  router queues below that);
* every answer carries ``X-Planner-Replica`` (the replica's id), to tell the replicas apart;
* the ``PLANNER_*`` settings of this process travel to the replicas in their runtime environment, with
  ``PYTHONPATH`` set to this checkout; on a multi-node cluster (``--ray-address``) every node needs the
  package installed (``pip install '.[ray]'``), the maps in its cache and the model directory at the same
  path.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
from pathlib import Path
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

ROOT = Path(__file__).resolve().parents[1]
APP_NAME = "planner"
REPLICA_HEADER = b"x-planner-replica"
PROBE_HEADROOM = 8
PROXY_START_ATTEMPTS = 5
RAY_INIT_ATTEMPTS = 3
# Ray Serve gives its HTTP proxy 5 s to report ready and kills it after three misses, and the raylet waits
# ~15 s for its dashboard agent before it aborts; on a loaded machine their start (imports) takes longer, so
# the defaults here are generous (an environment value wins)
RAY_ENV_DEFAULTS = {"RAY_agent_register_timeout_ms": "180000", "RAY_SERVE_PROXY_READY_CHECK_TIMEOUT_S": "60",
                    "RAY_SERVE_PROXY_HEALTH_CHECK_TIMEOUT_S": "60",
                    "RAY_USAGE_STATS_ENABLED": "0"}
log = logging.getLogger("service")


class ReplicaHeader:
    """Adds ``X-Planner-Replica: <id>`` to every answer."""

    def __init__(self, app: ASGIApp, replica_id: str):
        self.app = app
        self.value = replica_id.encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def with_header(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), (REPLICA_HEADER, self.value)]}
            await send(message)

        await self.app(scope, receive, with_header)


def build_replica_app() -> Any:
    """On the replica: the service's app, loading in the foreground, every answer naming the replica."""
    from ray import serve

    from service.core.config import get_settings
    from service.main import create_app

    get_settings.cache_clear()
    app = create_app(foreground_load=True)
    try:
        replica = serve.get_replica_context().replica_id.unique_id
    except Exception:                      # not on a Serve replica (e.g. built by hand): the process id
        replica = f"pid-{os.getpid()}"
    app.add_middleware(ReplicaHeader, replica_id=str(replica))
    return app


def planner_env() -> dict[str, str]:
    """The environment the replicas need: every ``PLANNER_*`` variable (the model and map paths made
    absolute: a replica runs in Ray's own working directory) and this checkout on PYTHONPATH."""
    env = {k: v for k, v in os.environ.items() if k.startswith(("PLANNER_", "RAY_SERVE_"))}
    if "PLANNER_MODELS" not in env:
        env.setdefault("PLANNER_MODEL_DIR", "models/default")           # the settings' default, made absolute
    for key in ("PLANNER_MODEL_DIR", "PLANNER_MODELS", "PLANNER_MAP_CACHE"):
        if key in env:
            env[key] = str(Path(env[key]).expanduser().resolve())
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return env


def application(replicas: int, max_admitted: int, replica_cpus: float = 1.0) -> Any:
    """The Ray Serve application: ``replicas`` copies of the app."""
    from ray import serve

    ingress = serve.ingress(build_replica_app)

    @serve.deployment(name="planner", num_replicas=replicas, max_ongoing_requests=max_admitted + PROBE_HEADROOM,
                      ray_actor_options={"num_cpus": replica_cpus, "runtime_env": {"env_vars": planner_env()}},
                      health_check_period_s=10, graceful_shutdown_timeout_s=60)
    @ingress
    class Planner:
        pass

    return Planner.bind()  # type: ignore[attr-defined]


def run(host: str, port: int, replicas: int, max_admitted: int, address: str | None = None,
        replica_cpus: float = 1.0) -> int:
    """Start (or join, with ``address``) Ray, serve ``replicas`` replicas on host:port until SIGINT or
    SIGTERM, then take the application down."""
    for k, v in RAY_ENV_DEFAULTS.items():
        os.environ.setdefault(k, v)
    import ray
    from ray import serve

    for attempt in range(RAY_INIT_ATTEMPTS):
        try:
            ray.init(address=address, runtime_env={"env_vars": planner_env()}, log_to_driver=True,
                     include_dashboard=False)
            break
        except Exception as exc:       # Ray gives a local node 30 s (a constant) to register: on a loaded host
            if address is not None or "timed out during startup" not in str(exc) or attempt == RAY_INIT_ATTEMPTS - 1:
                raise
            log.warning("ray: the local node did not start in time (a loaded machine?); starting it again")
            ray.shutdown()
    # ours from here on, replacing the driver's handler ray.init installed (it exits with status 15): a SIGTERM
    # while the application is still deploying (serve.run answers late on a loaded machine, after the
    # replicas already serve) must still take it down and exit 0
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    for attempt in range(PROXY_START_ATTEMPTS):
        try:
            serve.start(http_options={"host": host, "port": port})
            break
        except TimeoutError:           # Ray waits 60 s (a constant) for the proxy; the controller is up: again
            if attempt == PROXY_START_ATTEMPTS - 1:
                raise
            log.warning("ray serve: the HTTP proxy is not up after 60 s (a loaded machine?); waiting again")
    serve.run(application(replicas, max_admitted, replica_cpus), name=APP_NAME, route_prefix="/")
    log.info("ray serve: %d replica(s) of the planning service on http://%s:%d", replicas, host, port)
    stop.wait()
    serve.delete(APP_NAME)
    serve.shutdown()
    ray.shutdown()
    return 0
