"""Lane waypoint graph and the bidirectional ALT router."""

from core.routing.lane_graph import COST_MODELS, EdgeKind, GraphConfig, LaneGraph
from core.routing.router import AlternativeBounds, Route, Router, shared_fraction

__all__ = ["COST_MODELS", "AlternativeBounds", "EdgeKind", "GraphConfig", "LaneGraph", "Route", "Router",
           "shared_fraction"]
