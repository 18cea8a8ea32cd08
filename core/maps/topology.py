"""Map topology from geometry: successors from centerline ends, stop lines onto the lanes they control.

Both loaders (Lanelet2 files and the synthetic generator) build lanes without links and call
``link_lanes``; so the real maps and the test maps share one definition of "continues into".
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from core.geometry import project_to_polyline, wrap_angle
from core.maps.types import Lane, StopLine

LINK_TOLERANCE_M = 0.1        # lane end to successor start: the CARLA files join exactly (shared points)
LINK_MAX_HEADING_RAD = 2.6    # 150 deg: only reject a reversal; centerline ends can be kinked (Town03 36221)
STOP_AT_END_M = 1.5           # a stop line this close to an approach lane's end belongs to that end
STOP_LATERAL_MARGIN_M = 0.5
STOP_MAX_HEADING_RAD = 0.6


MIN_LANE_LENGTH_M = 0.1  # shorter lanes are degenerate (Town07 has three of length zero)


def link_lanes(lanes: list[Lane]) -> dict[int, Lane]:
    """Return lanes keyed by id with ``successors``/``predecessors`` from centerline end/start contact.

    Degenerate lanes shorter than the link tolerance are dropped first: their neighbours link straight
    across them, and a pose must never match a lane that leads nowhere.
    """
    lanes = sorted((l for l in lanes if l.length_m >= MIN_LANE_LENGTH_M), key=lambda l: l.id)
    starts = np.array([l.centerline[0] for l in lanes])
    tree = cKDTree(starts)
    succ: dict[int, list[int]] = {l.id: [] for l in lanes}
    pred: dict[int, list[int]] = {l.id: [] for l in lanes}
    for a in lanes:
        for j in tree.query_ball_point(a.centerline[-1], LINK_TOLERANCE_M):
            b = lanes[j]
            if b.id == a.id:
                continue
            if abs(float(wrap_angle(b.start_heading - a.end_heading))) <= LINK_MAX_HEADING_RAD:
                succ[a.id].append(b.id)
                pred[b.id].append(a.id)
    return {
        l.id: dataclasses.replace(l, successors=tuple(sorted(succ[l.id])), predecessors=tuple(sorted(pred[l.id])))
        for l in lanes
    }


def assign_stop_lines(stop_lines: list[StopLine], lanes: dict[int, Lane]) -> tuple[StopLine, ...]:
    """Attach each stop line to the lane(s) it controls.

    A stop line controls the approach lane whose centerline it lies across (lateral offset within half
    the stop line's width plus a margin, same heading) and whose end it sits at. When it sits mid-lane
    (about 1 in 10 CARLA stop lines lies inside the junction's lanes) it controls every lane it lies
    across there. Stop lines that match no lane keep ``lane_ids=()``.
    """
    centers = np.array([l.centerline.mean(axis=0) for l in lanes.values()])
    radii = np.array([l.length_m for l in lanes.values()])
    ids = list(lanes)
    out = []
    for sl in stop_lines:
        p = np.array([[sl.x, sl.y]])
        near = np.nonzero(np.linalg.norm(centers - p, axis=1) <= radii + sl.width_m)[0]
        at_end: list[tuple[int, float]] = []
        on_lane: list[tuple[int, float]] = []
        for k in near:
            lane = lanes[ids[k]]
            s, d = project_to_polyline(p, lane.centerline)
            # Some stop lines are narrower than the lane (Town06 has one 0.11 m wide): use the wider.
            if abs(d[0]) > max(sl.width_m, lane.mean_width_m) / 2 + STOP_LATERAL_MARGIN_M:
                continue
            h = np.interp(s[0], lane.arclength, np.unwrap(lane.headings))
            if abs(float(wrap_angle(h - sl.heading))) > STOP_MAX_HEADING_RAD:
                continue
            remaining = lane.length_m - s[0]
            if remaining <= STOP_AT_END_M and not lane.is_intersection:
                at_end.append((lane.id, lane.length_m))
            elif 0.0 < s[0] < lane.length_m:
                on_lane.append((lane.id, float(s[0])))
        chosen = sorted(at_end or on_lane)
        out.append(
            dataclasses.replace(sl, lane_ids=tuple(i for i, _ in chosen), lane_s_m=tuple(s for _, s in chosen))
        )
    return tuple(out)
