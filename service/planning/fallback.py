"""The fallback plan when no sampled candidate is valid: a comfortable stop along the route.

The AV brakes at a constant ``COMFORT_DECEL_MPS2`` (2.5 m/s^2, firm but comfortable; from 14 m/s it stops
in 5.6 s over 39 m) along the route polyline from its projection onto it, its lateral offset and heading
difference from the polyline fading out linearly over ``OFFSET_FADE_S``. It starts at the AV's
current pose and speed (a reversing AV is treated as stopped). The service verifies it with the same
checks as the samples and flags it, valid or not.
"""

from __future__ import annotations

import numpy as np

from core.geometry import interpolate_polyline, project_to_polyline, wrap_angle
from core.scene import DT_S

COMFORT_DECEL_MPS2 = 2.5
OFFSET_FADE_S = 2.0


def comfortable_stop(pose: np.ndarray, speed_mps: float, polyline: np.ndarray, horizon: int,
                     decel_mps2: float = COMFORT_DECEL_MPS2, dt_s: float = DT_S) -> np.ndarray:
    """(1, T + 1, 3) map-frame poses [x, y, heading] of the stop; index 0 is ``pose`` itself."""
    poly = np.asarray(polyline, dtype=np.float64)
    v0 = max(0.0, float(speed_mps))
    t = np.arange(1, horizon + 1) * dt_s
    t_stop = v0 / decel_mps2
    tc = np.minimum(t, t_stop)
    dist = v0 * tc - 0.5 * decel_mps2 * tc ** 2                                  # (T,) non-decreasing
    s0, d0 = project_to_polyline(np.asarray(pose[:2], dtype=np.float64)[None], poly)
    xy, h = interpolate_polyline(poly, s0[0] + dist)
    offset = d0[0] * np.clip(1.0 - t / OFFSET_FADE_S, 0.0, 1.0)
    normal = np.stack([-np.sin(h), np.cos(h)], axis=-1)
    xy = xy + offset[:, None] * normal
    _, (h0,) = interpolate_polyline(poly, s0)
    h = h + wrap_angle(float(pose[2]) - h0) * np.clip(1.0 - t / OFFSET_FADE_S, 0.0, 1.0)
    if v0 == 0.0:                                # a stopped AV stays exactly where it is
        xy = np.broadcast_to(np.asarray(pose[:2], dtype=np.float64), (horizon, 2))
        h = np.full(horizon, float(pose[2]))
    future = np.concatenate([xy, h[:, None]], axis=1)
    return np.concatenate([np.asarray(pose, dtype=np.float64)[None, :3], future])[None]
