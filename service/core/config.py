"""Service settings from environment variables (prefix ``PLANNER_``), validated at start-up.

    PLANNER_HOST=127.0.0.1 PLANNER_PORT=8000 PLANNER_MODEL_DIR=models/default
    PLANNER_MODELS=models/  PLANNER_DEFAULT_MODEL=NAME   (several models: every model dir in models/, by name)
    PLANNER_MAP_CACHE=/tmp/mapcache  PLANNER_MAPS=carla_Town03,carla_Town01   (default: every fetched town)
    PLANNER_MAX_BODY_BYTES  PLANNER_MAX_AGENTS  PLANNER_MAX_HISTORY_STEPS  PLANNER_MAX_SAMPLES
    PLANNER_MAX_HORIZON_S  PLANNER_ONNX_THREADS  PLANNER_MAX_CONCURRENT_PLANS  PLANNER_WORKERS
    PLANNER_MAX_ADMITTED_PLANS=16   (plans admitted at once; beyond: 503 + Retry-After, service.admission)
    PLANNER_BATCHING=true PLANNER_BATCH_WINDOW_MS=4 PLANNER_MAX_BATCH=8   (cross-request batching of the
        rollouts, service.batching; off by default; a batch holds at most PLANNER_MAX_CONCURRENT_PLANS)
    PLANNER_API_KEYS=team-a:<sha256 hex of the key>[:RPS:BURST],...   (off when unset; `planner api-key`)
    PLANNER_QUOTA_RPS=5 PLANNER_QUOTA_BURST=10   (per key; per client address without keys; off when unset)
    PLANNER_CORS_ORIGINS=http://localhost:5173,...   PLANNER_LOG_FORMAT=json|text  PLANNER_ACCESS_LOG=true

The limits become schema bounds of the HTTP API (``service.api.schemas`` reads them once at import), so
clients see them in the OpenAPI document. ``PLANNER_MAP_CACHE`` is the same variable ``core.maps.fetch``
reads. A bad value is a clear error naming the variable, never a silent default.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from core.maps.fetch import TOWNS
from core.scene import DT_S

MAX_BODY_BYTES_CEILING = 64 * 1024 * 1024     # beyond this a single planning request is a mistake or an attack
_KEY_NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
_SHA256_HEX = re.compile(r"^[0-9a-f]{64}$")
MODEL_ID_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.\-]{0,63}$"     # a served model's name: its directory's name


@dataclass(frozen=True)
class ApiKey:
    """One client of the service: a name (in logs and metrics), the sha256 of its key (the key itself is
    never stored), and optionally its own quota (requests per second, burst)."""

    name: str
    sha256: str
    quota_rps: float | None = None
    quota_burst: int | None = None


def parse_api_key(entry: str) -> ApiKey:
    """``NAME:SHA256HEX`` or ``NAME:SHA256HEX:RPS:BURST``."""
    parts = entry.strip().split(":")
    if len(parts) not in (2, 4) or not _KEY_NAME.match(parts[0]):
        raise ValueError(f"PLANNER_API_KEYS entries are NAME:SHA256HEX[:RPS:BURST], got {parts[0]!r}...")
    name, digest = parts[0], parts[1].lower()
    if not _SHA256_HEX.match(digest):
        raise ValueError(f"PLANNER_API_KEYS entry {name!r}: the second field must be the key's sha256 as 64 hex "
                         f"digits (`planner api-key --name {name}` makes a key and its entry), never the key")
    if len(parts) == 2:
        return ApiKey(name, digest)
    try:
        rps, burst = float(parts[2]), int(parts[3])
    except ValueError:
        raise ValueError(f"PLANNER_API_KEYS entry {name!r}: RPS and BURST must be numbers") from None
    if not (0 < rps <= 1e6) or not (1 <= burst <= 10**6):
        raise ValueError(f"PLANNER_API_KEYS entry {name!r}: need 0 < RPS <= 1e6 and 1 <= BURST <= 1e6")
    return ApiKey(name, digest, rps, burst)


class Settings(BaseSettings):
    # hide_input_in_errors: a mistaken PLANNER_API_KEYS must not print a key into the logs
    model_config = SettingsConfigDict(env_prefix="PLANNER_", extra="ignore", frozen=True, hide_input_in_errors=True)

    host: str = Field("127.0.0.1", description="bind address (127.0.0.1: local only; the container sets 0.0.0.0)")
    port: int = Field(8000, ge=1, le=65535)
    workers: int = Field(1, ge=1, le=16, description="uvicorn worker processes (python -m service)")
    model_dir: Path = Field(Path("models/default"), description="exported model: model.onnx + manifest.json "
                                                                "(one model, served under its directory's name)")
    models: Path | None = Field(None, description="a directory of exported model directories, each served under "
                                                  "its name (options.model); when set, model_dir is not read")
    default_model: str | None = Field(None, pattern=MODEL_ID_PATTERN,
                                      description="the model a /plan without options.model gets; None: the first "
                                                  "by name")
    map_cache: Path | None = Field(None, description="CARLA map cache (planner maps fetch); None: core's default")
    maps: Annotated[tuple[str, ...] | None, NoDecode] = Field(
        None, description="maps to serve, comma-separated ids; unset: every town in the map cache")
    max_body_bytes: int = Field(2_000_000, ge=1024, le=MAX_BODY_BYTES_CEILING)
    max_agents: int = Field(128, ge=1, le=1024)
    # 6 s: the AV's own history tells the service it has stopped at a sign (core.planning.sign_memory)
    max_history_steps: int = Field(90, ge=1, le=150, description="states per history, 1/15 s apart")
    max_future_steps: int = Field(135, ge=1, le=1350, description="states per agent future, 1/15 s apart")
    max_samples: int = Field(64, ge=1, le=1024)
    max_horizon_s: float = Field(9.0, gt=0, le=60.0)
    max_alternatives: int = Field(5, ge=1, le=10)
    # 1: the step's ops are too small to split (bench/results/export.md: 66 ms with 1 thread, 90 with 2);
    # a 2-core machine is used by running max_concurrent_plans requests side by side instead
    onnx_threads: int = Field(1, ge=1, le=64)
    rollout_splits: int = Field(2, ge=1, le=16, description="a plan's samples run in this many groups side by side")
    max_concurrent_plans: int = Field(2, ge=1, le=64, description="plans computed at once; more requests queue")
    # 16: at ~18 plans/s on 2 cores (bench/results/plan.json, 8 clients) the last admitted plan waits < 1 s
    max_admitted_plans: int = Field(16, ge=1, le=1024, description="plans admitted at once (computing + queued); "
                                    "beyond it POST /plan answers 503 with Retry-After (service.admission)")
    batching: bool = Field(False, description="run the rollouts of concurrent /plan requests as one onnxruntime "
                                              "call (service.batching); needs max_concurrent_plans > 1 to batch")
    batch_window_ms: float = Field(4.0, ge=0.0, le=1000.0, description="how long a rollout waits for others to "
                                                                       "join its batch")
    max_batch: int = Field(8, ge=1, le=64, description="rollouts per batched call")
    api_keys: Annotated[tuple[ApiKey, ...], NoDecode] = Field(
        (), description="clients allowed in: NAME:SHA256HEX[:RPS:BURST], comma-separated; empty: no access control")
    quota_rps: float | None = Field(None, gt=0, le=1e6, description="token-bucket refill per key (per client "
                                                                     "address without keys), requests/s")
    quota_burst: int = Field(10, ge=1, le=10**6, description="token-bucket size: requests allowed at once")
    cors_origins: Annotated[tuple[str, ...], NoDecode] = Field(
        (), description="browser origins allowed to call the API (CORS), comma-separated; '*' for any")
    log_format: Literal["json", "text"] = Field("json", description="log lines as JSON objects or plain text")
    access_log: bool = Field(True, description="one log line per request (method, path, status, latency, ...)")

    @field_validator("api_keys", mode="before")
    @classmethod
    def _parse_keys(cls, v):
        if isinstance(v, str):
            v = [e for e in v.split(",") if e.strip()]
        keys = tuple(k if isinstance(k, ApiKey) else parse_api_key(str(k)) for k in v)
        names = [k.name for k in keys]
        if len(set(names)) != len(names):
            raise ValueError("PLANNER_API_KEYS names must be unique")
        if len({k.sha256 for k in keys}) != len(keys):
            raise ValueError("PLANNER_API_KEYS: two names share one key")
        return keys

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, v):
        if isinstance(v, str):
            v = [o.strip() for o in v.split(",") if o.strip()]
        for o in v:
            if o != "*" and not re.match(r"^https?://[^/\s]+$", o):
                raise ValueError(f"PLANNER_CORS_ORIGINS: {o!r} is not an origin like https://host[:port] (no path)")
        return tuple(v)

    @field_validator("maps", mode="before")
    @classmethod
    def _split_maps(cls, v):
        if v is None:
            return None
        if isinstance(v, str):
            v = [m.strip() for m in v.split(",") if m.strip()]
        v = tuple(v)
        if not v:
            raise ValueError("PLANNER_MAPS must name at least one map")
        unknown = sorted(set(v) - set(TOWNS) - {"synthetic_grid"})
        if unknown:
            raise ValueError(f"unknown map ids {unknown}; known: {', '.join(TOWNS)}, synthetic_grid")
        return tuple(dict.fromkeys(v))

    @field_validator("host")
    @classmethod
    def _host(cls, v: str) -> str:
        if not v or any(c.isspace() for c in v):
            raise ValueError(f"PLANNER_HOST must be an address, got {v!r}")
        return v

    @model_validator(mode="after")
    def _horizon_steps(self) -> Settings:
        if self.max_horizon_steps < 1:
            raise ValueError("PLANNER_MAX_HORIZON_S is shorter than one step (1/15 s)")
        if self.max_admitted_plans < self.max_concurrent_plans:
            raise ValueError(f"PLANNER_MAX_ADMITTED_PLANS ({self.max_admitted_plans}) must be at least "
                             f"PLANNER_MAX_CONCURRENT_PLANS ({self.max_concurrent_plans}): the admitted plans "
                             f"include the ones computing")
        return self

    @property
    def max_horizon_steps(self) -> int:
        return round(self.max_horizon_s / DT_S + 1e-9)


@functools.lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings (read once from the environment)."""
    return Settings()
