"""HTTP schemas (pydantic v2). Every limit is a schema bound, so it appears in the OpenAPI document.

Coordinates: our right-handed map frame (x east, y north as the map's local metres, after flipping CARLA's
left-handed y), metres; headings in radians counter-clockwise from +x; speeds in m/s along the heading.
Time: states are 1/15 s apart (the policy's 15 Hz). Histories are oldest first, the current state last;
futures start one step after the current state. All numbers must be finite (NaN/Infinity: 422).

The limits come from ``service.core.config.Settings`` (environment variables), read once at import.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from core.scene import DT_S
from service.core.config import get_settings

_S = get_settings()
COORD_BOUND_M = 1.0e5            # a map frame is a city, not a planet
SPEED_BOUND_MPS = 100.0
SIZE_BOUND_M = 30.0

Coord = Annotated[float, Field(ge=-COORD_BOUND_M, le=COORD_BOUND_M, allow_inf_nan=False)]
Angle = Annotated[float, Field(ge=-100.0, le=100.0, allow_inf_nan=False)]      # radians, any winding
Speed = Annotated[float, Field(ge=-SPEED_BOUND_MPS, le=SPEED_BOUND_MPS, allow_inf_nan=False)]
Size = Annotated[float, Field(gt=0.0, le=SIZE_BOUND_M, allow_inf_nan=False)]
MapId = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-]+$")]
LightState = Literal["unknown", "off", "red", "yellow", "green"]
AgentType = Literal["vehicle", "cyclist", "pedestrian"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _check_lengths(obj: Any, names: tuple[str, ...]) -> None:
    lengths = {n: len(getattr(obj, n)) for n in names if getattr(obj, n) is not None}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"arrays must have equal lengths, got {lengths}")


class Track(_Strict):
    """Columnar states 1/15 s apart. ``valid`` (optional, default all True) marks observed steps; values at
    unobserved steps are ignored but must still be finite numbers."""

    x: list[Coord] = Field(min_length=1, max_length=_S.max_history_steps, description="m, map frame")
    y: list[Coord] = Field(min_length=1, max_length=_S.max_history_steps, description="m, map frame")
    heading: list[Angle] = Field(min_length=1, max_length=_S.max_history_steps, description="rad, CCW from +x")
    speed_mps: list[Speed] = Field(min_length=1, max_length=_S.max_history_steps, description="m/s along heading")
    valid: list[bool] | None = Field(None, min_length=1, max_length=_S.max_history_steps)

    @model_validator(mode="after")
    def _lengths(self) -> Track:
        _check_lengths(self, ("x", "y", "heading", "speed_mps", "valid"))
        return self


class History(Track):
    """Oldest first, the current state last; the current state must be valid."""

    @model_validator(mode="after")
    def _current_valid(self) -> History:
        if self.valid is not None and not self.valid[-1]:
            raise ValueError("the last (current) state of a history must be valid")
        return self


class Future(Track):
    """An agent's known or predicted states from one step after the current one on (1/15 s apart). Past
    its end the service extrapolates at constant velocity from its last valid state."""

    x: list[Coord] = Field(min_length=1, max_length=_S.max_future_steps)
    y: list[Coord] = Field(min_length=1, max_length=_S.max_future_steps)
    heading: list[Angle] = Field(min_length=1, max_length=_S.max_future_steps)
    speed_mps: list[Speed] = Field(min_length=1, max_length=_S.max_future_steps)
    valid: list[bool] | None = Field(None, min_length=1, max_length=_S.max_future_steps)


class Ego(_Strict):
    length_m: Size = 4.5
    width_m: Size = 2.0
    history: History


class Agent(_Strict):
    id: int = Field(ge=0, le=2**53, description="the client's id; reported back for collisions")
    type: AgentType = "vehicle"
    length_m: Size
    width_m: Size
    history: History
    future: Future | None = Field(None, description="known/predicted future; default: constant velocity")


class Goal(_Strict):
    """Either a point (x, y) or a lane id of the map."""

    x: Coord | None = None
    y: Coord | None = None
    lane_id: int | None = Field(None, ge=0)

    @model_validator(mode="after")
    def _one(self) -> Goal:
        point = self.x is not None or self.y is not None
        if point and (self.x is None or self.y is None):
            raise ValueError("a goal point needs both x and y")
        if point == (self.lane_id is not None):
            raise ValueError("give exactly one of a goal point (x, y) or a goal lane_id")
        return self


class PlanOptions(_Strict):
    num_samples: int = Field(32, ge=1, le=_S.max_samples, description="trajectories sampled from the policy")
    horizon_s: float = Field(6.0, gt=0.0, le=_S.max_horizon_s, allow_inf_nan=False,
                             description="seconds; rounded to whole 1/15 s steps")
    seed: int = Field(0, ge=0, le=2**63 - 1, description="sampling noise seed: same seed, same candidates")
    route_index: int = Field(0, ge=0, lt=_S.max_alternatives, description="which route (0: the best)")
    alternatives: int = Field(1, ge=1, le=_S.max_alternatives,
                              description="routes to look for, the best included (1: the best only; each "
                                          "alternative costs a penalty search of the lane graph, ~10-50 ms)")
    return_candidates: Literal["all", "valid", "selected"] | Annotated[int, Field(ge=1, le=_S.max_samples + 1)] = (
        Field("all", description="'all', 'valid', 'selected' or the top-k by rank"))

    @model_validator(mode="after")
    def _route_index(self) -> PlanOptions:
        if self.route_index >= self.alternatives:
            raise ValueError(f"route_index {self.route_index} needs alternatives > {self.route_index}")
        return self

    @property
    def horizon_steps(self) -> int:
        return max(1, round(self.horizon_s / DT_S))


class PlanRequest(_Strict):
    map_id: MapId
    ego: Ego
    agents: list[Agent] = Field(default_factory=list, max_length=_S.max_agents)
    traffic_lights: dict[int, LightState] = Field(default_factory=dict, max_length=1024,
                                                  description="stop-line id of the map -> state")
    goal: Goal
    options: PlanOptions = Field(default_factory=PlanOptions)
    meta: dict[str, str | int | float | bool | None] | None = Field(
        None, max_length=32, description="client metadata, echoed back in the response")

    @model_validator(mode="after")
    def _unique_ids(self) -> PlanRequest:
        ids = [a.id for a in self.agents]
        if len(set(ids)) != len(ids):
            raise ValueError("agent ids must be unique")
        return self


class Pose(_Strict):
    x: Coord
    y: Coord
    heading: Angle


class RouteRequest(_Strict):
    map_id: MapId
    start: Pose
    goal: Goal
    alternatives: int = Field(3, ge=1, le=_S.max_alternatives)


# ---------------------------------------------------------------------------------------------- responses
class RouteOut(BaseModel):
    lane_ids: list[int]
    road_lane_ids: list[int]
    polyline: list[tuple[float, float]]
    length_m: float
    eta_s: float
    cost: float
    cost_model: str
    num_lane_changes: int
    maneuvers: list[str]


class CheckOut(BaseModel):
    ok: bool
    first_failure_s: float | None = Field(None, description="time after the current state of the first failure")


class CollisionCheckOut(CheckOut):
    """``ok`` / ``first_failure_s`` / ``agent_id``: collisions the AV causes (it runs into an agent ahead or
    beside it, or into a stopped one; nuPlan's at-fault rule), the ones that invalidate a candidate.
    ``any_*``: the first overlap of any kind, e.g. a follower running into the AV's rear (reported only)."""

    agent_id: int | None = Field(None, description="the agent the AV hits first (its fault)")
    any_first_failure_s: float | None = Field(None, description="first overlap with any agent, fault or not")
    any_agent_id: int | None = Field(None, description="the agent overlapped first, fault or not")


class KinematicsCheckOut(CheckOut):
    reason: str | None = None
    max_accel_mps2: float
    max_decel_mps2: float
    max_lateral_accel_mps2: float
    max_curvature_1pm: float


class ChecksOut(BaseModel):
    collision: CollisionCheckOut
    offroad: CheckOut
    route: CheckOut
    kinematics: KinematicsCheckOut
    progress_m: float = Field(description="arc length gained along the route polyline")
    accel_rms_mps2: float
    jerk_rms_mps3: float


class TrajectoryOut(BaseModel):
    t_s: list[float]
    x: list[float]
    y: list[float]
    heading: list[float]
    speed_mps: list[float]


class CandidateOut(BaseModel):
    rank: int
    sample_index: int | None = Field(description="index of the policy sample (None: the fallback)")
    fallback: bool
    trajectory: TrajectoryOut
    log_prob: float | None = Field(description="sum over steps of log pi(a_t | s_t); None for the fallback")
    checks: ChecksOut
    valid: bool
    score: float


class ModelOut(BaseModel):
    name: str
    version: str
    sha256: str


class PlanResponse(BaseModel):
    model: ModelOut
    map_id: str
    route: RouteOut
    alternatives: list[RouteOut]
    candidates: list[CandidateOut]
    selected_index: int | None = Field(description="index into candidates of the plan to drive")
    fallback: bool = Field(description="no sampled candidate was valid: the selected plan is the fallback stop")
    num_samples: int
    num_valid: int
    timing_ms: dict[str, float]
    meta: dict[str, Any] | None = None


class ErrorBody(BaseModel):
    code: str
    message: str
    details: list[dict[str, Any]] | None = None


class ErrorResponse(BaseModel):
    error: ErrorBody
