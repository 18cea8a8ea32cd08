"""HTTP schemas (pydantic v2). Every limit is a schema bound, so it appears in the OpenAPI document.

Coordinates: our right-handed map frame (x east, y north as the map's local metres, after flipping CARLA's
left-handed y), metres; headings in radians counter-clockwise from +x; speeds in m/s along the heading.
Time: states are 1/15 s apart (the policy's 15 Hz). Histories are oldest first, the current state last;
futures start one step after the current state. All numbers must be finite (NaN/Infinity: 422).

The limits come from ``service.core.config.Settings`` (environment variables), read once at import.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, Strict, field_validator, model_validator
from pydantic_core import PydanticCustomError

from core.scene import DT_S
from service.core.config import MODEL_ID_PATTERN, get_settings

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
PlannerName = Literal["learned", "rule", "hybrid"]
CandidateSource = Literal["learned", "rule", "fallback"]
# The default planner: the one that measured best driven through the service in closed loop
# (reports/served_drive.md: the rule planner's success, AV-at-fault collisions and stalls beat hybrid and learned).
DEFAULT_PLANNER: PlannerName = "rule"
AgentType = Literal["vehicle", "cyclist", "pedestrian"]
STOP_LINE_KEY_PATTERN = r"^(0|[1-9][0-9]{0,14})$"           # JSON object keys are strings: decimal ids
_STOP_LINE_KEY = re.compile(STOP_LINE_KEY_PATTERN)


def _json_integer(v: Any) -> Any:
    """JSON Schema's integer: 3 and 3.0 (a number with no fraction), never true or "3"."""
    if isinstance(v, bool | str | bytes):
        raise PydanticCustomError("int_type", "Input should be a valid integer")
    return v


# lax, so 3.0 is 3, as JSON Schema counts it (ids and counts never exceed 2**53, where floats are exact)
JsonInt = Annotated[int, Strict(False), BeforeValidator(_json_integer)]
StopLineId = Annotated[int, Strict(False), Field(ge=0, lt=10**15)]       # a JSON key: parsed from its string


# Rules between fields that JSON Schema cannot state; their error types are named (not "value_error") so
# the contract test can tell them from a disagreement between the schema and the validation.
CROSS_FIELD_ERRORS = ("equal_lengths", "route_index_out_of_range", "unique_agent_ids")


class _Strict(BaseModel):
    # strict: true is not a number and "1" is not an int (JSON Schema's types, exactly)
    model_config = ConfigDict(extra="forbid", strict=True)


def _check_lengths(obj: Any, names: tuple[str, ...]) -> None:
    lengths = {n: len(getattr(obj, n)) for n in names if getattr(obj, n) is not None}
    if len(set(lengths.values())) > 1:
        raise PydanticCustomError("equal_lengths", "arrays must have equal lengths, got {lengths}",
                                  {"lengths": str(lengths)})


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
    """Oldest first, the current state last; the current state must be valid (a request whose current
    state is marked invalid is answered 422 ``invalid_request``: JSON Schema cannot say "the last item")."""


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
    id: JsonInt = Field(ge=0, le=2**53, description="the client's id; reported back for collisions")
    type: AgentType = "vehicle"
    length_m: Size
    width_m: Size
    history: History
    future: Future | None = Field(None, description="known/predicted future; default: constant velocity")


class GoalPoint(_Strict):
    """A goal point: it means the lane that contains it (where lanes overlap: the nearest centreline, or
    the one whose direction is nearest ``heading`` when given); only a point in no lane is matched to the
    nearest lane within 5 m. A goal behind the AV on its own lane is a route around the block."""

    x: Coord = Field(description="m, map frame")
    y: Coord = Field(description="m, map frame")
    heading: Angle | None = Field(None, description="rad, CCW from +x: the direction to arrive in; chooses "
                                                    "between lanes that overlap at the point (within 45 deg)")


class GoalLane(_Strict):
    """A goal lane of the map: the route ends at its start."""

    lane_id: JsonInt = Field(ge=0, le=2**53, description="a lane id of the map (GET /maps/{map_id})")


