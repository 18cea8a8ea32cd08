"""Service settings from environment variables (prefix ``PLANNER_``), validated at start-up.

    PLANNER_HOST=127.0.0.1 PLANNER_PORT=8000 PLANNER_MODEL_DIR=models/default
    PLANNER_MAP_CACHE=/tmp/mapcache  PLANNER_MAPS=carla_Town03,carla_Town01   (default: every fetched town)
    PLANNER_MAX_BODY_BYTES  PLANNER_MAX_AGENTS  PLANNER_MAX_HISTORY_STEPS  PLANNER_MAX_SAMPLES
    PLANNER_MAX_HORIZON_S  PLANNER_ONNX_THREADS  PLANNER_MAX_CONCURRENT_PLANS  PLANNER_WORKERS

The limits become schema bounds of the HTTP API (``service.api.schemas`` reads them once at import), so
clients see them in the OpenAPI document. ``PLANNER_MAP_CACHE`` is the same variable ``core.maps.fetch``
reads. A bad value is a clear error naming the variable, never a silent default.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Annotated

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from core.maps.fetch import TOWNS
from core.scene import DT_S

MAX_BODY_BYTES_CEILING = 64 * 1024 * 1024     # beyond this a single planning request is a mistake or an attack


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="PLANNER_", extra="ignore", frozen=True)

    host: str = Field("127.0.0.1", description="bind address (127.0.0.1: local only; the container sets 0.0.0.0)")
    port: int = Field(8000, ge=1, le=65535)
    workers: int = Field(1, ge=1, le=16, description="uvicorn worker processes (python -m service)")
    model_dir: Path = Field(Path("models/default"), description="exported model: model.onnx + manifest.json")
    map_cache: Path | None = Field(None, description="CARLA map cache (planner maps fetch); None: core's default")
    maps: Annotated[tuple[str, ...] | None, NoDecode] = Field(
        None, description="maps to serve, comma-separated ids; unset: every town in the map cache")
    max_body_bytes: int = Field(2_000_000, ge=1024, le=MAX_BODY_BYTES_CEILING)
    max_agents: int = Field(128, ge=1, le=1024)
    max_history_steps: int = Field(30, ge=1, le=150, description="states per history, 1/15 s apart")
    max_future_steps: int = Field(135, ge=1, le=1350, description="states per agent future, 1/15 s apart")
    max_samples: int = Field(64, ge=1, le=1024)
    max_horizon_s: float = Field(9.0, gt=0, le=60.0)
    max_alternatives: int = Field(5, ge=1, le=10)
    # 1: the step's ops are too small to split (bench/results/export.md: 66 ms with 1 thread, 90 with 2);
    # a 2-core machine is used by running max_concurrent_plans requests side by side instead
    onnx_threads: int = Field(1, ge=1, le=64)
    rollout_splits: int = Field(2, ge=1, le=16, description="a plan's samples run in this many groups side by side")
    max_concurrent_plans: int = Field(2, ge=1, le=64, description="plans computed at once; more requests queue")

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
        return self

    @property
    def max_horizon_steps(self) -> int:
        return round(self.max_horizon_s / DT_S + 1e-9)


@functools.lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings (read once from the environment)."""
    return Settings()
