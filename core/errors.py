"""Typed errors that every layer can map to a user-facing message (CLI exit code, HTTP status).

Each class carries a stable ``code`` so the service can translate it without string matching.
"""

from __future__ import annotations


class PlannerError(Exception):
    """Base class: a problem with the caller's input or environment, never a bug."""

    code = "planner_error"


class MapFetchError(PlannerError):
    code = "map_fetch_failed"


class UnknownMapError(PlannerError, KeyError):
    code = "unknown_map"

    def __init__(self, map_id: str, known: list[str]):
        self.map_id = map_id
        self.known = sorted(known)
        super().__init__(f"unknown map {map_id!r}; known maps: {', '.join(self.known)}")

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class MapLoadError(PlannerError):
    code = "map_load_failed"


class OffMapError(PlannerError, ValueError):
    """A pose or point is farther than the matching bound from every lane."""

    code = "off_map"


class NoRouteError(PlannerError):
    """The goal cannot be reached from the start; ``reason`` says why."""

    code = "no_route"
