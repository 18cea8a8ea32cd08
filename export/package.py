"""``planner export``: a trained run (``planner train``) as a model directory the service loads, ``model.onnx``
(``export.onnx_export.export_graphs``) and its manifest (``export.manifest``): inputs, limits, feature
packing, the training run, dataset and commit it came from, and its evaluation summary."""

from __future__ import annotations

from pathlib import Path

import onnx
import torch

from export.onnx_export import MAX_HORIZON_STEPS, MAX_SAMPLES, OPSET, checked_bytes, export_graphs

BATCHED_FILE = "model_batched.onnx"


def export_run(run_dir: str | Path, out_dir: str | Path, name: str | None = None, version: str | None = None,
               eval_report: str | Path | None = None, command: str | None = None) -> dict:
    """Export ``run_dir`` (config.json + best.pt, else checkpoint.pt, of ``planner train``) to ``out_dir``;
    returns the manifest. The evaluation summary comes from ``eval_report`` or else reports/<run name>_unbiased.json."""
    import dataclasses
    import datetime
    import json
    import subprocess

    import onnxruntime as ort

    from core.fileio import atomic_write
    from core.scene import DT_S
    from export.manifest import (
        FORMAT,
        ModelError,
        evaluation_summary,
        io_spec,
        sha256_bytes,
        write_manifest,
    )
    from export.runtime import session_options
    from training.closed_loop import LearnedPolicy

    run_dir, out_dir = Path(run_dir), Path(out_dir)
    learned = LearnedPolicy(run_dir)
    if learned.route_source != "goal":      # /plan conditions every model on the request's goal route
        raise ModelError(f"{run_dir} was trained not told the goal (--lane-follow, an ablation): the service gives "
                         "every model the goal route, so it cannot serve it")
    policy, features = learned.policy, learned.features
    report_path = Path(eval_report) if eval_report else Path("reports") / f"{run_dir.name}_unbiased.json"
    if eval_report and not report_path.is_file():
        raise ModelError(f"--eval-report {report_path}: no such file")
    evaluation = (evaluation_summary(json.loads(report_path.read_text()), str(report_path))
                  if report_path.is_file() else None)

    graphs = export_graphs(policy, features, batched=True)
    data = checked_bytes(graphs.model)
    session = ort.InferenceSession(data, session_options(1), providers=["CPUExecutionProvider"])
    assert graphs.batched is not None
    batched = checked_bytes(graphs.batched)
    batched_session = ort.InferenceSession(batched, session_options(1), providers=["CPUExecutionProvider"])
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(out_dir / "model.onnx", lambda f: f.write(data))
    atomic_write(out_dir / BATCHED_FILE, lambda f: f.write(batched))
    digest = sha256_bytes(data)

    def git(*args: str) -> str | None:
        try:
            return subprocess.run(["git", *args], capture_output=True, text=True, check=True,
                                  cwd=Path(__file__).parent).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return None

    import importlib.metadata as md

    info = learned.run_info
    manifest = {
        "format": FORMAT,
        "name": name or run_dir.name,
        "version": version or f"{run_dir.name}-step{learned.step}-{digest[:8]}",
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "files": {"model": {"path": "model.onnx", "sha256": digest, "bytes": len(data)},
                  "batched": {"path": BATCHED_FILE, "sha256": sha256_bytes(batched), "bytes": len(batched)}},
        "sha256": digest,
        "opset": OPSET,
        "ir_version": graphs.model.ir_version,
        "producer": graphs.model.producer_name,
        "inputs": io_spec(session.get_inputs()),
        "outputs": io_spec(session.get_outputs()),
        "dt_s": DT_S,
        "history_steps": features.history,
        "limits": {"max_samples": MAX_SAMPLES, "max_horizon_steps": MAX_HORIZON_STEPS},
        "num_components": policy.cfg.num_components,
        "uses_route": policy.cfg.encoder.use_route,
        "feature_config": dataclasses.asdict(features),
        "rollout": {"graph": "prepare + Loop(step)", "noise": "gumbel (S, T, K) + normal (S, T, 3) inputs",
                    "frame": "scene frame of core.features.pack (the AV's current pose)"},
        # B scenes x S samples in one call (cross-request batching): the same inputs and outputs with a leading B
        "batched": {"graph": "Loop(prepare per scene) + Loop(step over B x S rows)",
                    "inputs": io_spec(batched_session.get_inputs()),
                    "outputs": io_spec(batched_session.get_outputs())},
        "training": {"run": str(run_dir), "step": learned.step, "checkpoint_file": learned.checkpoint_file,
                     "config": info.get("config"), "features": info.get("features"), "init_from": info.get("init_from"),
                     "model": info.get("model"), "dataset_id": info.get("dataset_id"),
                     "git_commit": info.get("git_commit"), "command": info.get("command"),
                     "created": info.get("created")},
        "dataset_id": info.get("dataset_id"),
        # dirty: uncommitted changes to the code, not the files this export has just (re)written
        "export": {"command": command, "git_commit": git("rev-parse", "HEAD"),
                   "git_dirty": bool(git("status", "--porcelain", "--", ":/", f":(exclude){out_dir.resolve()}")),
                   "torch": torch.__version__,
                   "onnx": onnx.__version__, "onnxruntime": md.version("onnxruntime")},
        "evaluation": evaluation,
    }
    write_manifest(out_dir, manifest)
    return manifest
