"""The lane index against shapely's exact lane polygons and their union (the drivable area)."""

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from core.maps import load_map
from core.maps.lane_index import LaneIndex


@pytest.mark.parametrize("map_id", ["synthetic_grid", pytest.param("carla_Town03", marks=pytest.mark.maps)])
def test_on_road_matches_shapely_union_of_lane_polygons(map_id):
    m = load_map(map_id)
    index = LaneIndex(m)
    polys = [Polygon(l.polygon).buffer(0) for l in m.lanes.values()]
    union = shapely.unary_union(polys)
    rng = np.random.default_rng(0)
    x0, y0, x1, y1 = m.extent
    pts = rng.uniform([x0, y0], [x1, y1], size=(20000, 2))
    ref = shapely.contains_xy(union, pts[:, 0], pts[:, 1])
    # points within 5 cm of a lane boundary may fall either way (discretised curves)
    near_edge = shapely.distance(union.boundary, shapely.points(pts)) < 0.05
    ours = index.on_road(pts)
    agree = (ours == ref) | near_edge
    assert agree.mean() >= 0.999, (1 - agree.mean(), np.flatnonzero(~agree)[:5])
    assert ref.sum() > 500           # the sample actually hits roads


@pytest.mark.maps
def test_containing_lanes_match_shapely_per_lane():
    m = load_map("carla_Town10HD")
    index = LaneIndex(m)
    lanes = list(m.lanes.values())
    rng = np.random.default_rng(1)
    mismatches = total = 0
    for lane in rng.choice(lanes, size=40, replace=False):
        poly = Polygon(lane.polygon).buffer(0)
        x0, y0, x1, y1 = poly.bounds
        pts = rng.uniform([x0, y0], [x1, y1], size=(400, 2))
        ref = shapely.contains_xy(poly, pts[:, 0], pts[:, 1])
        far = shapely.distance(poly.boundary, shapely.points(pts)) >= 0.05
        ours = np.array([lane.id in s for s in index.containing_lanes(pts)])
        mismatches += int(((ours != ref) & far).sum())
        total += int(far.sum())
    assert mismatches / total < 0.002, (mismatches, total)


def test_tolerance_widens_lanes(synthetic_map):
    index = LaneIndex(synthetic_map)
    lane = next(l for l in synthetic_map.lanes.values() if not l.is_intersection and l.centerline[0][1] < 0)
    p = lane.centerline[5]
    h = lane.headings[5]
    outside = p + (lane.mean_width_m / 2 + 0.3) * np.array([np.sin(h), -np.cos(h)])   # just right of it
    assert lane.id not in index.containing_lanes(outside[None])[0]
    assert lane.id in index.containing_lanes(outside[None], tolerance_m=0.5)[0]
