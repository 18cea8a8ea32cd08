"""The models one service serves (Triton's model repository, simply).

* ``PLANNER_MODELS=DIR``: every sub-directory of ``DIR`` is a model (what ``planner export`` writes:
  ``model.onnx`` + ``manifest.json``), served under the directory's name, in name order. Plain files and
  hidden entries are ignored; a sub-directory without ``manifest.json`` is refused (a misplaced export must
  not silently vanish from the service). ``PLANNER_MODEL_DIR`` is then not read.
* unset: the one model ``PLANNER_MODEL_DIR`` (as before), under its directory's name (``models/default``:
  ``default``).

The default model (a ``/plan`` without ``options.model``, ``GET /model``, ``/readyz``) is
``PLANNER_DEFAULT_MODEL``, else the first by name. Every model is loaded and checked as the single one
always was (``export.runtime.PolicyRuntime``: sha256 and I/O spec against its manifest; the settings'
limits against the model's); any failure refuses the start, naming the model.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from core.errors import PlannerError
from service.core.config import MODEL_ID_PATTERN, Settings

_MODEL_ID = re.compile(MODEL_ID_PATTERN)
MAX_MODELS = 32               # each is an onnxruntime session (a few MB) plus its warm-up per map


@dataclass(frozen=True)
class ServedModels:
    """name -> ``PolicyRuntime`` in serving order, and the default's name."""

    runtimes: dict[str, Any]
    default: str

    @property
    def names(self) -> list[str]:
        return list(self.runtimes)

    def get(self, name: str | None) -> tuple[str, Any] | None:
        """(name, runtime) of ``name`` (None: the default), or None when no model has that name."""
        key = self.default if name is None else name
        rt = self.runtimes.get(key)
        return None if rt is None else (key, rt)


def model_dirs(settings: Settings) -> list[tuple[str, Path]]:
    """(name, directory) of every model to serve, in serving order (raises PlannerError)."""
    if settings.models is None:
        d = Path(settings.model_dir)
        name = d.resolve().name
        return [(name if _MODEL_ID.fullmatch(name) else "default", d)]
    root = Path(settings.models)
    if not root.is_dir():
        raise PlannerError(f"PLANNER_MODELS={root}: not a directory")
    out = []
    for d in sorted(root.iterdir(), key=lambda p: p.name):
        if d.name.startswith(".") or not d.is_dir():
            continue
        if not (d / "manifest.json").is_file():
            raise PlannerError(f"PLANNER_MODELS={root}: {d.name}/ is not a model directory (no manifest.json; "
                               f"`planner export --out {d}` writes one)")
        if not _MODEL_ID.fullmatch(d.name):
            raise PlannerError(f"PLANNER_MODELS={root}: {d.name!r} is not a model name (1-64 of A-Z a-z 0-9 _ . -, "
                               f"not starting with . or -)")
        out.append((d.name, d))
    if not out:
        raise PlannerError(f"PLANNER_MODELS={root}: no model directory in it (`planner export --out {root}/NAME`)")
    if len(out) > MAX_MODELS:
        raise PlannerError(f"PLANNER_MODELS={root}: {len(out)} models, more than the {MAX_MODELS} one service loads")
    return out


def load_model(settings: Settings, model_dir: Path, name: str) -> Any:
    """One policy runtime, its limits checked against the settings (raises ModelError / PlannerError)."""
    from export.runtime import PolicyRuntime

    manifest = Path(model_dir) / "manifest.json"
    runtime = PolicyRuntime(model_dir, threads=settings.onnx_threads, splits=settings.rollout_splits)
    if settings.max_samples > runtime.max_samples:
        raise PlannerError(f"PLANNER_MAX_SAMPLES={settings.max_samples} exceeds model {name!r}'s limit "
                           f"of {runtime.max_samples} samples ({manifest})")
    if settings.max_horizon_steps > runtime.max_horizon_steps:
        raise PlannerError(f"PLANNER_MAX_HORIZON_S={settings.max_horizon_s} ({settings.max_horizon_steps} steps) "
                           f"exceeds model {name!r}'s limit of {runtime.max_horizon_steps} steps ({manifest})")
    return runtime


def load_models(settings: Settings) -> ServedModels:
    """Every model of the settings, loaded and checked; the default chosen (raises PlannerError/OSError)."""
    runtimes: dict[str, Any] = {}
    for name, d in model_dirs(settings):
        try:
            runtimes[name] = load_model(settings, d, name)
        except PlannerError as exc:
            raise PlannerError(f"model {name!r}: {exc}") from None
    default = settings.default_model or next(iter(runtimes))
    if default not in runtimes:
        raise PlannerError(f"PLANNER_DEFAULT_MODEL={default!r} is not a served model; served: "
                           f"{', '.join(runtimes)}")
    return ServedModels(runtimes, default)
