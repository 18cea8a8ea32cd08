"""Recovery demonstrations synthesised from the log: ChauffeurNet-style perturbations and DART-style noise.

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

DART (Laskey et al., CoRL 2017) instead of one perturbation: why. With teacher forcing the policy sees the
action that led into every state, and along a smooth recovery path "repeat the previous action" is right at
every step but the first, so a Hermite example carries one step of steering signal in ~40 (the shipped
policy's gain on its previous heading change stays 0.99, its steering response 1e-4 rad/step per 0.5 m).
``dart_tracks`` drives the AV in the Frenet frame of the logged path (offset d, heading error e, arc length
s) with a lane-keeping controller, critically damped in arc length, u_c = -(w^2 d + 2 w e) (relative
curvature, 1/m; w = 3 / L with L the recovery distance above, so an offset decays to ~6 % in 1.5 L), while
the *executed* curvature is u_c + nu with nu an AR(1) noise: the track the model is fed wanders and
corrects, and the label of every step is the controller's clean action from the executed state (the next
pose it would have reached), which differs from the previous executed action by the noise it must undo.
A second, longitudinal channel does the same for speed: the arc length ahead of the log and the speed
error follow a critically damped speed keeper (time constant ``speed_time_s``) plus an AR(1) acceleration
noise while the log moves (a stopped AV stays put; nothing drives backwards), so the copied previous dx is
wrong by the noise too. The trajectory term's reference is the noise-free controllers from the current
executed state on.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from core.scene import DT_S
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


@dataclass(frozen=True)
class Dart:
    probability: float = 0.5           # share of training examples driven with noise
    max_offset_m: float = 1.0          # d ~ U(-max, max) at the first step of the example
    max_heading_rad: float = 0.06      # e ~ U(-max, max) there
    curvature_std: float = 0.004       # stationary std of the executed curvature noise nu (1/m)
    correlation: float = 0.8           # AR(1) coefficient of both noises per step
    recover_s: float = 2.0             # L = max(speed * recover_s, min_recover_m); w = 3 / L
    min_recover_m: float = 8.0
    max_ahead_m: float = 2.0           # longitudinal: arc length ahead of the log ~ U(-max, max) at first
    max_speed_error_mps: float = 1.0   # speed error ~ U(-max, max) there
    accel_std: float = 0.3             # stationary std of the executed acceleration noise (m/s^2)
    speed_time_s: float = 1.0          # the speed keeper's time constant (critically damped, w_v = 1 / it)


MOVING_MPS = 1.0                       # longitudinal noise only where the log moves (a stopped AV stays put)


def _along(pose: np.ndarray, arc: np.ndarray, k: int, ahead: float) -> np.ndarray:
    """The pose ``ahead`` metres along the logged path from its step ``k`` (straight beyond its ends)."""
    if ahead == 0.0:
        return pose[k]
    target = arc[k] + ahead
    if target <= arc[0] or target >= arc[-1]:
        end = 0 if target <= arc[0] else -1
        rest = target - arc[end]
        h = pose[end, 2]
        return np.array([pose[end, 0] + rest * np.cos(h), pose[end, 1] + rest * np.sin(h), h])
    j = int(np.clip(np.searchsorted(arc, target, side="right") - 1, 0, len(arc) - 2))
    u = (target - arc[j]) / max(arc[j + 1] - arc[j], 1e-9)
    return pose[j] + u * (pose[j + 1] - pose[j])               # headings unwrapped by the caller


def dart_tracks(pose: np.ndarray, speed: np.ndarray, current: int, start: tuple[float, float, float, float],
                nu: np.ndarray, eta: np.ndarray, recover_m: float, cfg: Dart | None = None, dt_s: float = DT_S
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """pose (S, 3) logged AV poses, speed (S,) its logged speeds; start = (d, e, ahead, speed error) at the
    first step; nu (S - 1,) curvature noise (1/m), eta (S - 1,) acceleration noise (m/s^2) per step.
    Returns (executed, label, reference) (S, 3) scene-frame poses and the executed speeds (S,):
    executed[k + 1] is reached from executed[k] with the controllers' commands plus the noise, label[k + 1]
    with the commands alone (label[0] = executed[0]); reference equals executed up to ``current`` and
    continues noise-free after it (module docstring)."""
    cfg = cfg or Dart()
    pose = np.asarray(pose, dtype=np.float64).copy()
    pose[:, 2] = np.unwrap(pose[:, 2])
    speed = np.asarray(speed, dtype=np.float64)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pose[:, :2], axis=0), axis=1))])
    w, wv = 3.0 / recover_m, 1.0 / cfg.speed_time_s
    moving = (speed[:-1] > MOVING_MPS) & (speed[1:] > MOVING_MPS)
    eta = np.where(moving, eta, 0.0)
    n = len(pose)

    def step(k: int, x: np.ndarray, noisy: bool) -> np.ndarray:
        """State x = (d, e, ahead, speed error) at step k -> at k + 1."""
        d, e, ahead, dv = x
        acc = -(wv * wv * ahead + 2.0 * wv * dv)
        dv1 = max(dv + dt_s * (acc + (eta[k] if noisy else 0.0)), -speed[k + 1])     # never backwards
        ahead1 = ahead + 0.5 * dt_s * (dv + dv1)
        ds = max(arc[k + 1] + ahead1 - arc[k] - ahead, 0.0)                                # executed arc length
        e1 = e + ds * (-(w * w * d + 2.0 * w * e) + (nu[k] if noisy else 0.0))
        return np.array([d + ds * np.sin(0.5 * (e + e1)), e1, ahead1, dv1])

    def place(k: int, x: np.ndarray) -> np.ndarray:
        base = _along(pose, arc, k, float(x[2]))
        normal = np.array([-np.sin(base[2]), np.cos(base[2])])
        return np.array([*(base[:2] + x[0] * normal), base[2] + x[1]])

    x = np.asarray(start, dtype=np.float64)
    ref = x.copy()
    executed, label, reference = (np.empty((n, 3)) for _ in range(3))
    v = np.empty(n)
    executed[0] = label[0] = reference[0] = place(0, x)
    v[0] = speed[0] + x[3]
    for k in range(n - 1):
        label[k + 1] = place(k + 1, step(k, x, False))
        nxt = step(k, x, True)
        ref = nxt.copy() if k < current else step(k, ref, False)
        x = nxt
        executed[k + 1], reference[k + 1], v[k + 1] = place(k + 1, x), place(k + 1, ref), speed[k + 1] + x[3]
    return executed, label, reference, v


def ar1_noise(rng: np.random.Generator, n: int, std: float, rho: float) -> np.ndarray:
    """(n,) stationary AR(1) samples with standard deviation ``std`` and coefficient ``rho``."""
    z = rng.standard_normal(n)
    out = np.empty(n)
    prev = z[0] * std
    for k in range(n):
        prev = prev if k == 0 else rho * prev + np.sqrt(1.0 - rho * rho) * std * z[k]
        out[k] = prev
    return out


def dart_example(example: SceneExample, rng: np.random.Generator, cfg: Dart) -> SceneExample:
    """With probability ``cfg.probability`` a copy of ``example`` driven by ``dart_tracks`` (AV track and
    speeds = executed, labels and trajectory reference attached); otherwise ``example``. Draws the same
    random numbers either way."""
    draw = rng.random(5)
    n = len(example.av_pose) - 1
    nu = ar1_noise(rng, n, cfg.curvature_std, cfg.correlation)
    eta = ar1_noise(rng, n, cfg.accel_std, cfg.correlation)
    if draw[0] >= cfg.probability:
        return example
    start = ((2.0 * draw[1] - 1.0) * cfg.max_offset_m, (2.0 * draw[2] - 1.0) * cfg.max_heading_rad,
             (2.0 * draw[3] - 1.0) * cfg.max_ahead_m, (2.0 * draw[4] - 1.0) * cfg.max_speed_error_mps)
    if float(example.av_speed[0]) <= MOVING_MPS:                  # a stopped AV keeps its place and speed
        start = (start[0], start[1], 0.0, 0.0)
    current = example.history - 1
    recover = max(float(example.av_speed[current]) * cfg.recover_s, cfg.min_recover_m)
    executed, label, reference, v = dart_tracks(example.av_pose, example.av_speed, current, start, nu, eta, recover,
                                                cfg)
    return dataclasses.replace(example, av_pose=executed, av_speed=v, av_label=label, av_reference=reference)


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
