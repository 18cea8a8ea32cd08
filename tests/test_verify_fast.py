"""The compiled verification (``core.planning.verify`` with ``verify_kernels``) equals today's numpy
implementation (``tests/verify_reference.py``), field by field, and its kernels equal their own pure-Python
forms; boxes that touch to within rounding are included, where a reordered sum would flip the answer."""

from __future__ import annotations

import dataclasses
import functools
import zlib

import numpy as np
import pytest

from core.geometry import project_to_polyline
from core.maps import load_map
from core.maps.lane_index import LaneIndex
from core.metrics.lane_query import FastLaneQuery
from core.planning import verify as fast
from core.planning import verify_kernels as kernels
from tests import verify_reference as ref


def _random_boxes(rng, shape, spread_m=6.0):
    xy = rng.uniform(-spread_m, spread_m, (*shape, 2))
    size = np.stack([rng.uniform(0.5, 5.0, shape), rng.uniform(0.3, 2.5, shape)], axis=-1)
    h = rng.uniform(-np.pi, np.pi, (*shape, 1))
    return np.concatenate([xy, size, h], axis=-1)


def _touching(rng, n):
    """Pairs of boxes side by side with a gap of 0 or +-1 ulp-ish along a random heading."""
    a = _random_boxes(rng, (n,), 3.0)
    b = a.copy()
    gap = rng.choice([0.0, 1e-13, -1e-13, 1e-9], n)
    h = a[:, 4]
    off = 0.5 * a[:, 3] + 0.5 * b[:, 3] + gap
    b[:, 0] = a[:, 0] - off * np.sin(h)
    b[:, 1] = a[:, 1] + off * np.cos(h)
    return a, b


def _reference_first(hit):
    return np.where(hit.any(axis=-1), np.argmax(hit, axis=-1), -1)


def test_first_contacts_equal_the_reference_cube_on_random_and_touching_boxes():
    rng = np.random.default_rng(0)
    for trial in range(20):
        s, a, t = 7, 6, 25
        ego = _random_boxes(rng, (s, t), 8.0)
        others = _random_boxes(rng, (a, t), 8.0)
        if trial % 2:                                      # half the trials: every agent touches candidate 0
            ta, tb = _touching(rng, a * t)
            ego[0] = ta[:t]
            others[:] = tb.reshape(a, t, 5)
            others[:, :, :2] += (ego[0, :, :2] - ta[:t, :2])[None]
        valid = rng.uniform(size=(a, t)) > 0.15
        want = _reference_first(ref.collisions(ego, others, valid))
        got = fast.first_contact_steps(ego, others, valid)
        np.testing.assert_array_equal(got, want)
    assert (want >= 0).any() and (want < 0).any()


