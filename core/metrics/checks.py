"""Pure per-step checks on plain arrays: collision, drivable surface, road-route, progress, displacement.

Shapes: ``T`` evaluated steps, ``A`` other agents; boxes are ``(..., 5)`` [x, y, length, width, heading]
(``core.geometry``), points ``(..., 2)``, metres and radians. The lane queries take a
``core.maps.lane_index.LaneIndex`` (its KD-tree of centerline samples finds candidate lanes; the test
itself is exact, against each lane's outline polygon, see ``LaneIndex.lane_flags``).

"Within tolerance t of a set of lanes" means: at Euclidean distance <= t from the union of their polygons
(``Lane.polygon``). Defaults, used by ``core.metrics.closed_loop``:

* ``OFFROAD_TOLERANCE_M`` = 0.5, on the four box corners: the box is off-road once a corner is more than
  0.5 m from every lane. CARLA lanes are 3.5 m wide and cars ~2 m, so a centred car has 0.75 m of lane
  on either side: a corner 0.5 m past the outermost lane edge means the car is clearly over the road edge,
  while lane-keeping wobble does not fire. The union of the CARLA lanes is not a clean surface: Town03's
  has 1077 holes, 1036 of them slivers between junction lanes with an inscribed radius <= 0.5 m (5 have
  one > 0.1 m, 1 > 0.25 m, measured by ``bench/metrics.py``); at 0.5 m every point of those slivers
  counts as on the road, as it is. The other 41 holes are city blocks, islands and a few wider
  unpainted junction interiors (inscribed radius 0.5-1.5 m), where a corner that strays deep into them
  is flagged although the asphalt is real. Only corners are tested: a box edge crossing a concave kerb
  corner with all four corners on the road is missed.
* ``ROUTE_TOLERANCE_M`` = 0.5, on the box *centre*: the AV follows the road-route while its centre is
  within 0.5 m of some lane of the road-route (every lane of every road section the route passes, so lane
  changes within the route are free). The test is meant to be lenient (the paper's playback fails it
  1.07 % of the time): it fires on a wrong turn, on leaving the route's road, or once the centre is more
  than 0.5 m into a lane that is not on the route (the oncoming lane: the centre is then 2.25 m left of
  the leftmost route lane's centerline), not while the AV straddles a lane line or cuts a corner.
"""

from __future__ import annotations

import numpy as np

from core.geometry import box_corners, boxes_overlap, project_to_polyline

OFFROAD_TOLERANCE_M = 0.5
ROUTE_TOLERANCE_M = 0.5
MIN_EXPERT_PROGRESS_M = 1.0


def ego_overlaps(ego_boxes: np.ndarray, other_boxes: np.ndarray, other_valid: np.ndarray) -> np.ndarray:
    """``(A, T)`` bool: the AV's box ``(T, 5)`` overlaps agent a's box ``(A, T, 5)`` at step t, the agent
    being valid ``(A, T)`` there (touching counts, see ``boxes_overlap``)."""
    ego_boxes = np.asarray(ego_boxes, dtype=np.float64)
    other_boxes = np.asarray(other_boxes, dtype=np.float64)
    if ego_boxes.ndim != 2 or other_boxes.ndim != 3 or other_boxes.shape[1:] != ego_boxes.shape:
        raise ValueError(f"need ego (T, 5) and others (A, T, 5), got {ego_boxes.shape} and {other_boxes.shape}")
    if other_valid.shape != other_boxes.shape[:2]:
        raise ValueError(f"other_valid must be {other_boxes.shape[:2]}, got {other_valid.shape}")
    # Invalid rows may hold garbage (even negative sizes): neutralise them before the geometry.
    safe = np.where(other_valid[..., None], other_boxes, np.nan)
    return boxes_overlap(ego_boxes[None], safe) & other_valid


def collision_steps(ego_boxes: np.ndarray, other_boxes: np.ndarray, other_valid: np.ndarray) -> np.ndarray:
    """``(T,)`` bool: the AV overlaps some valid other agent at that step."""
    return np.asarray(ego_overlaps(ego_boxes, other_boxes, other_valid).any(axis=0))


def boxes_on_surface(boxes: np.ndarray, index, tolerance_m: float = OFFROAD_TOLERANCE_M) -> np.ndarray:
    """``(...)`` bool for boxes ``(..., 5)``: all four corners lie within ``tolerance_m`` of the union of the
    map's lanes (the drivable surface)."""
    corners = box_corners(boxes)                                   # (..., 4, 2)
    on_road, _ = index.lane_flags(corners, tolerance_m)
    return np.asarray(on_road.all(axis=-1))


def offroad_steps(ego_boxes: np.ndarray, index, tolerance_m: float = OFFROAD_TOLERANCE_M) -> np.ndarray:
    """``(T,)`` bool: the AV's box ``(T, 5)`` leaves the drivable surface."""
    return ~boxes_on_surface(ego_boxes, index, tolerance_m)


def points_on_road_route(points: np.ndarray, road_lanes: frozenset[int] | set[int], index,
                         tolerance_m: float = ROUTE_TOLERANCE_M) -> np.ndarray:
    """``(...)`` bool for points ``(..., 2)``: within ``tolerance_m`` of some lane of the road-route."""
    _, in_route = index.lane_flags(points, tolerance_m, road_lanes)
    return in_route


def route_failure_steps(ego_xy: np.ndarray, road_lanes: frozenset[int] | set[int], index,
                        tolerance_m: float = ROUTE_TOLERANCE_M) -> np.ndarray:
    """``(T,)`` bool: the AV's centre ``(T, 2)`` is off the road-route."""
    return ~points_on_road_route(ego_xy, road_lanes, index, tolerance_m)


def route_progress_m(xy: np.ndarray, route_polyline: np.ndarray) -> float:
    """Arc length gained along the route polyline ``(P, 2)`` between the first and last position of
    ``xy (T, 2)``, each projected orthogonally onto its nearest polyline point (negative: went backwards)."""
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2:
        raise ValueError(f"positions must be (T>=2, 2), got {xy.shape}")
    s, _ = project_to_polyline(xy[[0, -1]], np.asarray(route_polyline, dtype=np.float64))
    return float(s[1] - s[0])


def progress_ratio(policy_progress_m: float, expert_progress_m: float,
                   min_expert_progress_m: float = MIN_EXPERT_PROGRESS_M) -> float:
    """policy / expert progress; NaN when the expert moved less than ``min_expert_progress_m`` along the
    route (a stopped expert, e.g. at a red light, leaves the ratio undefined rather than huge)."""
    if not expert_progress_m >= min_expert_progress_m:
        return float("nan")
    return float(policy_progress_m / expert_progress_m)


def displacement_errors(xy: np.ndarray, ref_xy: np.ndarray) -> tuple[float, float]:
    """(ADE, FDE) in metres: mean and final Euclidean distance between ``xy`` and ``ref_xy`` ``(T, 2)``."""
    xy, ref_xy = np.asarray(xy, dtype=np.float64), np.asarray(ref_xy, dtype=np.float64)
    if xy.shape != ref_xy.shape or xy.ndim != 2 or xy.shape[1] != 2 or len(xy) == 0:
        raise ValueError(f"need two (T>=1, 2) trajectories, got {xy.shape} and {ref_xy.shape}")
    d = np.linalg.norm(xy - ref_xy, axis=1)
    return float(d.mean()), float(d[-1])
