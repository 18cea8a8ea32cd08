"""Argument types (argparse ``type=`` callables) and choices shared by the ``planner`` sub-commands."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

# /plan's options.planner (service.api.schemas.PlannerName; kept literal: tests/test_cli.py checks them).
PLANNER_NAMES = ("learned", "rule", "hybrid")


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def existing_file(text: str) -> Path:
    p = Path(text).expanduser()
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    return p


def dataset_root(text: str) -> Path | str:
    """A dataset root: a local path, or an fsspec URL (``s3://bucket/ds``, ``memory://ds``) kept as text
    (``Path`` would fold its ``//``)."""
    return text if "://" in text else Path(text).expanduser()