class GoalRoute(_Strict):
    """A route to follow, as lanes in driving order (your own mission planner's, or ``lane_ids`` of an
    earlier answer's route): the service plans along their road sections (every lane of every road section
    they pass; lane changes within those are allowed, other roads are not) to the end of the last lane. The
    AV must be on one of those sections; the route is never re-chosen, so it is what the plan is judged by."""

    route_lane_ids: list[Annotated[int, Field(ge=0, le=2**53), Strict(False), BeforeValidator(_json_integer)]] = Field(
        min_length=1, max_length=512, description="lane ids of the map (GET /maps/{map_id}), driving order")


def _exactly_one(schema: dict[str, Any]) -> None:
    # the goal forms forbid each other's fields, so exactly one of them matches: say so (oneOf)
    schema["oneOf"] = schema.pop("anyOf")


Goal = Annotated[GoalPoint | GoalLane | GoalRoute,
                 Field(description="exactly one of: a point (x, y[, heading]), a lane_id, or route_lane_ids",
                       json_schema_extra=_exactly_one)]


class PlanOptions(_Strict):
    model: str | None = Field(None, pattern=MODEL_ID_PATTERN,
                              description="which served model plans (GET /models); default: the service's default")
    num_samples: JsonInt = Field(32, ge=1, le=_S.max_samples, description="trajectories sampled from the policy")
    horizon_s: float = Field(6.0, gt=0.0, le=_S.max_horizon_s, allow_inf_nan=False,
                             description="seconds; rounded to whole 1/15 s steps")
    seed: JsonInt = Field(0, ge=0, le=2**53, description="sampling noise seed: same seed, same candidates")
    route_index: JsonInt = Field(0, ge=0, lt=_S.max_alternatives, description="which route (0: the best)")
    alternatives: JsonInt = Field(1, ge=1, le=_S.max_alternatives,
                              description="routes to look for, the best included (1: the best only; each "
                                          "alternative costs a penalty search of the lane graph, ~10-50 ms)")
    planner: PlannerName = Field(
        DEFAULT_PLANNER, description="learned: the policy's samples; rule: the PDM-Closed-style rule planner's "
                                     "proposals (core.planning.rule); hybrid: both, verified and ranked together. "
                                     "Default: the one that drove best through the service (reports/served_drive.md)")
    agent_forecast: Literal["constant_velocity", "turn_rate"] = Field(
        "constant_velocity", description="how agents without a given future (and past its end) are extrapolated "
                                         "for the policy and the verification: heading and speed held, or the "
                                         "yaw rate of their last step held as it decays (tau 3 s; "
                                         "core.planning.forecast)")
    deadline_ms: Annotated[int, Field(ge=1, le=60_000), Strict(False), BeforeValidator(_json_integer)] | None = Field(
        None, description="ms from the moment the service admits the request: a plan not answered by then is dropped "
                    "(still queued: never computed) and answered 504 deadline_exceeded instead of late; "
                    "default: no deadline")
    return_candidates: Literal["all", "valid", "selected"] | Annotated[
        int, Field(ge=1, le=_S.max_samples + 1), Strict(False), BeforeValidator(_json_integer)] = (
        Field("all", description="'all', 'valid', 'selected' or the top-k by rank"))

    @model_validator(mode="after")
    def _route_index(self) -> PlanOptions:
        if self.route_index >= self.alternatives:
            raise PydanticCustomError("route_index_out_of_range", "route_index {i} needs alternatives > {i}",
                                      {"i": self.route_index})
        return self

    @property
    def horizon_steps(self) -> int:
        return max(1, round(self.horizon_s / DT_S))


# A real place on carla_Town03 (README: planner route ... --start=-76.3,-169.5,1.86 --goal 86.1,164.8): the
# OpenAPI examples, which /docs shows and the contract test's fuzzer sends first.
EXAMPLE_START: dict[str, Any] = {"x": -76.3, "y": -169.5, "heading": 1.86}
EXAMPLE_GOAL: dict[str, Any] = {"x": 86.1, "y": 164.8}
PLAN_EXAMPLE: dict[str, Any] = {"map_id": "carla_Town03",
                "ego": {"length_m": 4.5, "width_m": 2.0,
                        "history": {"x": [EXAMPLE_START["x"]], "y": [EXAMPLE_START["y"]],
                                    "heading": [EXAMPLE_START["heading"]], "speed_mps": [5.0]}},
                "goal": EXAMPLE_GOAL, "options": {"num_samples": 4, "horizon_s": 2.0}}
