"""``manifest.json`` of an exported model: what the ONNX file is, what it expects, where it came from.

Standard library only (``export.runtime`` reads it; neither may import torch). Schema (``FORMAT``):

* name, version, created (UTC ISO 8601), format
* files: {role: {path, sha256, bytes}} (role "model": the closed-loop rollout graph; optional "batched": the
  same rollout for B scenes in one call, ``export.batched_export``), sha256 (= the model's)
* batched (with files.batched): {graph, inputs, outputs} of the batched graph, as inputs / outputs below
* opset, ir_version, producer: the ONNX file's; inputs / outputs: [{name, shape, dtype}] exactly as an
  onnxruntime session reports them (shape entries int or a symbolic name: S samples, T horizon steps)
* dt_s, history_steps, limits {max_samples, max_horizon_steps}, num_components, uses_route
* feature_config: the ``core.features.FeatureConfig`` fields the packing must use
* training: {config, model, step, dataset_id, git_commit, command, created} of the run; dataset_id
* export: {command, git_commit, git_dirty, torch, onnx, onnxruntime}
* evaluation: the closed-loop evaluation summary of the checkpoint (``planner eval`` report) or null
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from core.errors import PlannerError
from core.fileio import atomic_write

FORMAT = "mgail-planner-model/1"
MANIFEST = "manifest.json"
REQUIRED = ("format", "name", "version", "created", "files", "sha256", "opset", "inputs", "outputs", "dt_s",
            "history_steps", "limits", "num_components", "uses_route", "feature_config", "training")


class ModelError(PlannerError):
    """An exported model that cannot be used: missing file, corrupt bytes, or an I/O spec that does not
    match its manifest. The message names the file and what mismatched."""

    code = "model_invalid"


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def io_spec(values: Any) -> list[dict[str, Any]]:
    """[{name, shape, dtype}] of onnxruntime ``NodeArg``s (symbolic dims as their names)."""
    return [{"name": v.name, "shape": [d if isinstance(d, int) else str(d) for d in v.shape], "dtype": v.type}
            for v in values]


def evaluation_summary(report: dict[str, Any], path: str) -> dict[str, Any]:
    """The parts of a ``planner eval`` report (reports/NAME.json) worth shipping with the model."""
    keep = ("policy", "test_set", "route", "n_segments", "metrics", "segments_per_map", "dataset", "expert",
            "command")
    return {"report": path, **{k: report[k] for k in keep if k in report}}


def write_manifest(model_dir: Path, manifest: dict[str, Any]) -> Path:
    missing = [k for k in REQUIRED if k not in manifest]
    if missing:
        raise ValueError(f"manifest lacks {missing}")
    path = Path(model_dir) / MANIFEST
    data = (json.dumps(manifest, indent=1, sort_keys=False) + "\n").encode()
    atomic_write(path, lambda f: f.write(data))
    return path


def read_manifest(model_dir: str | Path) -> dict[str, Any]:
    """Parse and check the manifest's shape (not the files: ``export.runtime`` does that)."""
    path = Path(model_dir) / MANIFEST
    if not path.is_file():
        raise ModelError(f"{path}: no manifest (export a model with `planner export`)")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelError(f"{path}: unreadable manifest ({e})") from None
    if not isinstance(manifest, dict):
        raise ModelError(f"{path}: the manifest is not a JSON object")
    missing = [k for k in REQUIRED if k not in manifest]
    if missing:
        raise ModelError(f"{path}: the manifest lacks {', '.join(missing)}")
    if manifest["format"] != FORMAT:
        raise ModelError(f"{path}: format {manifest['format']!r}, this code reads {FORMAT!r}")
    if "model" not in manifest["files"]:
        raise ModelError(f"{path}: files has no 'model' entry")
    return manifest
