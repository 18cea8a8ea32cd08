"""Verification that judges fault (``core.planning.verify.collision_fault``): the bumper contacts against
shapely line-polygon intersection, and the rules on constructed collisions."""

from __future__ import annotations

import numpy as np
from shapely.geometry import LineString, Polygon

from core.geometry import box_corners
from core.planning.verify import NO_FAILURE, _bumper, collision_fault, collisions, speeds_from_boxes
from core.scene import DT_S


def test_bumper_contacts_match_shapely_edges():
    rng = np.random.default_rng(3)
    n = 400
    ego = np.stack([rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(3, 5, n), rng.uniform(1.5, 2.2, n),
                    rng.uniform(-np.pi, np.pi, n)], axis=-1)
    other = np.stack([rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(0.5, 5, n),
                      rng.uniform(0.5, 2.5, n), rng.uniform(-np.pi, np.pi, n)], axis=-1)
    from core.geometry import boxes_overlap

    for sign, (i, j) in ((1.0, (0, 3)), (-1.0, (1, 2))):      # corners: front-left, rear-left, rear-right, front-right
        ours = boxes_overlap(_bumper(ego, sign), other)
        ref = []
        for e, o in zip(ego, other, strict=True):
            c = box_corners(e)
            ref.append(LineString([c[i], c[j]]).intersects(Polygon(box_corners(o))))
        assert ours.sum() > 30 and (~ours).sum() > 30
        np.testing.assert_array_equal(ours, np.array(ref))


def _line(x0: float, v: float, t: int, y: float = 0.0, decel: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (T, 5) and speeds (T,) of a car driving +x from x0 at v, braking at ``decel`` to a stop."""
    ts = np.arange(1, t + 1) * DT_S
    tc = np.minimum(ts, v / decel) if decel > 0 else ts
    x = x0 + v * tc - 0.5 * decel * tc ** 2
    speed = np.maximum(v - decel * ts, 0.0) if decel > 0 else np.full(t, v)
    boxes = np.stack([x, np.full(t, y), np.full(t, 4.5), np.full(t, 1.9), np.zeros(t)], axis=-1)
    return boxes, speed


def _judge(ego, ego_v, other, other_v):
    hit = collisions(ego[None], other[None], np.ones((1, len(other)), bool))
    first, fault = collision_fault(hit, ego[None], ego_v[None], other[None], other_v[None])
    return int(first[0, 0]), bool(fault[0, 0])


def test_running_into_a_stopped_car_is_the_avs_fault():
    ego, ev = _line(0.0, 10.0, 60)
    other, ov = _line(20.0, 0.0, 60)
    first, fault = _judge(ego, ev, other, ov)
    assert first >= 0 and fault


def test_a_follower_running_into_a_braking_av_is_not_its_fault():
    ego, ev = _line(10.0, 10.0, 90, decel=4.0)         # stops in 12.5 m
    other, ov = _line(0.0, 10.0, 90)                   # constant velocity from 10 m behind
    first, fault = _judge(ego, ev, other, ov)
    assert first >= 0 and not fault


def test_hit_while_standing_still_is_not_its_fault_even_from_the_side():
    ego = np.tile([0.0, 0.0, 4.5, 1.9, 0.0], (30, 1))
    ev = np.zeros(30)
    ts = np.arange(1, 31) * DT_S
    other = np.stack([np.zeros(30), -6.0 + 5.0 * ts, np.full(30, 4.5), np.full(30, 1.9), np.full(30, np.pi / 2)], -1)
    first, fault = _judge(ego, ev, other, np.full(30, 5.0))
    assert first >= 0 and not fault


def test_swerving_into_a_car_beside_is_the_avs_fault():
    ts = np.arange(1, 46) * DT_S
    ego = np.stack([10.0 * ts, 1.0 * ts, np.full(45, 4.5), np.full(45, 1.9), np.full(45, 0.1)], -1)  # drifts left
    other, ov = _line(0.0, 10.0, 45, y=3.5)
    first, fault = _judge(ego, np.full(45, 10.0), other, ov)
    assert first >= 0 and fault


def test_speeds_from_boxes():
    boxes, _ = _line(0.0, 7.0, 10)
    est = speeds_from_boxes(boxes[None], np.ones((1, 10), bool))
    np.testing.assert_allclose(est[0], 7.0)
    assert NO_FAILURE == -1