ROUTE_EXAMPLE: dict[str, Any] = {"map_id": "carla_Town03", "start": EXAMPLE_START, "goal": EXAMPLE_GOAL,
                                 "alternatives": 3}


class PlanRequest(_Strict):
    model_config = ConfigDict(json_schema_extra={"examples": [PLAN_EXAMPLE]})

    map_id: MapId
    ego: Ego
    agents: list[Agent] = Field(default_factory=list, max_length=_S.max_agents)
    traffic_lights: dict[StopLineId, LightState] = Field(
        default_factory=dict, max_length=1024, description="stop-line id of the map -> state",
        json_schema_extra={"propertyNames": {"pattern": STOP_LINE_KEY_PATTERN}})
    goal: Goal
    options: PlanOptions = Field(default_factory=PlanOptions)
    meta: dict[str, str | int | float | bool | None] | None = Field(
        None, max_length=32, description="client metadata, echoed back in the response")

    @field_validator("traffic_lights", mode="before")
    @classmethod
    def _decimal_keys(cls, v: Any) -> Any:
        # the schema's propertyNames: "01", " 1" or "1_0" would parse as ints, but are not ids as written
        if isinstance(v, dict):
            bad = [k for k in v if isinstance(k, str) and not _STOP_LINE_KEY.fullmatch(k)]
            if bad:
                raise ValueError(f"stop-line ids must be decimal integers without sign or leading zeros, "
                                 f"got {bad[:3]!r}")
        return v

    @model_validator(mode="after")
    def _unique_ids(self) -> PlanRequest:
        ids = [a.id for a in self.agents]
        if len(set(ids)) != len(ids):
            raise PydanticCustomError("unique_agent_ids", "agent ids must be unique")
        return self


class Pose(_Strict):
    x: Coord
    y: Coord
    heading: Angle


class RouteRequest(_Strict):
    model_config = ConfigDict(json_schema_extra={"examples": [ROUTE_EXAMPLE]})

    map_id: MapId
    start: Pose
    goal: Goal
    alternatives: JsonInt = Field(3, ge=1, le=_S.max_alternatives)


# ---------------------------------------------------------------------------------------------- responses
class GoalMatchOut(BaseModel):
    lane_id: int = Field(description="the lane the goal was matched to (the route's last lane)")
    s_m: float = Field(description="the goal's arc position along that lane's centreline, m from its start")
    match: Literal["contains", "nearest", "lane_id"] = Field(
        description="contains: the point lies in the lane; nearest: it lies in no lane and this one is the "
                    "nearest within 5 m; lane_id: the goal was given as a lane")
    distance_m: float = Field(description="from the point to the lane's outline (0 when inside)")


class RouteOut(BaseModel):
    goal: GoalMatchOut | None = Field(None, description="how the goal was matched")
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
    sample_index: int | None = Field(description="index of the candidate within its source: the policy "
                                                  "sample or the rule proposal (None: the fallback)")
    source: CandidateSource = Field(description="where the candidate came from: the policy (learned), the rule "
                                                "planner (rule) or the fallback stop")
    fallback: bool
    trajectory: TrajectoryOut
    log_prob: float | None = Field(description="sum over steps of log pi(a_t | s_t); None for the rule "
                                               "proposals and the fallback")
    checks: ChecksOut
    valid: bool
    score: float


class ModelOut(BaseModel):
    id: str = Field(description="the name the service serves it under (options.model, GET /models)")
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
    fallback: bool = Field(description="no candidate was valid: the selected plan is the fallback stop")
    planner: PlannerName = Field(description="the planner that answered (options.planner)")
    num_samples: int = Field(description="policy samples drawn (0 for the rule planner)")
    num_proposals: int = Field(description="rule proposals (0 for the learned planner)")
    num_valid: int = Field(description="valid candidates among the samples and proposals")
    timing_ms: dict[str, float]
    meta: dict[str, Any] | None = None


class ServedModelOut(ModelOut):
    default: bool = Field(description="the model a /plan without options.model gets")
    manifest: dict[str, Any] = Field(description="its manifest.json (I/O spec, limits, training, evaluation)")


class ModelsOut(BaseModel):
    default: str
    models: list[ServedModelOut] = Field(description="in serving order (by name)")


class ErrorBody(BaseModel):
    code: str
    message: str
    details: list[dict[str, Any]] | None = None


class ErrorResponse(BaseModel):
    error: ErrorBody
