"""A PDM-Closed-style rule planner (after Dauner et al., "Parting with Misconceptions about Learning-based
Vehicle Motion Planning", CoRL 2023): numpy only, no network.

1. Centerline: the route polyline (our router's lane sequence, lane-change diagonals included, so a route
   that needs a lane change makes every proposal change lanes) resampled at ``PATH_STEP_M`` and smoothed
   with a moving average (as ``core.sim.paths`` does for the scripted driver).
2. Proposals: IDM (Treiber et al. 2000, ``core.sim.driver.idm_accel``) at ``speed_fractions`` x the speed
   limit (capped by curve speeds ahead, reachable with comfortable braking) x ``lateral_offsets_m`` from
   the centerline: 5 x 3 = 15, as in PDM-Closed.
3. Forward simulation: each proposal is driven by a kinematic bicycle whose steering is pure pursuit on
   its offset line, its acceleration the IDM's against the nearest obstacle in its corridor at that time:
   agents' predicted boxes (the caller's forecast: constant velocity in ``core.planning.drive``, as
   PDM-Closed), red lights (and yellow ones it can stop for comfortably) at their stop lines, the route's
   end. So every proposal starts at the AV's real pose and speed and is drivable.
4. Scoring: the candidates' verification (``core.planning.verify``: AV-at-fault collision, drivable area,
   road-route, kinematics) gates, like PDM's multiplicative metrics; the rest is PDM's weighted average
   (5 progress + 5 TTC + 2 comfort) / 12, with progress normalised by the best proposal's (all 1 when
   the best gets under ``MIN_PROGRESS_M``), minus ``OFFSET_PENALTY_PER_M`` per metre of lateral offset.

Where ours differs from PDM-Closed: a pure-pursuit tracker instead of an LQR; 15 Hz and the caller's
horizon instead of 10 Hz / 4 s; no driving-direction metric (the road-route check covers leaving the
route's road); TTC from the IDM's leader in the corridor (gap / closing speed < ``TTC_MIN_S``), not
nuPlan's projected-box test; the offset penalty (PDM has none: on a curve its inner offset wins on
progress); comfort from our kinematic summaries with nuPlan's bounds; side contacts
count as the AV's fault (see ``verify``); stop signs are not handled (a stateless replanner would wait at
one forever); when no proposal is valid the least bad one is driven (latest counted collision first),
where PDM drives its best-scoring zero-score proposal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.geometry import polyline_arclength, project_to_polyline, resample_polyline, wrap_angle
from core.metrics.lane_query import FastLaneQuery
from core.planning.verify import NO_FAILURE, KinematicLimits, Verification, verify
from core.scene import DT_S
from core.sim.driver import MAX_BRAKE_MPS2, DriverParams, idm_accel

PATH_STEP_M = 1.0
SMOOTH_WINDOW_M = 6.0
CORRIDOR_MARGIN_M = 0.3        # lateral clearance beyond both half widths that counts as "in my lane"
MIN_PROGRESS_M = 5.0           # PDM: below this best progress, progress does not discriminate
STOP_SPEED_MPS = 0.3           # braking below this speed halts (IDM alone approaches a stop asymptotically)
TTC_MIN_S = 0.95               # nuPlan's time-to-collision bound
COMFORT = {"max_accel_mps2": 2.40, "max_decel_mps2": 4.05, "max_lateral_accel_mps2": 4.89,
           "jerk_rms_mps3": 4.13}  # nuPlan's ego_is_comfortable bounds (jerk: ours is an rms)
WEIGHTS = {"progress": 5.0, "ttc": 5.0, "comfort": 2.0}
OFFSET_PENALTY_PER_M = 0.05    # ours: keep to the centre unless an offset scores clearly better (the inner
                               # side of a curve gains ~10 % projected progress per metre at R = 10 m)


@dataclass(frozen=True)
class RuleConfig:
    """Proposal grid and driver parameters (PDM-Closed's grid; IDM values of a calm driver)."""

    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    lateral_offsets_m: tuple[float, ...] = (-1.0, 0.0, 1.0)
    accel_mps2: float = 1.5
    decel_mps2: float = 3.0          # IDM b; the IDM may brake harder (up to MAX_BRAKE_MPS2) when it must
    headway_s: float = 1.5
    min_gap_m: float = 2.0
    lat_accel_mps2: float = 2.5      # curve speed: v <= sqrt(a_lat / kappa)
    yellow_decel_mps2: float = 3.0   # stops for yellow when it can with at most this deceleration
    red_decel_mps2: float = 6.0      # ... and for red up to this (beyond it, it cannot stop before the line)
    wheelbase_fraction: float = 0.6  # wheelbase / length
    max_steer_rad: float = 0.6
    lookahead_s: float = 0.6         # pure-pursuit look-ahead = max(lookahead_min_m, v * lookahead_s)
    lookahead_min_m: float = 3.0


DEFAULT_CONFIG = RuleConfig()


@dataclass(frozen=True)
class Centerline:
    """xy (M, 2) at PATH_STEP_M, s (M,), heading (M,), curve-speed cap (M,) m/s (before the speed limit)."""

    xy: np.ndarray
    s: np.ndarray
    heading: np.ndarray
    curve_cap_mps: np.ndarray
    ends_route: bool = True          # the last point is the route's end (the AV stops there)

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def window(self, s_lo: float, s_hi: float) -> Centerline:
        """The part between arc lengths ``s_lo`` and ``s_hi`` (at least two points), arc re-based to 0: the
        planner projects onto a short window, not the whole route."""
        i0 = int(np.clip(np.searchsorted(self.s, s_lo) - 1, 0, len(self.s) - 2))
        i1 = int(np.clip(np.searchsorted(self.s, s_hi) + 1, i0 + 2, len(self.s)))
        sl = slice(i0, i1)
        return Centerline(self.xy[sl], self.s[sl] - self.s[i0], self.heading[sl], self.curve_cap_mps[sl],
                          self.ends_route and i1 == len(self.s))

    def at(self, s: np.ndarray, offset_m: np.ndarray | float = 0.0) -> np.ndarray:
        """Points (N, 2) at arc lengths ``s`` (clipped), ``offset_m`` to the left."""
        s = np.clip(s, 0.0, self.s[-1])
        h = np.interp(s, self.s, np.unwrap(self.heading))
        x = np.interp(s, self.s, self.xy[:, 0]) - np.sin(h) * offset_m
        y = np.interp(s, self.s, self.xy[:, 1]) + np.cos(h) * offset_m
        return np.stack([x, y], axis=-1)


def centerline(polyline: np.ndarray, cfg: RuleConfig = DEFAULT_CONFIG) -> Centerline:
    """The smoothed, densely resampled route polyline (P >= 2, 2) and its curve-speed cap."""
    pts = np.asarray(polyline, dtype=np.float64)
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6]
    pts = pts[keep]
    if len(pts) < 2:
        raise ValueError("the route polyline needs two distinct points")
    n = max(2, int(np.ceil(polyline_arclength(pts)[-1] / PATH_STEP_M)) + 1)
    dense = resample_polyline(pts, n)
    k = max(1, int(SMOOTH_WINDOW_M / PATH_STEP_M) // 2)
    if n > 2 * k + 1:        # point-reflected padding keeps the ends in place and straight lines straight
        padded = np.vstack([2 * dense[0] - dense[k:0:-1], dense, 2 * dense[-1] - dense[-2:-k - 2:-1]])
        kernel = np.ones(2 * k + 1) / (2 * k + 1)
        dense = np.stack([np.convolve(padded[:, d], kernel, mode="valid") for d in range(2)], axis=1)
    s = polyline_arclength(dense)
    d = np.gradient(dense, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    kappa = np.abs(np.gradient(np.unwrap(heading))) / np.maximum(np.gradient(s), 1e-6)
    cap = np.sqrt(cfg.lat_accel_mps2 / np.maximum(kappa, 1e-4))
    for i in range(len(cap) - 2, -1, -1):        # reachable from behind with comfortable braking
        cap[i] = min(cap[i], np.sqrt(cap[i + 1] ** 2 + 2 * cfg.decel_mps2 * (s[i + 1] - s[i])))
    return Centerline(dense, s, heading, cap)


@dataclass(frozen=True)
class Proposals:
    """poses (P, T + 1, 3) map frame; speed_mps (P, T + 1); min_ttc_s (P,); offset_m, fraction (P,)."""

    poses: np.ndarray
    speed_mps: np.ndarray
    min_ttc_s: np.ndarray
    offset_m: np.ndarray
    fraction: np.ndarray


def _agent_extents(line: Centerline, boxes: np.ndarray, valid: np.ndarray, reach_m: float):
    """Agents' boxes (A, K, 5) along the centerline: arc min, lateral min/max (A, K) of the corners, and
    the speed component along the path is computed by the caller. Boxes far from the path: NaN."""
    from core.geometry import box_corners

    a, k = boxes.shape[:2]
    s_min = np.full((a, k), np.nan)
    l_min = np.full((a, k), np.nan)
    l_max = np.full((a, k), np.nan)
    h_path = np.full((a, k), np.nan)
    if a == 0:
        return s_min, l_min, l_max, h_path
    ctr = boxes[..., :2].reshape(-1, 2)
    s_c, d_c = project_to_polyline(ctr, line.xy)
    near = (np.abs(d_c) < reach_m + 0.5 * np.hypot(boxes[..., 2], boxes[..., 3]).reshape(-1)) & valid.reshape(-1)
    near &= (s_c > line.s[0]) | (np.abs(d_c) < reach_m + 3.0)
    rows = np.flatnonzero(near)
    if len(rows):
        corners = box_corners(boxes.reshape(-1, 5)[rows])                         # (n, 4, 2)
        sc, dc = project_to_polyline(corners.reshape(-1, 2), line.xy)
        sc, dc = sc.reshape(-1, 4), dc.reshape(-1, 4)
        s_min.reshape(-1)[rows] = sc.min(axis=1)
        l_min.reshape(-1)[rows] = dc.min(axis=1)
        l_max.reshape(-1)[rows] = dc.max(axis=1)
        h_path.reshape(-1)[rows] = np.interp(s_c[rows], line.s, np.unwrap(line.heading))
    return s_min, l_min, l_max, h_path


def propose(pose: np.ndarray, speed_mps: float, length_m: float, width_m: float, line: Centerline,
            speed_limit_mps: float, agent_boxes: np.ndarray, agent_valid: np.ndarray, agent_speed_mps: np.ndarray,
            stop_s_m: np.ndarray, horizon: int, cfg: RuleConfig = DEFAULT_CONFIG, dt_s: float = DT_S) -> Proposals:
    """Forward-simulate every proposal from the AV's ``pose`` [x, y, heading] and speed.

    agent_boxes (A, T + 1, 5), agent_valid, agent_speed_mps (A, T + 1): the forecast, index 0 = now.
    stop_s_m (K,): arc lengths on ``line`` of the stop lines the AV must stop at (red / yellow lights
    already decided by ``stop_lines_to_obey``)."""
    offs = np.repeat(np.asarray(cfg.lateral_offsets_m, float), len(cfg.speed_fractions))
    frac = np.tile(np.asarray(cfg.speed_fractions, float), len(cfg.lateral_offsets_m))
    p = len(offs)
    params = DriverParams(speed_factor=frac, headway_s=np.full(p, cfg.headway_s), min_gap_m=np.full(p, cfg.min_gap_m),
                          accel_mps2=np.full(p, cfg.accel_mps2), decel_mps2=np.full(p, cfg.decel_mps2),
                          lat_accel_mps2=np.full(p, cfg.lat_accel_mps2),
                          yellow_decel_mps2=np.full(p, cfg.yellow_decel_mps2))
    reach = width_m / 2 + CORRIDOR_MARGIN_M + max(abs(o) for o in cfg.lateral_offsets_m)
    a_smin, a_lmin, a_lmax, a_hpath = _agent_extents(line, agent_boxes, agent_valid, reach)
    a_vpath = np.maximum(agent_speed_mps * np.cos(agent_boxes[..., 4] - np.nan_to_num(a_hpath)), 0.0)
    wheelbase = cfg.wheelbase_fraction * length_m
    half_len = length_m / 2

    x = np.full(p, float(pose[0]))
    y = np.full(p, float(pose[1]))
    h = np.full(p, float(pose[2]))
    v = np.full(p, max(0.0, float(speed_mps)))
    poses = np.empty((p, horizon + 1, 3))
    speeds = np.empty((p, horizon + 1))
    poses[:, 0] = pose[:3]
    speeds[:, 0] = v
    min_ttc = np.full(p, np.inf)
    for k in range(horizon):
        s, lat = project_to_polyline(np.stack([x, y], axis=-1), line.xy)
        front = s + half_len
        v0 = np.minimum(frac * speed_limit_mps, np.interp(front, line.s, line.curve_cap_mps))
        # the corridor: from where the AV is laterally to where its proposal wants it
        lo = np.minimum(lat, offs) - width_m / 2 - CORRIDOR_MARGIN_M
        hi = np.maximum(lat, offs) + width_m / 2 + CORRIDOR_MARGIN_M
        gap = np.full(p, np.inf)
        lead_v = np.zeros(p)
        if agent_boxes.shape[0]:
            sm, l0, l1 = a_smin[:, k][None], a_lmin[:, k][None], a_lmax[:, k][None]          # (1, A)
            inside = (l1 >= lo[:, None]) & (l0 <= hi[:, None]) & (sm > s[:, None])          # NaN: False
            g = np.where(inside, np.maximum(sm - front[:, None], 0.0), np.inf)              # (P, A)
            j = np.argmin(g, axis=1)
            gap = g[np.arange(p), j]
            lead_v = np.where(np.isfinite(gap), a_vpath[j, k], 0.0)
            closing = v - lead_v
            with np.errstate(divide="ignore", invalid="ignore"):
                ttc = np.where((closing > 0) & np.isfinite(gap), gap / closing, np.inf)
            min_ttc = np.minimum(min_ttc, ttc)
        acc = idm_accel(v, v0, gap, v - lead_v, params)
        # IDM halts min_gap short of an obstacle: a stop line's virtual obstacle sits that far past it
        stop_gaps = [line.length_m - front + cfg.min_gap_m] if line.ends_route else []
        stop_gaps += [np.where(front - 0.5 < st, np.maximum(st - front, 0.0) + cfg.min_gap_m, np.inf)
                      for st in stop_s_m]
        for sg in stop_gaps:
            acc = np.minimum(acc, idm_accel(v, v0, sg, v, params))
        acc = np.clip(acc, -MAX_BRAKE_MPS2, cfg.accel_mps2)
        # pure pursuit on the offset line, kinematic bicycle about the box centre
        look = np.maximum(cfg.lookahead_min_m, v * cfg.lookahead_s)
        target = line.at(s + look, offs)
        alpha = wrap_angle(np.arctan2(target[:, 1] - y, target[:, 0] - x) - h)
        dist = np.maximum(np.hypot(target[:, 0] - x, target[:, 1] - y), 1e-3)
        steer = np.clip(np.arctan2(2.0 * wheelbase * np.sin(alpha), dist), -cfg.max_steer_rad, cfg.max_steer_rad)
        v_next = np.maximum(v + acc * dt_s, 0.0)
        v_next = np.where((acc < 0.0) & (v_next < STOP_SPEED_MPS), 0.0, v_next)   # halt, not IDM's creep
        ds = 0.5 * (v + v_next) * dt_s
        h_mid = h + 0.5 * ds * np.tan(steer) / wheelbase
        x = x + ds * np.cos(h_mid)
        y = y + ds * np.sin(h_mid)
        h = wrap_angle(h + ds * np.tan(steer) / wheelbase)
        v = v_next
        poses[:, k + 1] = np.stack([x, y, h], axis=-1)
        speeds[:, k + 1] = v
    return Proposals(poses, speeds, min_ttc, offs, frac)


def stop_lines_to_obey(line: Centerline, pose: np.ndarray, speed_mps: float, length_m: float,
                       stops_xy: np.ndarray, stop_state: np.ndarray, cfg: RuleConfig = DEFAULT_CONFIG) -> np.ndarray:
    """Arc lengths (K,) of the light stop lines the AV stops at. ``stops_xy`` (N, 2) the lines on the
    route, ``stop_state`` (N,) their states now (``core.scene`` LIGHT_* codes), held over the horizon as
    the service does. Red: stop unless the front is past the line or it would take more than
    ``red_decel_mps2``; yellow: stop only when it takes at most ``yellow_decel_mps2``; green/unknown: go."""
    from core.scene import LIGHT_RED, LIGHT_YELLOW

    if len(stops_xy) == 0:
        return np.zeros(0)
    s_stop, d_stop = project_to_polyline(stops_xy, line.xy)
    # on this stretch of the centerline (a line behind or beyond the window projects onto its ends)
    on_line = (np.abs(d_stop) < 1.0) & (s_stop > 0.0) & (s_stop < line.length_m - 1e-6)
    (s_av,), _ = project_to_polyline(np.asarray(pose[:2], float)[None], line.xy)
    gap = s_stop - (s_av + length_m / 2)
    need = max(speed_mps, 0.0) ** 2 / (2 * np.maximum(gap, 0.1))
    red = on_line & (stop_state == LIGHT_RED) & (gap > -0.5) & (need <= cfg.red_decel_mps2)
    yellow = on_line & (stop_state == LIGHT_YELLOW) & (gap > 0.0) & (need <= cfg.yellow_decel_mps2)
    return s_stop[red | yellow]


@dataclass(frozen=True)
class RulePlan:
    """The proposals, their verification and score, and the chosen index."""

    proposals: Proposals
    verification: Verification
    score: np.ndarray
    order: np.ndarray          # best first

    @property
    def best(self) -> int:
        return int(self.order[0])


def score(prop: Proposals, ver: Verification) -> np.ndarray:
    """(P,) PDM's weighted average, times the verification's gate (see the module docstring)."""
    valid = ver.valid
    best = float(ver.progress_m[valid].max()) if valid.any() else float(ver.progress_m.max())
    progress = np.clip(ver.progress_m / best, 0.0, 1.0) if best >= MIN_PROGRESS_M else np.ones(len(valid))
    ttc = (prop.min_ttc_s >= TTC_MIN_S).astype(float)
    comfort = np.ones(len(valid), bool)
    for k, bound in COMFORT.items():
        comfort &= getattr(ver, k) <= bound
    w = WEIGHTS
    total = (w["progress"] * progress + w["ttc"] * ttc + w["comfort"] * comfort) / sum(w.values())
    total = total - OFFSET_PENALTY_PER_M * np.abs(prop.offset_m)
    return np.asarray(valid * total, dtype=np.float64)


def choose(prop: Proposals, ver: Verification, sc: np.ndarray) -> np.ndarray:
    """Proposal indices best first: valid ones by score, ties to the centre line, then the faster; then
    the invalid by how late their counted collision comes (none is latest), then progress."""
    coll = ver.counted_collision_step
    late = np.where(coll == NO_FAILURE, np.iinfo(np.int64).max, coll)
    return np.lexsort((-prop.fraction, np.abs(prop.offset_m), -ver.progress_m * ~ver.valid, -late,
                       -np.round(sc, 6), ~ver.valid))


def plan(pose: np.ndarray, speed_mps: float, length_m: float, width_m: float, line: Centerline,
         route_polyline: np.ndarray, speed_limit_mps: float, agent_boxes: np.ndarray, agent_valid: np.ndarray,
         agent_speed_mps: np.ndarray, agent_ids: np.ndarray, stop_s_m: np.ndarray, lanes: FastLaneQuery,
         road_lanes: frozenset[int], horizon: int, cfg: RuleConfig = DEFAULT_CONFIG,
         limits: KinematicLimits | None = None, collision_rule: str = "at_fault") -> RulePlan:
    """Propose, verify (against the forecast's future steps 1..T), score and rank. Agent arrays are
    (A, T + 1, ...) with index 0 = now."""
    prop = propose(pose, speed_mps, length_m, width_m, line, speed_limit_mps, agent_boxes, agent_valid,
                   agent_speed_mps, stop_s_m, horizon, cfg)
    ver = verify(prop.poses, length_m, width_m, speed_mps, agent_boxes[:, 1:], agent_valid[:, 1:], agent_ids,
                 lanes, road_lanes, route_polyline, limits, agent_speed_mps=agent_speed_mps[:, 1:],
                 collision_rule=collision_rule)
    sc = score(prop, ver)
    return RulePlan(prop, ver, sc, choose(prop, ver, sc))
