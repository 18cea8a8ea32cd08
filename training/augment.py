"""Recovery demonstrations synthesised from the log (DART / ChauffeurNet-style perturbations).

Why: the scripted expert tracks its lane centre exactly, so behaviour cloning never sees an AV off the
centre and never sees a correction; the policy learns to repeat its previous action (gain ~1.0 on it)
and, once it drifts in closed loop, does not steer back (``planner diagnose`` measures both). A
perturbed example shifts the AV sideways by ``d0`` with a heading error ``e0`` over the whole history
(as if it had been drifting), then returns to the logged path over a recovery distance with a cubic
Hermite blend that matches the offset and its slope at the current step and ends at zero offset and zero
slope. The expert's delta actions along that path (``training.batch.collate`` derives them from the
poses) are the recovery a good driver would make; the timing along the path (speed profile) is the log's.

Offsets are in arc length s along the logged path: d(s) = d0 + e0 (s - s_c) over the history and
d(s) = H00(u) d0 + H10(u) L e0 with u = (s - s_c) / L after it (0 for u >= 1); the perturbed pose is the
logged position + d(s) times the logged left normal, heading + atan(dd/ds). A stopped AV (no arc length)
keeps its offset, which is what it can do without moving.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from training.batch import SceneExample


@dataclass(frozen=True)
class Perturbation:
    probability: float = 0.5           # share of training examples perturbed
    max_offset_m: float = 1.0          # d0 ~ U(-max, max)
    max_heading_rad: float = 0.06      # e0 ~ U(-max, max)
    recover_s: float = 2.0             # recovery distance L = max(speed * recover_s, min_recover_m)
    min_recover_m: float = 8.0


def perturbed_pose(pose: np.ndarray, current: int, d0: float, e0: float, recover_m: float) -> np.ndarray:
    """pose (S, 3) scene-frame [x, y, heading] of the logged AV, ``current`` the index of the current step;
    returns the perturbed (S, 3) (module docstring)."""
    pose = np.asarray(pose, dtype=np.float64)
    step = np.linalg.norm(np.diff(pose[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(step)])
    rel = s - s[current]
    d, slope = np.empty_like(rel), np.empty_like(rel)
    past = np.arange(len(rel)) <= current
    d[past], slope[past] = d0 + e0 * rel[past], e0
    u = np.clip(rel[~past] / recover_m, 0.0, 1.0)
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    dh00, dh10 = 6 * u**2 - 6 * u, 3 * u**2 - 4 * u + 1
    d[~past] = h00 * d0 + h10 * recover_m * e0
    slope[~past] = dh00 * d0 / recover_m + dh10 * e0
    h = pose[:, 2]
    normal = np.stack([-np.sin(h), np.cos(h)], axis=-1)
    return np.concatenate([pose[:, :2] + d[:, None] * normal, (h + np.arctan(slope))[:, None]], axis=-1)


def perturb_example(example: SceneExample, rng: np.random.Generator, cfg: Perturbation) -> SceneExample:
    """With probability ``cfg.probability`` a copy of ``example`` whose AV track is a recovery from a
    random offset; otherwise ``example`` itself. Draws the same number of random numbers either way."""
    draw = rng.random(3)
    if draw[0] >= cfg.probability:
        return example
    d0 = (2.0 * draw[1] - 1.0) * cfg.max_offset_m
    e0 = (2.0 * draw[2] - 1.0) * cfg.max_heading_rad
    current = example.history - 1
    recover = max(float(example.av_speed[current]) * cfg.recover_s, cfg.min_recover_m)
    return dataclasses.replace(example, av_pose=perturbed_pose(example.av_pose, current, d0, e0, recover))
