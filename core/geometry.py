"""Plane geometry on numpy arrays. All angles in radians, all lengths in metres.

Conventions: points are ``(..., 2)`` arrays ``[x, y]`` in our right-handed map frame (x east, y north,
heading counter-clockwise from +x).
"""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def polyline_arclength(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length ``(P,)`` of a polyline ``(P, 2)``, starting at 0."""
    _check_polyline(points)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def polyline_length(points: np.ndarray) -> float:
    return float(polyline_arclength(points)[-1])


def dedupe_polyline(points: np.ndarray, min_step_m: float = 1e-3) -> np.ndarray:
    """Drop points closer than ``min_step_m`` to their predecessor (keeps first and last)."""
    _check_polyline(points)
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(points, axis=0), axis=1) > min_step_m
    out = points[keep]
    if len(out) < 2:
        out = points[[0, -1]]
    return out


def interpolate_polyline(points: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``(N, 2)`` and headings ``(N,)`` at arc lengths ``s`` (clipped to the polyline).

    Linear interpolation between vertices; the heading is that of the segment containing ``s``.
    """
    arc = polyline_arclength(points)
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, arc[-1])
    seg = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(points) - 2)
    seg_len = arc[seg + 1] - arc[seg]
    t = np.where(seg_len > 0, (s - arc[seg]) / np.where(seg_len > 0, seg_len, 1.0), 0.0)
    p0, p1 = points[seg], points[seg + 1]
    xy = p0 + (p1 - p0) * t[:, None]
    d = p1 - p0
    return xy, np.arctan2(d[:, 1], d[:, 0])


def resample_polyline(points: np.ndarray, num: int) -> np.ndarray:
    """``num`` points evenly spaced in arc length from the first to the last vertex."""
    arc = polyline_arclength(points)
    xy, _ = interpolate_polyline(points, np.linspace(0.0, arc[-1], num))
    return xy


def polyline_headings(points: np.ndarray) -> np.ndarray:
    """Heading ``(P,)`` at each vertex: the mean direction of the adjacent segments."""
    _check_polyline(points)
    d = np.diff(points, axis=0)
    seg_h = np.arctan2(d[:, 1], d[:, 0])
    h = np.empty(len(points))
    h[0], h[-1] = seg_h[0], seg_h[-1]
    if len(points) > 2:
        mid = seg_h[:-1] + wrap_angle(seg_h[1:] - seg_h[:-1]) / 2.0
        h[1:-1] = wrap_angle(mid)
    return h


def polyline_curvature(points: np.ndarray) -> np.ndarray:
    """Unsigned curvature ``(P,)`` in 1/m: heading change per arc length, from adjacent segments."""
    arc = polyline_arclength(points)
    h = polyline_headings(points)
    if len(points) < 3:
        return np.zeros(len(points))
    dh = np.abs(wrap_angle(np.gradient(np.unwrap(h))))
    ds = np.gradient(arc)
    return np.where(ds > 1e-6, dh / np.maximum(ds, 1e-6), 0.0)


