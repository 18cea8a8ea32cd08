"""The fallback plan when no sampled candidate is valid: a comfortable stop along the route.

The AV brakes at a constant ``COMFORT_DECEL_MPS2`` (2.5 m/s^2, firm but comfortable; from 14 m/s it stops
in 5.6 s over 39 m) along a path that runs straight from the AV to the route ``JOIN_M`` ahead of its
projection and then follows the route polyline; the heading is the path's, plus the AV's initial heading
difference fading out over ``OFFSET_FADE_S``. It starts at the AV's current pose and speed (a reversing
AV is treated as stopped). The service verifies it with the same
checks as the samples and flags it, valid or not.
"""

from __future__ import annotations

import numpy as np

from core.geometry import dedupe_polyline, interpolate_polyline, polyline_arclength, project_to_polyline, wrap_angle
from core.scene import DT_S

COMFORT_DECEL_MPS2 = 2.5
OFFSET_FADE_S = 2.0
JOIN_M = 3.0


def comfortable_stop(pose: np.ndarray, speed_mps: float, polyline: np.ndarray, horizon: int,
                     decel_mps2: float = COMFORT_DECEL_MPS2, dt_s: float = DT_S) -> np.ndarray:
    """(1, T + 1, 3) map-frame poses [x, y, heading] of the stop; index 0 is ``pose`` itself."""
    poly = np.asarray(polyline, dtype=np.float64)
    start = np.asarray(pose[:2], dtype=np.float64)
    v0 = max(0.0, float(speed_mps))
    t = np.arange(1, horizon + 1) * dt_s
    tc = np.minimum(t, v0 / decel_mps2)
    dist = v0 * tc - 0.5 * decel_mps2 * tc ** 2                                  # (T,) non-decreasing
    if v0 == 0.0 or len(poly) < 2:                # a stopped AV stays exactly where it is
        future = np.tile(np.asarray(pose[:3], dtype=np.float64), (horizon, 1))
        return np.concatenate([np.asarray(pose[:3], dtype=np.float64)[None], future])[None]
    # The path: from the AV to the route JOIN_M ahead of its projection, then along the route (the route
    # may start a little ahead of or behind the AV: it starts at the matched waypoint).
    s0, _ = project_to_polyline(start[None], poly)
    arc = polyline_arclength(poly)
    join, _ = interpolate_polyline(poly, s0 + JOIN_M)
    path = np.concatenate([start[None], join, poly[arc > s0[0] + JOIN_M]])
    path = dedupe_polyline(path)
    xy, h = interpolate_polyline(path, dist)
    _, (h0,) = interpolate_polyline(path, np.zeros(1))
    h = h + wrap_angle(float(pose[2]) - h0) * np.clip(1.0 - t / OFFSET_FADE_S, 0.0, 1.0)
    future = np.concatenate([xy, h[:, None]], axis=1)
    return np.concatenate([np.asarray(pose[:3], dtype=np.float64)[None], future])[None]
