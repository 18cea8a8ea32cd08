"""One registry of segment metrics, by name (waymax style): unknown or duplicate names raise.

A metric is a pure function of a ``SegmentChecks`` (``core.metrics.closed_loop``: plain per-step arrays
computed once per segment) returning one value per segment. Its ``kind`` says how ``aggregate`` pools it:

* ``rate``: a failure/success flag per segment (bool); pooled as a percentage with the normal-approximation
  (Wald) 95 % interval ``1.96 * sqrt(p (1 - p) / n)``.
* ``ratio``: a per-segment ratio (1.0 = the expert's value), NaN where it is not defined; pooled as a
  percentage, mean +- ``1.96 * std / sqrt(n)`` over the defined segments (sample std, ddof=1).
* ``mean``: a per-segment quantity in ``unit`` (e.g. metres), NaN where not defined; pooled like ``ratio``
  but not scaled.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

KINDS = ("rate", "ratio", "mean")


class UnknownMetricError(KeyError):
    def __init__(self, name: str, known: list[str]):
        self.name = name
        super().__init__(f"unknown metric {name!r}; registered metrics: {', '.join(sorted(known))}")

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class DuplicateMetricError(ValueError):
    pass


@dataclass(frozen=True)
class Metric:
    name: str
    fn: Callable[[Any], Any]
    kind: str
    unit: str
    doc: str


METRICS: dict[str, Metric] = {}


def register(name: str, kind: str, unit: str | None = None) -> Callable[[Callable], Callable]:
    """Decorator: register ``fn(checks) -> value`` under ``name``. Raises DuplicateMetricError when the name is
    taken and ValueError for an unknown kind. Returns ``fn`` unchanged."""
    if kind not in KINDS:
        raise ValueError(f"metric kind must be one of {KINDS}, got {kind!r}")

    def deco(fn: Callable) -> Callable:
        if name in METRICS:
            raise DuplicateMetricError(f"metric {name!r} is already registered (by {METRICS[name].fn.__qualname__})")
        METRICS[name] = Metric(name, fn, kind, unit if unit is not None else ("%" if kind != "mean" else ""),
                               (fn.__doc__ or "").strip())
        return fn

    return deco


def get_metric(name: str) -> Metric:
    try:
        return METRICS[name]
    except KeyError:
        raise UnknownMetricError(name, list(METRICS)) from None


def unregister(name: str) -> None:
    """Remove a metric (for tests that register throw-away metrics)."""
    get_metric(name)
    del METRICS[name]