def test_kernels_equal_their_pure_python_forms():
    rng = np.random.default_rng(1)
    ego, others = _random_boxes(rng, (3, 9)), _random_boxes(rng, (4, 9))
    valid = np.ones((4, 9), bool)
    args = (ego, np.cos(ego[..., 4]), np.sin(ego[..., 4]), 0.5 * np.hypot(ego[..., 2], ego[..., 3]), others,
            np.cos(others[..., 4]), np.sin(others[..., 4]), 0.5 * np.hypot(others[..., 2], others[..., 3]), valid)
    np.testing.assert_array_equal(kernels.first_contacts(*args), kernels.first_contacts.py_func(*args))
    poly = np.cumsum(rng.uniform(0.5, 2.0, (40, 2)), axis=0)
    pts = poly[rng.integers(40, size=30)] + rng.normal(0, 3, (30, 2))
    a, ab = poly[:-1], np.diff(poly, axis=0)
    ab2 = np.maximum(np.einsum("sk,sk->s", ab, ab), 1e-12)
    arc = np.r_[0.0, np.cumsum(np.sqrt(np.einsum("sk,sk->s", ab, ab)))]
    s_ref, _ = project_to_polyline(pts, poly)
    np.testing.assert_allclose(kernels.project_many(pts, a, ab, ab2, arc), s_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(kernels.project_many.py_func(pts, a, ab, ab2, arc), s_ref, rtol=0, atol=1e-9)


@functools.cache
def _town(map_id: str):
    road_map = load_map(map_id)
    return road_map, FastLaneQuery(LaneIndex(road_map))


def _candidates_on(road_map, rng, s: int, t: int):
    """S candidates starting on one long lane: a random speed, heading drift and lateral drift each, so some
    stay on their lanes, some leave the road or the route, some brake, some reverse."""
    lanes = sorted((l for l in road_map.lanes.values() if not l.is_intersection), key=lambda l: -l.length_m)
    lane = lanes[int(rng.integers(10))]
    c = lane.centerline
    x0, y0 = c[0]
    h0 = float(np.arctan2(c[1, 1] - c[0, 1], c[1, 0] - c[0, 0]))
    v = rng.uniform(-1.0, 14.0, s)[:, None]
    yaw = np.cumsum(rng.normal(0, 0.01, (s, t + 1)) + rng.normal(0, 0.004, (s, 1)), axis=1)
    yaw[:, 0] = 0.0
    h = h0 + yaw
    step = v * (1 / 15) * np.ones((1, t + 1))
    step[:, 0] = 0.0
    x = x0 + np.cumsum(step * np.cos(h), axis=1)
    y = y0 + np.cumsum(step * np.sin(h), axis=1)
    poses = np.stack([x, y, h], axis=-1)
    road = frozenset(lid for lid in road_map.lanes if lid == lane.id or lid in set(lane.successors))
    return poses, lane, road


@pytest.mark.maps
@pytest.mark.parametrize("map_id", ["carla_Town03", "carla_Town04", "carla_Town07"])
def test_verify_equals_todays_implementation_field_by_field(map_id):
    road_map, lanes = _town(map_id)
    rng = np.random.default_rng(zlib.crc32(map_id.encode()))      # hash() of a str differs per process
    checked = {"collision": 0, "fault": 0, "offroad": 0, "route": 0}
    for _ in range(6):
        s, t, a = 32, 90, 10
        poses, lane, road = _candidates_on(road_map, rng, s, t)
        # agents: some on the candidates' paths (stopped, slower, crossing), some anywhere near
        pick = rng.integers(s, size=a)
        at = rng.integers(5, t, size=a)
        base = poses[pick, at, :]
        agent_xy = base[:, None, :2] + rng.normal(0, 6.0, (a, 1, 2))
        agent_v = rng.choice([0.0, 0.0, 3.0, 8.0], a)[:, None] * np.ones((1, t))
        agent_h = base[:, 2:3] + rng.choice([0.0, np.pi / 2, np.pi], a)[:, None] * np.ones((1, t))
        steps = np.cumsum(agent_v / 15, axis=1) - agent_v[:, :1] / 15 * at[:, None]
        boxes = np.concatenate([(agent_xy[..., 0] + steps * np.cos(agent_h))[..., None],
                                (agent_xy[..., 1] + steps * np.sin(agent_h))[..., None],
                                np.full((a, t, 1), 4.5), np.full((a, t, 1), 2.0), agent_h[..., None]], axis=-1)
        valid = rng.uniform(size=(a, t)) > 0.05
        ids = rng.permutation(10_000)[:a]
        route = lane.centerline
        want = ref.verify(poses, 4.5, 2.0, float(poses[0, 1, 0] - poses[0, 0, 0]) * 15, boxes, valid, ids, lanes,
                          road, route, agent_speed_mps=agent_v)
        got = fast.verify(poses, 4.5, 2.0, float(poses[0, 1, 0] - poses[0, 0, 0]) * 15, boxes, valid, ids, lanes,
                          road, route, agent_speed_mps=agent_v)
        for f in dataclasses.fields(want):
            w, g = getattr(want, f.name), getattr(got, f.name)
            if f.name == "progress_m":
                np.testing.assert_allclose(g, w, rtol=0, atol=1e-9, err_msg=f.name)
            elif isinstance(w, np.ndarray):
                np.testing.assert_array_equal(g, w, err_msg=f.name)
            else:
                assert g == w, f.name
        checked["collision"] += int((want.collision_step >= 0).sum())
        checked["fault"] += int((want.at_fault_step >= 0).sum())
        checked["offroad"] += int((want.offroad_step >= 0).sum())
        checked["route"] += int((want.route_step >= 0).sum())
    # both outcomes of every check were exercised
    assert all(0 < n < 6 * 32 for n in checked.values()), checked


@pytest.mark.maps
def test_lane_checks_equal_the_reference_on_candidates_leaving_the_road_and_route():
    road_map, lanes = _town("carla_Town03")
    rng = np.random.default_rng(5)
    hits = np.zeros(2, int)
    for _ in range(3):
        poses, _, road = _candidates_on(road_map, rng, 32, 90)
        boxes = fast.ego_boxes(poses[:, 1:], 4.5, 2.0)
        got = fast.lane_checks(boxes, lanes, road)
        want = ref.lane_checks(boxes, lanes, road)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
        hits += [(want[0] >= 0).sum(), (want[1] >= 0).sum()]
    assert (hits > 0).all() and (hits < 3 * 32).all(), hits


def test_kinematics_equal_the_reference_on_jittery_braking_reversing_and_turning_candidates():
    rng = np.random.default_rng(7)
    s, t = 40, 90
    v = rng.uniform(-2.0, 15.0, (s, 1)) + rng.normal(0, 0.6, (s, t)) + np.cumsum(rng.normal(0, 0.3, (s, t)), 1)
    yaw = np.cumsum(rng.normal(0, 0.03, (s, t)) + rng.normal(0, 0.02, (s, 1)), axis=1)
    h = np.concatenate([np.full((s, 1), 3.1), 3.1 + yaw], axis=1)          # across the +-pi wrap
    x = np.concatenate([np.zeros((s, 1)), np.cumsum(v / 15 * np.cos(h[:, :-1]), 1)], axis=1)
    y = np.concatenate([np.zeros((s, 1)), np.cumsum(v / 15 * np.sin(h[:, :-1]), 1)], axis=1)
    poses = np.stack([x, y, h], axis=-1)
    poses[3, 40:, :2] = np.nan                                             # a broken rollout stays broken alike
    for limits in (fast.KinematicLimits(), fast.KinematicLimits(smooth_steps=1, max_curvature_1pm=0.05),
                   fast.KinematicLimits(smooth_steps=200)):
        for p in (poses, poses[:, :2]):                                    # 90 steps, and one
            want = ref.kinematics(p, 4.0, ref.KinematicLimits(**dataclasses.asdict(limits)))
            got = fast.kinematics(p, 4.0, limits)
            assert want.keys() == got.keys()
            for key in want:
                if key == "reason":
                    assert got[key] == want[key]
                else:
                    np.testing.assert_array_equal(got[key], want[key], err_msg=key)
        reasons = set(ref.kinematics(poses, 4.0, ref.KinematicLimits(**dataclasses.asdict(limits)))["reason"])
        assert len(reasons) >= 3, reasons                                  # several checks fire, and none
    args = (np.ascontiguousarray(poses[:4]), np.cos(poses[:4, :-1, 2]), np.sin(poses[:4, :-1, 2]),
            np.zeros((4, t)), 3.0, 1 / 15, 8, 4.0, 8.0, 6.0, 0.25, 2.0, 0.5)
    for a, b in zip(kernels.kinematic_series(*args), kernels.kinematic_series.py_func(*args), strict=True):
        np.testing.assert_array_equal(a, b)
