"""Shared fixtures. Real-map tests use the map cache (``planner maps fetch``; `make test` runs it)."""

from __future__ import annotations

import functools

import pytest

from core.maps import load_map
from core.maps.fetch import TOWNS, cache_is_complete, default_cache_dir
from core.routing import LaneGraph, Router

ALL_MAPS = (*TOWNS, "synthetic_grid")


def pytest_collection_modifyitems(config, items):
    # Real-map tests need the fetched towns; fail loudly (not skip) when they are missing.
    if any("maps" in item.keywords for item in items) and not cache_is_complete(default_cache_dir()):
        raise pytest.UsageError(
            f"the CARLA maps are not in {default_cache_dir()}: run `planner maps fetch` (make test does)"
        )


@functools.cache
def graph_for(map_id: str, lane_changes: bool = True) -> LaneGraph:
    from core.routing import GraphConfig

    return LaneGraph(load_map(map_id), GraphConfig(lane_changes=lane_changes))


@functools.cache
def router_for(map_id: str, cost: str = "time", lane_changes: bool = True) -> Router:
    return Router(graph_for(map_id), cost=cost, lane_changes=lane_changes)


@pytest.fixture(scope="session")
def synthetic_map():
    return load_map("synthetic_grid")


def tiny_gen_config():
    """A dataset in seconds: four short episodes on the synthetic grid (no CARLA maps needed)."""
    from core.data.episodes import EpisodeConfig
    from core.data.generate import GenConfig

    return GenConfig("tiny", {"synthetic_grid": 4}, EpisodeConfig(num_steps=160, egos_per_window=3, window_stride=9),
                     density=(10, 14))


@pytest.fixture(scope="module")
def torch_single_thread():
    """Tiny torch ops: threading only costs on a shared 2-core machine."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
