"""The labelled set: a reference planner rolled out in closed loop on every segment of the challenge dataset
(logged route, other agents on their log), each rollout labelled (``labels``), each segment's t0 features
(``features``) beside it. The planner is handed in as a batch callable (the rule planner from
``core.evaluation``, a trained run from ``training.closed_loop``), so core imports no torch."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from core.challenge.features import FEATURE_NAMES, segment_features
from core.challenge.labels import CLOSE_CALL_GAP_M, WINDOW_S, segment_labels
from core.data.reader import DatasetReader
from core.scene import RouteRef, Segment

RolloutBatch = Callable[[list[Segment], list[RouteRef]], list[Segment]]


def label_dataset(reader: DatasetReader, rollout: RolloutBatch, indices=None, batch_size: int = 32,
                  progress: Callable[[int, int], None] | None = None) -> dict[str, np.ndarray]:
    """Arrays over the segments ``indices`` (default all): index, segment_id, run_id, map_id, features
    (N, F) float32, label (N,) bool, positive_fraction (N,), collision / close_call (N,) bool (any step),
    positive_steps (N, T') bool."""
    idx = np.arange(len(reader)) if indices is None else np.asarray(indices, dtype=np.int64)
    cols: dict[str, list] = {k: [] for k in ("index", "segment_id", "run_id", "map_id", "features", "label",
                                             "positive_fraction", "collision", "close_call", "positive_steps")}
    for k in range(0, len(idx), batch_size):
        chunk = idx[k:k + batch_size]
        segs = [reader[int(i)] for i in chunk]
        outs = rollout(segs, [s.logged_route for s in segs])
        for i, seg, out in zip(chunk, segs, outs, strict=True):
            lab = segment_labels(out)
            cols["index"].append(int(i))
            cols["segment_id"].append(seg.segment_id)
            cols["run_id"].append(seg.run_id)
            cols["map_id"].append(seg.map_id)
            cols["features"].append(segment_features(seg))
            cols["label"].append(lab.label)
            cols["positive_fraction"].append(lab.positive_fraction)
            cols["collision"].append(bool(lab.collision.any()))
            cols["close_call"].append(bool(lab.close_call.any()))
            cols["positive_steps"].append(lab.positive)
        if progress:
            progress(min(k + batch_size, len(idx)), len(idx))
    return {"index": np.array(cols["index"], np.int64), "segment_id": np.array(cols["segment_id"]),
            "run_id": np.array(cols["run_id"]), "map_id": np.array(cols["map_id"]),
            "features": np.stack(cols["features"]).astype(np.float32), "label": np.array(cols["label"], bool),
            "positive_fraction": np.array(cols["positive_fraction"], np.float32),
            "collision": np.array(cols["collision"], bool), "close_call": np.array(cols["close_call"], bool),
            "positive_steps": np.stack(cols["positive_steps"]).astype(bool)}


def save_labels(path: Path, arrays: dict[str, np.ndarray], info: dict) -> None:
    """``path`` (.npz) and its sidecar ``path.json`` (command, dataset id, reference planner, definitions)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)  # type: ignore[arg-type]  # numpy's stub reads ** as allow_pickle
    meta = {**info, "feature_names": list(FEATURE_NAMES), "window_s": WINDOW_S, "close_call_gap_m": CLOSE_CALL_GAP_M,
            "n_segments": len(arrays["label"]), "n_positive": int(arrays["label"].sum()),
            "n_collision": int(arrays["collision"].sum()), "n_runs": len(set(arrays["run_id"].tolist()))}
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")


def load_labels(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads(path.with_suffix(".json").read_text())
