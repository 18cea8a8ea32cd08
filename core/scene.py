"""Scene containers shared by the simulator, the dataset, the metrics, the model packing and the service.

Time base: ``DT_S`` = 1/15 s (the paper's 15 Hz). A segment is 10 s: ``NUM_HISTORY`` = 15 past steps, the
current step, ``NUM_FUTURE`` = 135 future steps; ``CURRENT_STEP`` = 15 indexes the current step.
All coordinates are our right-handed map frame (m, rad).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

DT_S = 1.0 / 15.0
NUM_HISTORY = 15
NUM_FUTURE = 135
CURRENT_STEP = NUM_HISTORY
SEGMENT_STEPS = NUM_HISTORY + 1 + NUM_FUTURE          # 151

# Traffic-light states as stored (int8).
LIGHT_UNKNOWN, LIGHT_RED, LIGHT_YELLOW, LIGHT_GREEN = 0, 1, 2, 3
LIGHT_CODES = {"unknown": LIGHT_UNKNOWN, "off": LIGHT_UNKNOWN, "red": LIGHT_RED, "yellow": LIGHT_YELLOW,
               "green": LIGHT_GREEN}

# Agent types (int8).
AGENT_VEHICLE, AGENT_CYCLIST, AGENT_PEDESTRIAN = 0, 1, 2


@dataclass(frozen=True)
class AgentTrajectories:
    """Per-agent, per-step states; every field is ``(num_agents, num_steps)``.

    x, y: centre of the box [m]; heading [rad]; speed [m/s] (signed along heading); length, width [m];
    valid: the agent exists and is observed at that step (other fields are meaningless where False).
    """

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    length: np.ndarray
    width: np.ndarray
    valid: np.ndarray

    @property
    def num_agents(self) -> int:
        return int(self.x.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.x.shape[1])

    @property
    def xy(self) -> np.ndarray:
        """(A, T, 2)"""
        return np.stack([self.x, self.y], axis=-1)

    def boxes(self) -> np.ndarray:
        """(A, T, 5) [x, y, length, width, heading], the layout ``core.geometry`` takes."""
        return np.stack([self.x, self.y, self.length, self.width, self.heading], axis=-1)

    def steps(self, start: int, stop: int) -> AgentTrajectories:
        return AgentTrajectories(**{f.name: getattr(self, f.name)[:, start:stop] for f in fields(self)})

    def as_float32(self) -> AgentTrajectories:
        """Storage precision: float32 states (mm at 10 km), bool validity."""
        return AgentTrajectories(**{f.name: getattr(self, f.name) if f.name == "valid"
                                    else getattr(self, f.name).astype(np.float32) for f in fields(self)})

    def rows(self, index) -> AgentTrajectories:
        return AgentTrajectories(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    def validate(self) -> None:
        shape = self.x.shape
        if len(shape) != 2:
            raise ValueError(f"trajectories must be (agents, steps), got {shape}")
        for f in fields(self):
            arr = getattr(self, f.name)
            if arr.shape != shape:
                raise ValueError(f"{f.name} has shape {arr.shape}, expected {shape}")
            if f.name == "valid":
                if arr.dtype != np.bool_:
                    raise ValueError("valid must be bool")
            elif not np.all(np.isfinite(arr[self.valid])):
                raise ValueError(f"{f.name} has non-finite values at valid steps")


@dataclass(frozen=True)
class RouteRef:
    """A route as a scene carries it: the lane sequence (for the road-route) and its polyline (for
    features and progress). lane_ids: (K,) int64; polyline: (P, 2) float32 [m]."""

    lane_ids: np.ndarray
    polyline: np.ndarray

    def validate(self) -> None:
        if self.lane_ids.ndim != 1 or len(self.lane_ids) == 0:
            raise ValueError("a route needs at least one lane")
        if self.polyline.ndim != 2 or self.polyline.shape[1] != 2 or len(self.polyline) < 2:
            raise ValueError(f"route polyline must be (P>=2, 2), got {self.polyline.shape}")
        if not np.all(np.isfinite(self.polyline)):
            raise ValueError("route polyline has non-finite values")


@dataclass(frozen=True)
class Segment:
    """A 10 s scene snapshot: every agent's trajectory, the lights, the AV's routes.

    agents: (A, SEGMENT_STEPS); agent_ids: (A,) int64, stable within a run; agent_type: (A,) int8;
    fully_observed: (A,) bool, valid at every step of the segment; ego_index: the AV's row.
    light_ids: (L,) int64 (map stop-line ids); light_states: (L, SEGMENT_STEPS) int8 LIGHT_* codes.
    logged_route: the route the AV (expert) was told to follow; alternative_routes: every route the router
    gives from the segment's current step to the same goal, the logged one excluded.
    """

    segment_id: str
    map_id: str
    run_id: str
    seed: int
    start_step: int
    agents: AgentTrajectories
    agent_ids: np.ndarray
    agent_type: np.ndarray
    fully_observed: np.ndarray
    ego_index: int
    light_ids: np.ndarray
    light_states: np.ndarray
    logged_route: RouteRef
    alternative_routes: tuple[RouteRef, ...] = ()
    meta: dict = field(default_factory=dict)

    @property
    def ego(self) -> AgentTrajectories:
        return self.agents.rows(slice(self.ego_index, self.ego_index + 1))

    def validate(self) -> None:
        self.agents.validate()
        a, t = self.agents.x.shape
        if t != SEGMENT_STEPS:
            raise ValueError(f"a segment has {SEGMENT_STEPS} steps, got {t}")
        for name, arr in (("agent_ids", self.agent_ids), ("agent_type", self.agent_type),
                          ("fully_observed", self.fully_observed)):
            if arr.shape != (a,):
                raise ValueError(f"{name} must be ({a},), got {arr.shape}")
        if not 0 <= self.ego_index < a:
            raise ValueError(f"ego_index {self.ego_index} out of range for {a} agents")
        if not self.agents.valid[self.ego_index].all():
            raise ValueError("the AV must be valid at every step")
        if self.light_states.shape != (len(self.light_ids), t):
            raise ValueError(f"light_states must be ({len(self.light_ids)}, {t}), got {self.light_states.shape}")
        if np.any(self.fully_observed & ~self.agents.valid.all(axis=1)):
            raise ValueError("fully_observed agents must be valid at every step")
        self.logged_route.validate()
        for r in self.alternative_routes:
            r.validate()
