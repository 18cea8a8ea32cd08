"""Which stop-sign lines the AV has already stopped at and cleared, read from its own history: the memory a
stateless ``POST /plan`` cannot carry from one request to the next.

The longitudinal prior stops at a stop or yield sign's line, stands still for ``STOP_SIGN_WAIT_S`` (1 s),
then goes, carrying [still-time, the line cleared] through the rollout (``training.lead.sign_scan``, the
expert's rule in ``core.sim.world``). A served rollout starts from the request, and the model's warm-up sees
only its 11-step (0.67 s) history: standing at a sign, every plan waits the remaining 0.33 s, the client
follows 0.2 s of it and asks again, and the AV never leaves the line (``bench/served_stall.py``: 4 of the 5
segments the served learned planner stalled on, every plan standing exactly 4 steps before moving off).

The service replays the same rule over the request's whole AV history (the client sends up to
``max_history_steps``; 4 s covers the standing second and the launch past the line) and packs no line the
AV has cleared. The signs are read only by the prior, not by the network (``core.features``), so dropping a
cleared one changes nothing else the model sees, and the exported graph stays as it is.
"""

from __future__ import annotations

import numpy as np

from core.geometry import polyline_arclength, project_to_polyline
from core.scene import DT_S
from core.sim.world import STOP_SIGN_WAIT_S

# the prior's constants: ``training.lead`` imports them from here (core may not import torch)
STILL_MPS = 0.1               # standing still
SIGN_CLEAR_GAP_M = 2.0        # a line counts as stopped at within this bumper gap ...
SIGN_CLEAR_MPS = 0.3          # ... below this speed
STOP_LINE_CORRIDOR_M = 1.5    # a line within this of the route, ...
ALIGNED_COS = 0.7             # ... facing within 45 deg of it, ...
RANGE_M = 60.0                # ... from 1 m behind the bumper to this far ahead, is on the AV's way


def _route_tangents(polyline: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(N, 2) unit direction of the polyline's segment at arc lengths s."""
    arc = polyline_arclength(polyline)
    seg = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(polyline) - 2)
    d = polyline[seg + 1] - polyline[seg]
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)


def cleared_lines(ego_hist: np.ndarray, line_xy: np.ndarray, line_dir: np.ndarray, route_polyline: np.ndarray,
                  dt_s: float = DT_S) -> np.ndarray:
    """(G,) True for the sign lines the AV has cleared during its history, by the prior's rule.

    ego_hist (H, 7) map-frame [x, y, heading, speed, length, width, valid] rows, oldest first; line_xy,
    line_dir (G, 2) the lines' points and unit directions (map frame); route_polyline (P, 2) the goal route.
    The speed at each step is the one the prior reads, the displacement along the previous heading per step
    (the request's first row: its given speed); an invalid row resets the still-time.
    """
    n_lines = len(line_xy)
    if n_lines == 0 or len(ego_hist) < 2 or len(route_polyline) < 2:
        return np.zeros(n_lines, bool)
    poly = np.asarray(route_polyline, np.float64)
    # a served route starts where the AV is now: continue it backwards along its first segment, so that the
    # history (behind the start) projects onto it instead of all onto its first point
    d0 = poly[1] - poly[0]
    back = float(np.hypot(*np.diff(ego_hist[:, :2], axis=0).T).sum()) + 10.0
    poly = np.vstack([poly[0] - back * d0 / max(float(np.linalg.norm(d0)), 1e-9), poly])
    x, y, h, v0, length, valid = (ego_hist[:, k] for k in (0, 1, 2, 3, 4, 6))
    v = np.empty(len(ego_hist))
    v[0] = v0[0]
    v[1:] = (np.diff(x) * np.cos(h[:-1]) + np.diff(y) * np.sin(h[:-1])) / dt_s
    s_av, _ = project_to_polyline(np.stack([x, y], -1), poly)
    s_line, off_line = project_to_polyline(line_xy, poly)
    aligned = np.einsum("gk,gk->g", _route_tangents(poly, s_line), line_dir) > ALIGNED_COS
    near_route = aligned & (np.abs(off_line) < STOP_LINE_CORRIDOR_M)
    # still-time summed in float32 as the prior sums it: 15 steps of 1/15 s reach 1 s there exactly when here
    wait, step, cleared = np.float32(0.0), np.float32(dt_s), -np.inf
    for t in range(len(ego_hist)):
        ok = valid[t] > 0.5 and (t == 0 or valid[t - 1] > 0.5)
        wait = np.float32(wait + step) if ok and v[t] < STILL_MPS else np.float32(0.0)
        gap = s_line - s_av[t] - 0.5 * length[t] - 0.5
        open_ = near_route & (gap > -1.0) & (gap < RANGE_M) & (s_line > cleared + 0.1)
        if not ok or not open_.any():
            continue
        g = np.where(open_, gap, np.inf)
        i = int(np.argmin(g))
        if g[i] < SIGN_CLEAR_GAP_M and v[t] < SIGN_CLEAR_MPS and wait >= np.float32(STOP_SIGN_WAIT_S):
            cleared = float(s_line[i])
    return near_route & (s_line <= cleared + 0.1)
