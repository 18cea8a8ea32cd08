"""The files of a run directory (``planner train --out``): their names, the checkpoint and JSON writers and
readers (atomic: a kill mid-write leaves the old file or the new one), the RNG states a checkpoint carries,
the git commit a run records and the training-curves plot."""

from __future__ import annotations

import json
import math
import random
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import torch

from core.fileio import atomic_write

CHECKPOINT_FILE = "checkpoint.pt"
BEST_FILE = "best.pt"                                 # the policy with the best closed-loop validation success
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CURVES_FILE = "curves.png"


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    atomic_write(path, lambda f: torch.save(state, f))


def load_checkpoint(path: Path) -> dict[str, Any]:
    return torch.load(path, map_location="cpu", weights_only=True)


def write_json(path: Path, obj: Any) -> None:
    atomic_write(path, lambda f: f.write(json.dumps(obj, indent=1, allow_nan=False).encode()))


def read_metrics(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def rng_states(noise: torch.Generator) -> dict[str, Any]:
    py = random.getstate()
    np_state: tuple = np.random.get_state(legacy=True)  # type: ignore[assignment]  # noqa: NPY002
    return {"python": [py[0], list(py[1]), py[2]],
            "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
            "torch": torch.get_rng_state(), "noise": noise.get_state()}


def restore_rng_states(states: dict[str, Any], noise: torch.Generator) -> None:
    py = states["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = states["numpy"]
    np.random.set_state((n[0], np.asarray(n[1], np.uint32), n[2], n[3], n[4]))  # noqa: NPY002
    torch.set_rng_state(states["torch"])
    noise.set_state(states["noise"])


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parents[1], check=True,
                             capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def plot_curves(records: list[dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    def series(key):
        pts = [(r["step"], r[key]) for r in records if r.get(key) is not None and math.isfinite(r[key])]
        return ([p[0] for p in pts], [p[1] for p in pts]) if pts else None

    panels = [("BC NLL (nats/step)", ("bc", "val_bc")), ("adversarial", ("discriminator", "mgail")),
              ("total loss / trajectory (m)", ("loss", "trajectory")),
              ("grad norm (pre-clip)", ("grad_norm_policy", "grad_norm_discriminator", "grad_norm_bc_raw",
                                        "grad_norm_closed_loop_raw")),
              ("closed-loop validation (%)", ("val_success", "val_offroad", "val_collision", "val_route_failure")),
              ("discriminator accuracy", ("d_expert_acc", "d_policy_acc"))]
    fig, axes = plt.subplots(2, 3, figsize=(14, 7), constrained_layout=True)
    for ax, (name, keys) in zip(axes.flat, panels, strict=True):
        for key in keys:
            if (s := series(key)) is not None:
                ax.plot(*s, marker="o" if key.startswith("val_") else None, ms=3, lw=1, label=key)
        if name.startswith("grad") and ax.lines:
            ax.set_yscale("log")
        ax.set_title(name)
        ax.set_xlabel("step")
        if ax.lines:
            ax.legend(fontsize=8)
    fig.suptitle(title)
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=90))
    plt.close(fig)
