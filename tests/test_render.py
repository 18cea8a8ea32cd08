"""core.render: PNGs that read back, routes visible in their colour, arrows along traffic, light import."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from core.maps import load_map
from core.render import ALTERNATIVE_COLORS, BEST_ROUTE_COLOR, STOP_LINE_COLORS, direction_arrows, render_map
from core.routing import LaneGraph, Router


def color_mask(img: np.ndarray, hex_color: str, tol: float = 4 / 255) -> np.ndarray:
    """Pixels of an RGB(A) float image within ``tol`` of ``hex_color`` in every channel."""
    rgb = np.array([int(hex_color[i:i + 2], 16) / 255 for i in (1, 3, 5)])
    return np.all(np.abs(img[..., :3] - rgb) <= tol, axis=-1)


def read_png(path) -> np.ndarray:
    import matplotlib.image

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4) and img.dtype == np.float32
    return img


@pytest.fixture(scope="module")
def grid():
    road_map = load_map("synthetic_grid")
    router = Router(LaneGraph(road_map))
    routes = router.routes((-1.75, 60.0, -math.pi / 2), goal=(241.75, 200.0), alternatives=2)
    assert len(routes) == 2
    return road_map, router, routes


def test_route_pixels_appear_only_with_a_route(grid, tmp_path):
    road_map, _, routes = grid
    with_route = read_png(render_map(road_map, tmp_path / "with.png", routes=routes, dpi=80))
    without = read_png(render_map(road_map, tmp_path / "without.png", dpi=80))
    best = color_mask(with_route, BEST_ROUTE_COLOR)
    alt = color_mask(with_route, ALTERNATIVE_COLORS[0])
    # The best route is ~500 m of a several-pixel-wide line: thousands of pixels; the map alone has none.
    assert best.sum() > 1000, best.sum()
    assert alt.sum() > 200, alt.sum()
    assert color_mask(without, BEST_ROUTE_COLOR).sum() == 0
    assert color_mask(without, ALTERNATIVE_COLORS[0]).sum() == 0
    # Traffic-light stop lines are drawn in their own colour.
    assert color_mask(without, STOP_LINE_COLORS["traffic_light"]).sum() > 20


def test_route_pixels_follow_the_route(grid, tmp_path):
    """Zoomed onto the start, the best route's pixels run down the image (the route heads south)."""
    road_map, _, routes = grid
    img = read_png(render_map(road_map, tmp_path / "zoom.png", routes=routes[:1], dpi=80,
                              view=(-30.0, 20.0, 30.0, 80.0), legend=False))
    rows, cols = np.nonzero(color_mask(img, BEST_ROUTE_COLOR))
    assert len(rows) > 200
    # A vertical line (x = -1.75 m, just left of the view's centre): narrow in columns, long in rows.
    assert np.ptp(cols) < 0.1 * img.shape[1]
    assert np.ptp(rows) > 0.3 * img.shape[0]
    assert abs(np.median(cols) / img.shape[1] - 0.5) < 0.15


def test_graph_overlay_renders(grid, tmp_path):
    road_map, router, routes = grid
    read_png(render_map(road_map, tmp_path / "graph.png", routes=routes, graph=router.graph, dpi=60,
                        title="graph"))


def test_arrows_point_along_traffic():
    from scipy.spatial import cKDTree

    from core.geometry import interpolate_polyline

    road_map = load_map("synthetic_grid")
    tris = direction_arrows(road_map, spacing_m=20.0)
    assert tris.shape[1:] == (3, 2) and len(tris) > 100
    centre = tris.mean(axis=1)
    direction = tris[:, 0] - (tris[:, 1] + tris[:, 2]) / 2            # back midpoint -> tip
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    xy, heading = [], []
    for lane in road_map.lanes.values():
        if not lane.is_intersection:
            p, h = interpolate_polyline(lane.centerline, np.linspace(0, lane.length_m, 200))
            xy.append(p)
            heading.append(h)
    _, idx = cKDTree(np.concatenate(xy)).query(centre)
    h = np.concatenate(heading)[idx]
    cos = direction[:, 0] * np.cos(h) + direction[:, 1] * np.sin(h)
    assert np.all(cos > 0.99)


def test_render_does_not_import_matplotlib_until_used():
    code = ("import sys, core, core.maps, core.routing, core.render; "
            "assert 'matplotlib' not in sys.modules, 'matplotlib imported eagerly'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


@pytest.mark.maps
def test_render_town03_with_routes(tmp_path):
    road_map = load_map("carla_Town03")
    router = Router(LaneGraph(road_map))
    routes = router.routes((-76.3, -169.5, 1.86), goal=(86.1, 164.8), alternatives=3)
    assert len(routes) >= 2
    img = read_png(render_map(road_map, tmp_path / "town03.png", routes=routes))
    assert min(img.shape[:2]) > 1000
    assert color_mask(img, BEST_ROUTE_COLOR).sum() > 2000
    assert color_mask(img, ALTERNATIVE_COLORS[0]).sum() > 500
    for kind in ("traffic_light", "stop_sign"):
        assert color_mask(img, STOP_LINE_COLORS[kind]).sum() > 50, kind
