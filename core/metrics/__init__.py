"""The paper's closed-loop metrics: pure per-step checks on arrays (``checks``), one registry by name
(``registry``), per-segment evaluation and pooling with 95 % intervals (``closed_loop``)."""

from core.metrics.checks import (
    MIN_EXPERT_PROGRESS_M,
    OFFROAD_TOLERANCE_M,
    ROUTE_TOLERANCE_M,
    boxes_on_surface,
    collision_steps,
    displacement_errors,
    ego_overlaps,
    offroad_steps,
    points_on_road_route,
    progress_ratio,
    route_failure_steps,
    route_progress_m,
)
from core.metrics.closed_loop import SegmentChecks, aggregate, evaluate_checks, evaluate_segment, segment_checks
from core.metrics.registry import METRICS, DuplicateMetricError, Metric, UnknownMetricError, get_metric, register

__all__ = [
    "METRICS",
    "MIN_EXPERT_PROGRESS_M",
    "OFFROAD_TOLERANCE_M",
    "ROUTE_TOLERANCE_M",
    "DuplicateMetricError",
    "Metric",
    "SegmentChecks",
    "UnknownMetricError",
    "aggregate",
    "boxes_on_surface",
    "collision_steps",
    "displacement_errors",
    "ego_overlaps",
    "evaluate_checks",
    "evaluate_segment",
    "get_metric",
    "offroad_steps",
    "points_on_road_route",
    "progress_ratio",
    "register",
    "route_failure_steps",
    "route_progress_m",
    "segment_checks",
]
