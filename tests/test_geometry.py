import numpy as np
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely import affinity
from shapely.geometry import LineString, Point, Polygon, box

from core.geometry import (
    box_corners,
    interpolate_polyline,
    points_in_polygon,
    polyline_length,
    project_to_polyline,
    wrap_angle,
)

finite = st.floats(-100, 100, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(finite, finite, st.floats(0.5, 10), st.floats(0.5, 5), st.floats(-7, 7))
def test_box_corners_match_shapely_rotated_rectangle(x, y, length, width, heading):
    ours = Polygon(box_corners(np.array([x, y, length, width, heading])))
    ref = affinity.rotate(
        box(x - length / 2, y - width / 2, x + length / 2, y + width / 2), heading, origin=(x, y), use_radians=True
    )
    assert ours.is_valid and ours.exterior.is_ccw
    # Hausdorff distance, not a symmetric difference: GEOS overlays of near-identical squares are fragile
    assert ours.hausdorff_distance(ref) < 1e-9 * (1 + abs(x) + abs(y) + length + width)


def test_box_corners_broadcast_shape():
    assert box_corners(np.zeros((3, 7, 5))).shape == (3, 7, 4, 2)


def test_project_to_polyline_matches_shapely():
    rng = np.random.default_rng(0)
    line = np.cumsum(rng.normal(size=(30, 2)) * 3, axis=0)
    pts = line.mean(axis=0) + rng.normal(size=(300, 2)) * 15
    s, d = project_to_polyline(pts, line)
    ref = LineString(line)
    np.testing.assert_allclose(np.abs(d), [ref.distance(Point(p)) for p in pts], atol=1e-9)
    # arc length: the projected point lies at that distance along the line
    back, _ = interpolate_polyline(line, s)
    assert np.allclose(np.linalg.norm(back - pts, axis=1), np.abs(d), atol=1e-6)
    assert np.isclose(polyline_length(line), ref.length)


def test_project_sign_is_left_positive():
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    _, d = project_to_polyline(np.array([[5.0, 2.0], [5.0, -3.0]]), line)
    assert d.tolist() == [2.0, -3.0]


def test_points_in_polygon_matches_shapely():
    rng = np.random.default_rng(1)
    angles = np.sort(rng.uniform(0, 2 * np.pi, 12))
    radii = rng.uniform(3, 10, 12)
    poly = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)
    pts = rng.uniform(-11, 11, size=(2000, 2))
    ref = shapely.contains_xy(Polygon(poly), pts[:, 0], pts[:, 1])
    assert np.array_equal(points_in_polygon(pts, poly), ref)


def test_wrap_angle_range():
    a = np.linspace(-20, 20, 1001)
    w = wrap_angle(a)
    assert np.all((w >= -np.pi) & (w < np.pi))
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))
