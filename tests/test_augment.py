"""Recovery demonstrations (training/augment.py) against an independent cubic Hermite (scipy)."""

import numpy as np
import pytest
from scipy.interpolate import CubicHermiteSpline

from training.augment import Perturbation, perturb_example, perturbed_pose


def straight_track(n=60, speed_mps=10.0, dt=1 / 15):
    x = np.arange(n) * speed_mps * dt
    return np.stack([x, np.zeros(n), np.zeros(n)], -1)


@pytest.mark.parametrize(("d0", "e0"), [(0.8, 0.0), (-0.5, 0.04), (0.0, -0.06)])
def test_straight_recovery_is_the_cubic_hermite_back_to_the_log(d0, e0):
    pose, current, recover = straight_track(), 10, 20.0
    out = perturbed_pose(pose, current, d0, e0, recover)
    s = pose[:, 0] - pose[current, 0]
    ref = CubicHermiteSpline([0.0, recover], [d0, 0.0], [e0, 0.0])
    ahead = (s > 0) & (s < recover)
    np.testing.assert_allclose(out[ahead, 1], ref(s[ahead]), atol=1e-9)
    np.testing.assert_allclose(out[ahead, 2], np.arctan(ref(s[ahead], 1)), atol=1e-9)
    np.testing.assert_allclose(out[: current + 1, 1], d0 + e0 * s[: current + 1], atol=1e-9)   # drifting history
    np.testing.assert_allclose(out[s >= recover], pose[s >= recover], atol=1e-9)               # back on the log
    np.testing.assert_allclose(out[:, 0], pose[:, 0], atol=1e-12)                              # timing unchanged


def test_curved_track_offsets_along_the_normal():
    r, n = 30.0, 80
    a = np.linspace(0, 1.2, n)
    pose = np.stack([r * np.sin(a), r - r * np.cos(a), a], -1)       # a left turn, heading = tangent
    out = perturbed_pose(pose, 20, 0.7, 0.0, 1e6)                   # long recovery: offset ~ constant nearby
    radius = np.hypot(out[:21, 0], out[:21, 1] - r)
    np.testing.assert_allclose(radius, r - 0.7, atol=1e-9)         # 0.7 m to the left = towards the centre


def test_perturb_example_probability_and_determinism():
    from training.batch import SceneExample

    pose = straight_track(40)
    ex = SceneExample("s", None, pose, np.full(40, 10.0), np.zeros((40, 1, 7)), np.zeros((40, 1), bool),
                      np.zeros((40, 1), np.int64), 11, 29)
    never, always = Perturbation(probability=0.0), Perturbation(probability=1.0)
    assert perturb_example(ex, np.random.default_rng(0), never) is ex
    a = perturb_example(ex, np.random.default_rng(1), always)
    b = perturb_example(ex, np.random.default_rng(1), always)
    assert np.array_equal(a.av_pose, b.av_pose) and not np.allclose(a.av_pose, pose)
    assert abs(a.av_pose[10, 1]) <= always.max_offset_m
