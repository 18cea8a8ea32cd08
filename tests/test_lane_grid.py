"""The compiled exact lane test (``core.metrics.lane_grid``) equals ``FastLaneQuery.lane_flags`` (itself
tested equal to ``LaneIndex``) point by point: on the road and on a lane set, on random points near lane
outlines (where the outline pieces and the centre-crossing parity decide), near centerlines and far off."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from core.maps import load_map
from core.maps.lane_index import LaneIndex
from core.metrics.lane_grid import LaneGrid, within_lanes
from core.metrics.lane_query import FastLaneQuery


@functools.cache
def _town(map_id: str) -> FastLaneQuery:
    return FastLaneQuery(LaneIndex(load_map(map_id)))


def _points(lanes: FastLaneQuery, rng, n: int) -> np.ndarray:
    near_outline = lanes.seg_a[rng.integers(len(lanes.seg_a), size=n)] + rng.normal(0, 0.8, (n, 2))
    on_vertices = lanes.seg_b[rng.integers(len(lanes.seg_b), size=n // 10)]
    near_centre = lanes.index.xy[rng.integers(len(lanes.index.xy), size=n)] + rng.normal(0, 2.5, (n, 2))
    x0, y0, x1, y1 = lanes.index.road_map.extent
    anywhere = rng.uniform([x0 - 30, y0 - 30], [x1 + 30, y1 + 30], (n // 4, 2))
    odd = np.array([[np.nan, 0.0], [np.inf, 1.0], [1e9, -1e9]])
    return np.concatenate([near_outline, on_vertices, near_centre, anywhere, odd])


@pytest.mark.maps
@pytest.mark.parametrize("map_id", ["carla_Town03", "carla_Town04", "carla_Town10HD"])
def test_within_lanes_equals_lane_flags(map_id):
    lanes = _town(map_id)
    grid = lanes.exact_grid()
    rng = np.random.default_rng(len(map_id))
    pts = _points(lanes, rng, 3000)
    ids = sorted(lanes.paths)
    wanted = frozenset(ids[:: 3])
    wanted_dense = lanes._wanted_dense(wanted)
    for tol in (0.5, 0.25, 0.0):
        on, inside = lanes.lane_flags(pts, tol, wanted)
        got_on = np.array([within_lanes(x, y, tol, wanted_dense, False, *grid.arrays()) for x, y in pts])
        got_in = np.array([within_lanes(x, y, tol, wanted_dense, True, *grid.arrays()) for x, y in pts])
        np.testing.assert_array_equal(got_on, on, err_msg=f"on the road, tolerance {tol}")
        np.testing.assert_array_equal(got_in, inside, err_msg=f"in the set, tolerance {tol}")
        assert 0.2 < on.mean() < 0.95 and 0.05 < inside.mean() < on.mean()     # both outcomes, many of each


@pytest.mark.maps
def test_grid_lists_a_lane_inside_every_cell_its_polygon_covers():
    lanes = _town("carla_Town03")
    grid = lanes.exact_grid()
    assert grid.reach_m >= 0.5
    # cells deep inside some lane (no outline piece near) are listed as covered, with no pieces to test
    covered = grid.e_in & (grid.e_p0 == grid.e_p1)
    assert covered.sum() > 1000
    # and the python form of the kernel agrees with the compiled one
    rng = np.random.default_rng(3)
    wanted = lanes._wanted_dense(frozenset(sorted(lanes.paths)[:20]))
    for x, y in _points(lanes, rng, 300):
        for only in (False, True):
            assert within_lanes(x, y, 0.5, wanted, only, *grid.arrays()) == \
                within_lanes.py_func(x, y, 0.5, wanted, only, *grid.arrays())
    assert isinstance(grid, LaneGrid)
