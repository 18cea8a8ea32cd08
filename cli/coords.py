"""Coordinate arguments of the ``planner`` sub-commands (``x,y,heading`` poses, ``x,y`` points, view boxes),
and the rewriting that lets their values start with ``-`` (a negative coordinate)."""

from __future__ import annotations

import argparse
import math
import re
from collections.abc import Sequence
from typing import Any


class Coords:
    """argparse ``type``: ``n`` comma-separated finite numbers, e.g. ``x,y,heading``."""

    def __init__(self, n: int, names: str):
        self.n, self.names = n, names
        self.__name__ = names        # argparse uses it in "invalid <name> value" messages

    def __call__(self, text: str) -> tuple[float, ...]:
        parts = text.split(",")
        if len(parts) != self.n:
            raise argparse.ArgumentTypeError(
                f"expected {self.n} comma-separated numbers {self.names}, got {len(parts)} in {text!r}")
        try:
            values = tuple(float(p) for p in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected numbers {self.names}, got {text!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"numbers must be finite, got {text!r}")
        return values


POSE = Coords(3, "x,y,heading")
POINT = Coords(2, "x,y")


def goal_point(text: str) -> tuple[float, ...]:
    """``x,y`` or ``x,y,heading`` (the heading picks between lanes that overlap at the point)."""
    if text.count(",") == 2:
        return POSE(text)
    try:
        return POINT(text)
    except argparse.ArgumentTypeError as e:
        raise argparse.ArgumentTypeError(f"{e} (or 3 with a heading: x,y,heading)") from None


goal_point.__name__ = "x,y[,heading]"


def route_spec(text: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``x,y,heading:x,y`` -> (start pose, goal point)."""
    start, sep, goal = text.partition(":")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected START:GOAL as x,y,heading:x,y, got {text!r}")
    return POSE(start), POINT(goal)


# Options whose value may start with '-' (a negative coordinate). argparse would take "-88.6,-143,1.57"
# for an option of its own, so `join_negative_values` rewrites "--start -88.6,..." as "--start=-88.6,...".
COORD_OPTIONS: set[str] = set()
_NUMBER_LIST = re.compile(r"^-\.?\d\S*$")      # no option name starts with "-<digit>"


def add_coords(parser: argparse.ArgumentParser | Any, option: str, **kwargs: Any) -> None:
    COORD_OPTIONS.add(option)
    parser.add_argument(option, **kwargs)


def join_negative_values(argv: Sequence[str]) -> list[str]:
    out: list[str] = []
    for tok in argv:
        if out and out[-1] in COORD_OPTIONS and _NUMBER_LIST.match(tok):
            out[-1] = f"{out[-1]}={tok}"
        else:
            out.append(tok)
    return out
