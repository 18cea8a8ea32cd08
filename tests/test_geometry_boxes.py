"""``core.geometry.boxes_overlap`` (separating-axis theorem) against shapely's polygon intersection."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from core.geometry import box_corners, boxes_overlap

CLEAR_M = 1e-6     # pairs nearer than this to touching are excluded from the exact comparison


def _polygons(boxes: np.ndarray) -> np.ndarray:
    return shapely.polygons(box_corners(boxes))


def _random_boxes(rng: np.random.Generator, n: int, spread_m: float) -> np.ndarray:
    xy = rng.uniform(-spread_m, spread_m, size=(n, 2))
    length = rng.uniform(0.3, 8.0, n)
    width = rng.uniform(0.2, 3.0, n)
    heading = rng.uniform(-2 * np.pi, 2 * np.pi, n)        # outside [-pi, pi) on purpose
    return np.column_stack([xy, length, width, heading])


@pytest.mark.parametrize("spread_m", [2.5, 4.0])
def test_random_pairs_agree_with_shapely(spread_m):
    rng = np.random.default_rng(int(spread_m * 10))
    n = 12_000
    a, b = _random_boxes(rng, n, spread_m), _random_boxes(rng, n, spread_m)
    pa, pb = _polygons(a), _polygons(b)
    ref = shapely.intersects(pa, pb)
    # Clearly apart: distance > CLEAR_M; clearly overlapping: still overlapping after shrinking both by CLEAR_M.
    apart = shapely.distance(pa, pb) > CLEAR_M
    deep = shapely.intersects(shapely.buffer(pa, -CLEAR_M), shapely.buffer(pb, -CLEAR_M))
    clear = apart | deep
    assert np.all(ref[deep]) and not np.any(ref[apart])
    assert clear.sum() >= 10_000
    # Both outcomes well represented, so neither "always True" nor "always False" could pass.
    assert 0.25 < ref[clear].mean() < 0.75
    ours = boxes_overlap(a, b)
    assert ours.dtype == np.bool_ and ours.shape == (n,)
    mismatch = np.flatnonzero(clear & (ours != ref))
    assert mismatch.size == 0, f"{mismatch.size} mismatches, e.g. {a[mismatch[:3]]} vs {b[mismatch[:3]]}"
    # Symmetric in its arguments.
    assert np.array_equal(boxes_overlap(b, a), ours)


def test_near_touching_pairs_agree_with_shapely():
    """Pairs pushed to within 1e-3 m (in centre offset) of touching, from both sides: where SAT slips."""
    rng = np.random.default_rng(3)
    n = 3000
    a, b = _random_boxes(rng, n, 0.0), _random_boxes(rng, n, 0.0)
    u = rng.normal(size=(n, 2))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    pa = _polygons(a)
    lo, hi = np.zeros(n), np.full(n, 20.0)          # b at a's centre overlaps; 20 m away it does not
    for _ in range(40):                              # vectorized bisection on the touching distance
        mid = (lo + hi) / 2
        bm = b.copy()
        bm[:, :2] = a[:, :2] + mid[:, None] * u
        hit = shapely.intersects(pa, _polygons(bm))
        lo, hi = np.where(hit, mid, lo), np.where(hit, hi, mid)
    for offset_m in (-1e-3, 1e-3):
        bo = b.copy()
        bo[:, :2] = a[:, :2] + (lo + offset_m)[:, None] * u
        pb = _polygons(bo)
        ref = shapely.intersects(pa, pb)
        clear = (shapely.distance(pa, pb) > CLEAR_M) | shapely.intersects(
            shapely.buffer(pa, -CLEAR_M), shapely.buffer(pb, -CLEAR_M))
        assert clear.mean() > 0.95
        assert ref[clear].mean() == (1.0 if offset_m < 0 else 0.0)
        assert np.array_equal(boxes_overlap(a, bo)[clear], ref[clear])


def test_broadcasting_all_pairs_matches_pairwise():
    rng = np.random.default_rng(7)
    a, b = _random_boxes(rng, 40, 5.0), _random_boxes(rng, 30, 5.0)
    grid = boxes_overlap(a[:, None, :], b[None, :, :])
    assert grid.shape == (40, 30)
    ref = shapely.intersects(_polygons(a)[:, None], _polygons(b)[None, :])
    assert np.array_equal(grid, ref)
    assert 0 < grid.sum() < grid.size
    # One box against many, and extra leading dims.
    assert np.array_equal(boxes_overlap(a[0], b), grid[0])
    assert boxes_overlap(np.zeros((2, 1, 3, 5)), np.zeros((4, 1, 5))).shape == (2, 4, 3)
    assert boxes_overlap(a[0], b[0]).shape == ()


def test_cross_configuration_without_corner_inside():
    # A plus sign: no corner of either box lies inside the other, yet they overlap (corner tests miss it).
    long_x = np.array([0.0, 0.0, 10.0, 1.0, 0.0])
    long_y = np.array([0.0, 0.0, 10.0, 1.0, np.pi / 2])
    assert boxes_overlap(long_x, long_y)


def test_rotated_near_miss_that_bounding_circles_would_call_a_hit():
    # Two 4 x 1 boxes side by side at 45 deg, 1.2 m apart across their width: circles overlap, boxes don't.
    h = np.pi / 4
    n = np.array([-np.sin(h), np.cos(h)])
    a = np.array([0.0, 0.0, 4.0, 1.0, h])
    b = np.array([*(1.2 * n), 4.0, 1.0, h])
    assert not boxes_overlap(a, b)
    b_close = np.array([*(0.9 * n), 4.0, 1.0, h])
    assert boxes_overlap(a, b_close)


def test_only_a_box_axis_separates():
    # Separated only along b's own axis (a 45 deg box near a's corner): all four axes are needed.
    a = np.array([0.0, 0.0, 2.0, 2.0, 0.0])
    d = 1.0 + np.sqrt(2.0) / 2 * 2 + 0.05      # corner of a at (1, 1); b's near edge just beyond it
    b = np.array([d / np.sqrt(2.0), d / np.sqrt(2.0), 2.0, 2.0, np.pi / 4])
    assert not boxes_overlap(a, b)
    assert not shapely.intersects(*_polygons(np.stack([a, b])))
    # a's axes alone do not separate them: their projections overlap on x and on y.
    ca, cb = box_corners(a), box_corners(b)
    assert cb[:, 0].min() < ca[:, 0].max() and cb[:, 1].min() < ca[:, 1].max()


def test_touching_counts_as_overlap():
    a = np.array([0.0, 0.0, 2.0, 2.0, 0.0])
    assert boxes_overlap(a, np.array([2.0, 0.0, 2.0, 2.0, 0.0]))      # shared edge
    assert boxes_overlap(a, np.array([2.0, 2.0, 2.0, 2.0, 0.0]))      # shared corner
    assert not boxes_overlap(a, np.array([2.0 + 1e-9, 0.0, 2.0, 2.0, 0.0]))


def test_identical_contained_and_periodic_heading():
    a = np.array([3.0, -2.0, 4.5, 1.8, 0.3])
    assert boxes_overlap(a, a)
    assert boxes_overlap(a, np.array([3.1, -2.0, 0.5, 0.5, 1.0]))     # small box inside
    for turn in (np.pi, 2 * np.pi, -np.pi):                          # the same rectangle
        b = a.copy()
        b[4] += turn
        assert boxes_overlap(a, b)
    far = a.copy()
    far[0] += 100.0
    assert not boxes_overlap(a, far)


def test_degenerate_boxes():
    a = np.array([0.0, 0.0, 2.0, 2.0, 0.0])
    # A point (zero-size box) inside, on the edge and outside.
    assert boxes_overlap(a, np.array([0.5, 0.5, 0.0, 0.0, 0.7]))
    assert boxes_overlap(a, np.array([1.0, 0.3, 0.0, 0.0, 0.0]))
    assert not boxes_overlap(a, np.array([1.5, 0.0, 0.0, 0.0, 0.0]))
    # Segments (zero width) crossing and not crossing.
    seg1 = np.array([0.0, 0.0, 4.0, 0.0, np.pi / 4])
    seg2 = np.array([0.0, 0.0, 4.0, 0.0, -np.pi / 4])
    assert boxes_overlap(seg1, seg2)
    assert not boxes_overlap(seg1, np.array([3.0, 0.0, 2.0, 0.0, np.pi / 4]))
    # A segment through a box without any endpoint inside.
    assert boxes_overlap(a, np.array([0.0, 0.0, 10.0, 0.0, 0.4]))
    # Two points.
    p = np.array([1.0, 1.0, 0.0, 0.0, 0.0])
    assert boxes_overlap(p, p) and not boxes_overlap(p, p + np.array([1e-3, 0, 0, 0, 0]))


def test_nan_boxes_overlap_nothing():
    a = np.array([0.0, 0.0, 2.0, 2.0, 0.0])
    for i in range(5):
        b = a.copy()
        b[i] = np.nan
        assert not boxes_overlap(a, b) and not boxes_overlap(b, a)


def test_bad_input_raises():
    with pytest.raises(ValueError, match=r"\(\.\.\., 5\)"):
        boxes_overlap(np.zeros(4), np.zeros(5))
    with pytest.raises(ValueError):
        boxes_overlap(np.zeros((3, 5)), np.zeros((4, 5)))
    with pytest.raises(ValueError, match="non-negative"):
        boxes_overlap(np.array([0.0, 0.0, -1.0, 1.0, 0.0]), np.zeros(5))
