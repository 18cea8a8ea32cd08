"""The scripted driver's longitudinal model: IDM with per-agent parameters, obstacles as gaps.

Every constraint (a leader, a red light's stop line, a yield point, the end of the route) is a gap ahead
of the front bumper and the speed of whatever sits there; the driver takes the most cautious IDM
acceleration over all of them (Treiber, Hennecke & Helbing 2000).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DriverParams:
    """Per-agent parameters, each ``(A,)``. Drawn per agent so behaviour is varied and multimodal."""

    speed_factor: np.ndarray     # desired speed = factor * speed limit
    headway_s: np.ndarray        # IDM T
    min_gap_m: np.ndarray        # IDM s0
    accel_mps2: np.ndarray       # IDM a
    decel_mps2: np.ndarray       # IDM b (comfortable)
    lat_accel_mps2: np.ndarray   # curve speed: v <= sqrt(a_lat * R)
    yellow_decel_mps2: np.ndarray  # stops for yellow/red when it can with at most this deceleration

    @staticmethod
    def sample(num: int, rng: np.random.Generator) -> DriverParams:
        return DriverParams(
            speed_factor=rng.uniform(0.75, 1.1, num),
            headway_s=rng.uniform(1.0, 2.0, num),
            min_gap_m=rng.uniform(2.0, 3.5, num),
            accel_mps2=rng.uniform(1.0, 2.2, num),
            decel_mps2=rng.uniform(1.5, 2.5, num),
            lat_accel_mps2=rng.uniform(1.8, 2.8, num),
            yellow_decel_mps2=rng.uniform(2.5, 4.0, num),
        )

    def rows(self, index) -> DriverParams:
        return DriverParams(**{k: v[index] for k, v in self.__dict__.items()})


MAX_BRAKE_MPS2 = 8.0
IDM_DELTA = 4.0


def idm_accel(v, v0, gap, dv, p: DriverParams) -> np.ndarray:
    """IDM acceleration for speed ``v``, desired speed ``v0``, bumper gap ``gap`` (inf: free road) and
    approach rate ``dv = v - v_obstacle``; all ``(A,)`` or broadcastable."""
    v0 = np.maximum(v0, 0.1)
    free = 1.0 - (v / v0) ** IDM_DELTA
    s_star = p.min_gap_m + np.maximum(0.0, v * p.headway_s + v * dv / (2.0 * np.sqrt(p.accel_mps2 * p.decel_mps2)))
    inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.1)) ** 2, 0.0)
    return p.accel_mps2 * (free - inter)
