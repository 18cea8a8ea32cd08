"""Map containers. Frozen dataclasses of numpy arrays; our right-handed frame, metres, radians."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from core.geometry import polyline_arclength, polyline_headings

LIGHT_STATES = ("red", "yellow", "green", "off")
STOP_KINDS = ("traffic_light", "stop_sign", "yield_sign")
END_CHORD_M = 3.0


@dataclass(frozen=True)
class Lane:
    """One lane (a Lanelet2 lanelet) with geometry in the true traffic direction.

    centerline: (P, 2) m, ordered in the direction of travel.
    left_bound / right_bound: (L, 2) / (R, 2) m, ordered in the direction of travel; "left" is left of a
        driver on this lane.
    successors / predecessors: lane ids this lane continues into / comes from (traffic direction).
    """

    id: int
    centerline: np.ndarray
    left_bound: np.ndarray
    right_bound: np.ndarray
    is_intersection: bool
    speed_limit_mps: float
    successors: tuple[int, ...] = ()
    predecessors: tuple[int, ...] = ()

    @functools.cached_property
    def arclength(self) -> np.ndarray:
        return polyline_arclength(self.centerline)

    @property
    def length_m(self) -> float:
        return float(self.arclength[-1])

    @functools.cached_property
    def headings(self) -> np.ndarray:
        return polyline_headings(self.centerline)

    @property
    def start_heading(self) -> float:
        """Direction of the chord over the first few metres (robust to a kinked first segment)."""
        return self._chord_heading(0.0, min(END_CHORD_M, self.length_m))

    @property
    def end_heading(self) -> float:
        """Direction of the chord over the last few metres: some CARLA centerlines end with a short
        sideways jump (Town03 lane 36221) that the last segment alone would misread as a sharp turn."""
        return self._chord_heading(max(0.0, self.length_m - END_CHORD_M), self.length_m)

    def _chord_heading(self, s0: float, s1: float) -> float:
        from core.geometry import interpolate_polyline

        (a, b), h = interpolate_polyline(self.centerline, np.array([s0, s1]))
        d = b - a
        return float(np.arctan2(d[1], d[0])) if np.hypot(*d) > 1e-6 else float(h[0])

    @property
    def polygon(self) -> np.ndarray:
        """Closed outline (V, 2): left bound forward, right bound backward."""
        return np.concatenate([self.left_bound, self.right_bound[::-1]], axis=0)

    @functools.cached_property
    def mean_width_m(self) -> float:
        from core.geometry import project_to_polyline

        _, dl = project_to_polyline(self.left_bound, self.centerline)
        _, dr = project_to_polyline(self.right_bound, self.centerline)
        return float(np.median(np.abs(dl)) + np.median(np.abs(dr)))


@dataclass(frozen=True)
class StopLine:
    """A place where traffic must stop or yield. ``heading`` is the direction of the traffic it controls.

    kind: one of STOP_KINDS. ``id`` is the map's actor id (traffic lights use it in controllers).
    lane_ids: the lanes it controls (usually the one approach lane whose end it sits at).
    lane_s_m: for each of ``lane_ids``, the arc length along that lane where traffic must stop.
    """

    id: int
    kind: str
    x: float
    y: float
    heading: float
    length_m: float
    width_m: float
    lane_ids: tuple[int, ...] = ()
    lane_s_m: tuple[float, ...] = ()


@dataclass(frozen=True)
class LightPhase:
    duration_s: float
    states: dict[int, str]  # light (stop line) id -> one of LIGHT_STATES


@dataclass(frozen=True)
class TrafficLightController:
    """A cyclic sequence of phases for a group of lights (one intersection)."""

    phases: tuple[LightPhase, ...]

    @functools.cached_property
    def cycle_s(self) -> float:
        return float(sum(p.duration_s for p in self.phases))

    @property
    def light_ids(self) -> tuple[int, ...]:
        return tuple(sorted({i for p in self.phases for i in p.states}))

    def phase_at(self, t_s: float, offset_s: float = 0.0) -> LightPhase:
        t = (t_s + offset_s) % self.cycle_s
        for p in self.phases:
            if t < p.duration_s:
                return p
            t -= p.duration_s
        return self.phases[-1]


@dataclass(frozen=True)
class RoadMap:
    """A lane-level HD map in our right-handed frame.

    lanes: id -> Lane, in a deterministic order (sorted ids).
    stop_lines: stop lines, traffic lights included (their ids index the controllers' states).
    light_controllers: one per signalised intersection.
    """

    map_id: str
    lanes: dict[int, Lane]
    stop_lines: tuple[StopLine, ...] = ()
    light_controllers: tuple[TrafficLightController, ...] = ()
    source: str = ""
    meta: dict = field(default_factory=dict)

    @functools.cached_property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) over all lane bounds."""
        pts = np.concatenate([np.concatenate([l.left_bound, l.right_bound]) for l in self.lanes.values()])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    @property
    def total_length_m(self) -> float:
        return float(sum(l.length_m for l in self.lanes.values()))

    @functools.cached_property
    def lights(self) -> dict[int, StopLine]:
        return {s.id: s for s in self.stop_lines if s.kind == "traffic_light"}

    def validate(self) -> None:
        """Raise ValueError on inconsistent ids, shapes or non-finite coordinates."""
        for lid, lane in self.lanes.items():
            if lid != lane.id:
                raise ValueError(f"lane key {lid} != lane.id {lane.id}")
            for name in ("centerline", "left_bound", "right_bound"):
                arr = getattr(lane, name)
                if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) < 2 or not np.all(np.isfinite(arr)):
                    raise ValueError(f"lane {lid}: bad {name} {arr.shape}")
            for other in (*lane.successors, *lane.predecessors):
                if other not in self.lanes:
                    raise ValueError(f"lane {lid} links unknown lane {other}")
            if not np.isfinite(lane.speed_limit_mps) or lane.speed_limit_mps <= 0:
                raise ValueError(f"lane {lid}: bad speed limit {lane.speed_limit_mps}")
        for s in self.stop_lines:
            if s.kind not in STOP_KINDS:
                raise ValueError(f"stop line {s.id}: unknown kind {s.kind}")
            for lid in s.lane_ids:
                if lid not in self.lanes:
                    raise ValueError(f"stop line {s.id} controls unknown lane {lid}")
        for c in self.light_controllers:
            for p in c.phases:
                for lid, st in p.states.items():
                    if st not in LIGHT_STATES:
                        raise ValueError(f"light {lid}: unknown state {st}")