def project_to_polyline(points: np.ndarray, polyline: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthogonal projection of ``points (N, 2)`` onto ``polyline (P, 2)``.

    Returns ``(s, d)``: arc length of the closest point and the *signed* lateral offset (positive to the
    left of the polyline's direction). Brute force over segments, O(N * P): meant for single lanes.
    """
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    _check_polyline(polyline)
    a, b = polyline[:-1], polyline[1:]                       # (S, 2)
    ab = b - a
    ab2 = np.maximum(np.einsum("sk,sk->s", ab, ab), 1e-12)
    ap = points[:, None, :] - a[None]                         # (N, S, 2)
    t = np.clip(np.einsum("nsk,sk->ns", ap, ab) / ab2, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]               # (N, S, 2)
    dist2 = np.sum((points[:, None, :] - closest) ** 2, axis=-1)
    k = np.argmin(dist2, axis=1)                              # (N,)
    rows = np.arange(len(points))
    arc = polyline_arclength(polyline)
    s = arc[k] + t[rows, k] * np.sqrt(ab2[k])
    cross = ab[k, 0] * ap[rows, k, 1] - ab[k, 1] * ap[rows, k, 0]
    d = np.sign(cross) * np.sqrt(dist2[rows, k])
    return s, d


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd (crossing number) test of ``points (N, 2)`` against a simple polygon ``(V, 2)``.

    Points exactly on an edge may fall either way. Vectorized over points and edges.
    """
    points = np.atleast_2d(points)
    x, y = points[:, 0:1], points[:, 1:2]
    v0 = polygon
    v1 = np.roll(polygon, -1, axis=0)
    y0, y1 = v0[:, 1][None], v1[:, 1][None]
    straddle = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = v0[:, 0][None] + (y - y0) * (v1[:, 0] - v0[:, 0])[None] / (y1 - y0)
    hits = straddle & (x < x_cross)
    return np.count_nonzero(hits, axis=1) % 2 == 1


def _check_polyline(points: np.ndarray) -> None:
    if points.ndim != 2 or points.shape[1] != 2 or len(points) < 2:
        raise ValueError(f"polyline must be (P>=2, 2), got {points.shape}")


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners ``(..., 4, 2)`` of oriented boxes ``(..., 5)`` = [x, y, length, width, heading],
    counter-clockwise from front-left."""
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.shape[-1] != 5:
        raise ValueError(f"boxes must be (..., 5) [x, y, length, width, heading], got {boxes.shape}")
    x, y, length, width, h = (boxes[..., i] for i in range(5))
    c, s = np.cos(h), np.sin(h)
    local = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])   # (4, 2) in (l, w) units
    lx = local[:, 0] * length[..., None]
    ly = local[:, 1] * width[..., None]
    cx = x[..., None] + lx * c[..., None] - ly * s[..., None]
    cy = y[..., None] + lx * s[..., None] + ly * c[..., None]
    return np.stack([cx, cy], axis=-1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether oriented boxes ``a`` and ``b`` (each ``(..., 5)`` = [x, y, length, width, heading]) overlap;
    the leading shapes broadcast (numpy rules), the result is bool with the broadcast leading shape.

    Algorithm: the separating-axis theorem for two rectangles. Two convex polygons are disjoint iff their
    projections are disjoint on one of their edge normals, and a rectangle has two distinct ones (its
    heading axis and the axis across it), so four axes decide. On an axis ``u`` a box of half extents
    ``(l/2, w/2)`` and axes ``(e_l, e_w)`` projects to ``centre.u +- (l/2 |e_l.u| + w/2 |e_w.u|)``.

    Touching counts as overlap (closed boxes, like shapely's ``intersects``): boxes are separated only when
    the gap on some axis is strictly positive (in floating point, pairs within ~1e-12 m of touching may
    fall either way). Degenerate boxes (zero length and/or width: segments,
    points) are handled by the same test. A box with any NaN field overlaps nothing (every comparison
    with NaN is False), so invalid padded agents can be passed without masking first. Lengths and widths
    must be non-negative (ValueError otherwise).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape[-1:] != (5,) or b.shape[-1:] != (5,):
        raise ValueError(f"boxes must be (..., 5) [x, y, length, width, heading], got {a.shape} and {b.shape}")
    np.broadcast_shapes(a.shape[:-1], b.shape[:-1])      # a clear error for shapes that do not broadcast
    if np.any(a[..., 2:4] < 0) or np.any(b[..., 2:4] < 0):
        raise ValueError("box lengths and widths must be non-negative")
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    ca, sa = np.cos(a[..., 4]), np.sin(a[..., 4])
    cb, sb = np.cos(b[..., 4]), np.sin(b[..., 4])
    # |cos| and |sin| of the relative heading: the projections of one box's axes onto the other's.
    cos_rel = np.abs(ca * cb + sa * sb)
    sin_rel = np.abs(sa * cb - ca * sb)
    hla, hwa = 0.5 * a[..., 2], 0.5 * a[..., 3]
    hlb, hwb = 0.5 * b[..., 2], 0.5 * b[..., 3]
    # Axes of a: e_l = (ca, sa), e_w = (-sa, ca); then the axes of b.
    ok = np.abs(dx * ca + dy * sa) <= hla + hlb * cos_rel + hwb * sin_rel
    ok &= np.abs(-dx * sa + dy * ca) <= hwa + hlb * sin_rel + hwb * cos_rel
    ok &= np.abs(dx * cb + dy * sb) <= hlb + hla * cos_rel + hwa * sin_rel
    ok &= np.abs(-dx * sb + dy * cb) <= hwb + hla * sin_rel + hwa * cos_rel
    return ok
