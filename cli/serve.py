"""``planner serve`` and ``planner api-key``: the service from the command line.

``planner serve`` is ``uvicorn service.main:app`` with the same settings: every ``PLANNER_*`` variable
applies (``service/core/config.py``), and each option given overrides its variable (``--model DIR`` is
``PLANNER_MODEL_DIR``, ``--models DIR`` is ``PLANNER_MODELS``; each of the two also drops the other's
variable, so the command line alone says what is served). The settings are checked before uvicorn starts,
so a bad value is a usage error (exit 2) naming the variable; a model or map that fails its checks is
refused by the service as always (exit 3). API keys are never options (a command line is visible to every
user of the machine): set ``PLANNER_API_KEYS`` to entries made by ``planner api-key``. ``--ray`` serves
``--replicas`` copies of the same app with Ray Serve (``service.ray_serve``) on the same host and port.
"""

from __future__ import annotations

import argparse
import os
import secrets
from pathlib import Path

from core.errors import PlannerError

# option -> the PLANNER_* variable it sets
SERVE_OPTIONS = {"host": "PLANNER_HOST", "port": "PLANNER_PORT", "model": "PLANNER_MODEL_DIR",
                 "models": "PLANNER_MODELS", "default_model": "PLANNER_DEFAULT_MODEL", "maps": "PLANNER_MAPS",
                 "map_cache": "PLANNER_MAP_CACHE", "workers": "PLANNER_WORKERS",
                 "cors_origins": "PLANNER_CORS_ORIGINS", "log_format": "PLANNER_LOG_FORMAT"}


def configure_serve(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", help="bind address (PLANNER_HOST, default 127.0.0.1; 0.0.0.0 to serve a network)")
    p.add_argument("--port", type=int, help="port (PLANNER_PORT, default 8000)")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--model", type=Path, metavar="DIR",
                       help="exported model directory: model.onnx + manifest.json (PLANNER_MODEL_DIR, default "
                            "models/default)")
    which.add_argument("--models", type=Path, metavar="DIR",
                       help="a directory of exported model directories, each served under its name "
                            "(PLANNER_MODELS; /plan's options.model picks one)")
    p.add_argument("--default-model", metavar="NAME",
                   help="the model a /plan without options.model gets (PLANNER_DEFAULT_MODEL; default the first "
                        "by name)")
    p.add_argument("--maps", metavar="ID,ID", help="maps to serve (PLANNER_MAPS, default every fetched town)")
    p.add_argument("--map-cache", type=Path, metavar="DIR", help="map cache (PLANNER_MAP_CACHE)")
    p.add_argument("--workers", type=int, help="uvicorn worker processes (PLANNER_WORKERS, default 1)")
    p.add_argument("--cors-origins", metavar="URL,URL", help="browser origins allowed (PLANNER_CORS_ORIGINS)")
    p.add_argument("--log-format", choices=("json", "text"), help="log lines (PLANNER_LOG_FORMAT, default json)")
    p.add_argument("--check", action="store_true", help="print the effective settings and exit (keys hidden)")
    ray = p.add_argument_group("Ray Serve (service/ray_serve.py; the ray extra)")
    ray.add_argument("--ray", action="store_true", help="serve N replicas of the app with Ray Serve instead of uvicorn")
    ray.add_argument("--replicas", type=int, default=2, help="replicas with --ray (default 2)")
    ray.add_argument("--ray-address", metavar="ADDR", help="join this Ray cluster (e.g. ray://head:10001 or "
                                                          "auto); default: start a local one-node Ray")
    ray.add_argument("--replica-cpus", type=float, default=1.0, help="CPUs Ray reserves per replica (default 1)")


def run_serve(args: argparse.Namespace) -> int:
    for option, var in SERVE_OPTIONS.items():
        value = getattr(args, option)
        if value is not None:
            os.environ[var] = str(value)
    if args.model is not None:
        os.environ.pop("PLANNER_MODELS", None)
    if args.models is not None:
        os.environ.pop("PLANNER_MODEL_DIR", None)
    from pydantic import ValidationError

    from service.core.config import get_settings

    get_settings.cache_clear()
    try:
        settings = get_settings()
    except ValidationError as exc:
        problems = "; ".join(f"PLANNER_{'_'.join(str(p) for p in e['loc']).upper()}: {e['msg']}"
                             for e in exc.errors())
        raise PlannerError(f"bad settings: {problems}") from None
    if args.check:
        shown = settings.model_dump(mode="json")
        shown["api_keys"] = [k["name"] for k in shown["api_keys"]]
        for k, v in sorted(shown.items()):
            print(f"PLANNER_{k.upper()}={v}")
        return 0
    if args.ray:
        if args.workers is not None:
            raise PlannerError("--workers is uvicorn's; with --ray the replicas are --replicas")
        if args.replicas < 1 or args.replica_cpus <= 0:
            raise PlannerError("--replicas must be >= 1 and --replica-cpus > 0")
        from service.ray_serve import run

        return run(settings.host, settings.port, args.replicas, settings.max_admitted_plans, args.ray_address,
                   args.replica_cpus)
    if args.ray_address is not None:
        raise PlannerError("--ray-address needs --ray")
    import uvicorn

    # our access log (JSON, with request ids) replaces uvicorn's
    uvicorn.run("service.main:app", host=settings.host, port=settings.port, workers=settings.workers,
                access_log=False)
    return 0


def configure_api_key(p: argparse.ArgumentParser) -> None:
    p.add_argument("--name", required=True, help="the client's name (in logs): letters, digits, . _ -")
    p.add_argument("--quota", metavar="RPS:BURST", help="this key's own token bucket (default: PLANNER_QUOTA_*)")


def run_api_key(args: argparse.Namespace) -> int:
    from service.api.access import hash_key
    from service.core.config import parse_api_key

    key = secrets.token_urlsafe(32)
    entry = f"{args.name}:{hash_key(key)}" + (f":{args.quota}" if args.quota else "")
    try:
        parse_api_key(entry)
    except ValueError as exc:
        raise PlannerError(str(exc)) from None
    print(f"key (give it to the client; it is not stored anywhere): {key}")
    print(f"entry (append to PLANNER_API_KEYS, comma-separated): {entry}")
    return 0
