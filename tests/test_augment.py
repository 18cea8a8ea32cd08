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


# ---- DART: noisy executed track, clean controller labels (training.augment.dart_tracks)

def test_dart_without_noise_is_the_critically_damped_lane_keeper():
    """No noise: executed = labels = reference, and the offset follows the ODE d' = sin e,
    e' = -(w^2 d + 2 w e) in arc length (solved independently by scipy) back to the log."""
    from scipy.integrate import solve_ivp

    from training.augment import dart_tracks

    pose, recover = straight_track(90), 20.0
    w = 3.0 / recover
    z = np.zeros(89)
    ex, label, ref, _ = dart_tracks(pose, np.full(90, 10.0), 10, (0.6, -0.03, 0.0, 0.0), z, z, recover)
    np.testing.assert_allclose(label, ex, atol=1e-12)
    np.testing.assert_allclose(ref, ex, atol=1e-12)
    s = pose[:, 0]
    sol = solve_ivp(lambda _, y: [np.sin(y[1]), -(w * w * y[0] + 2 * w * y[1])], (0, s[-1]), [0.6, -0.03],
                    t_eval=s, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ex[:, 1], sol.y[0], atol=1e-2)     # first-order steps of 0.67 m
    np.testing.assert_allclose(ex[:, 2], sol.y[1], atol=2e-3)
    assert abs(ex[45, 1]) < 0.05                                    # 3 s at 10 m/s: back on the lane


def test_dart_labels_undo_the_executed_noise():
    """Each label is the clean action from the executed pose: its heading change differs from the
    executed one by exactly -ds * nu; with zero offset and noise the tracks are the log itself."""
    from training.augment import Dart, ar1_noise, dart_tracks

    pose, speed, z, zero = straight_track(60), np.full(60, 10.0), np.zeros(59), (0.0, 0.0, 0.0, 0.0)
    ex0, _, _, v0 = dart_tracks(pose, speed, 10, zero, z, z, 20.0)
    np.testing.assert_allclose(ex0, pose, atol=1e-12)
    np.testing.assert_allclose(v0, speed, atol=1e-12)
    nu = ar1_noise(np.random.default_rng(3), 59, Dart().curvature_std, Dart().correlation)
    ex, label, ref, _ = dart_tracks(pose, speed, 10, zero, nu, z, 20.0)
    ds = np.linalg.norm(np.diff(pose[:, :2], axis=0), axis=1)
    np.testing.assert_allclose(np.diff(ex[:, 2]) - (label[1:, 2] - ex[:-1, 2]), ds * nu, atol=1e-12)
    # the reference is the executed track up to the current step, then the clean controller from there
    np.testing.assert_allclose(ref[:11], ex[:11], atol=1e-12)
    nu_clean = nu.copy()
    nu_clean[10:] = 0.0
    clean, _, _, _ = dart_tracks(pose, speed, 10, zero, nu_clean, z, 20.0)
    np.testing.assert_allclose(ref, clean, atol=1e-12)
    # copycat broken: the label's heading change is (nearly) uncorrelated with the previous executed one
    assert abs(np.corrcoef(label[2:, 2] - ex[1:-1, 2], np.diff(ex[:-1, 2]))[0, 1]) < 0.5


def test_dart_speed_keeper_returns_to_the_logged_schedule():
    """Longitudinal channel without noise: the arc length ahead of the log decays like the critically damped
    l(t) = (l0 + (v0 + w l0) t) exp(-w t) (w = 1 / speed_time_s); labels with acceleration noise lead to
    where the clean command goes; a stopped log is never driven backwards."""
    from training.augment import Dart, dart_tracks

    cfg, n = Dart(), 90
    pose, speed, z = straight_track(n), np.full(n, 10.0), np.zeros(n - 1)
    ex, label, _, v = dart_tracks(pose, speed, 10, (0.0, 0.0, 1.5, -0.5), z, z, 20.0, cfg)
    t = np.arange(n) / 15.0
    w = 1.0 / cfg.speed_time_s
    lag = (1.5 + (-0.5 + w * 1.5) * t) * np.exp(-w * t)
    np.testing.assert_allclose(ex[:, 0] - pose[:, 0], lag, atol=1.5e-2)           # first-order steps
    np.testing.assert_allclose(ex[:, 1:], pose[:, 1:], atol=1e-12)                  # no lateral change
    np.testing.assert_allclose(label, ex, atol=1e-12)
    eta = np.full(n - 1, 0.5)
    ex, label, _, v = dart_tracks(pose, speed, 10, (0.0, 0.0, 0.0, 0.0), z, eta, 20.0, cfg)
    # the executed step went dt^2 / 2 * eta further than the label's clean one (trapezoidal lag update)
    np.testing.assert_allclose(ex[1:, 0] - label[1:, 0], 0.5 * 0.5 / 15.0**2, atol=1e-9)
    stopped = np.zeros((n, 3))
    ex, _, _, v = dart_tracks(stopped, np.zeros(n), 10, (0.0, 0.0, 0.0, 0.0), z, np.full(n - 1, -1.0), 20.0, cfg)
    assert np.all(v >= -1e-12) and np.allclose(ex, stopped)


def test_ar1_noise_statistics():
    from training.augment import ar1_noise

    x = ar1_noise(np.random.default_rng(0), 200_000, 0.004, 0.8)
    assert x.std() == pytest.approx(0.004, rel=0.02)
    assert np.corrcoef(x[1:], x[:-1])[0, 1] == pytest.approx(0.8, abs=0.01)


def test_dart_batch_trains_toward_the_labels():
    """collate: expert actions lead from each executed pose to the label pose; the trajectory term's
    reference is DART's clean continuation; examples without DART keep their log."""
    import torch

    from training.augment import Dart, dart_example
    from training.batch import SceneExample, collate
    from training.inputs import delta_actions

    pose = straight_track(40)
    ex = SceneExample("s", None, pose, np.full(40, 10.0), np.zeros((40, 1, 7)), np.zeros((40, 1), bool),
                      np.zeros((40, 1), np.int64), 11, 29)
    driven = dart_example(ex, np.random.default_rng(5), Dart(probability=1.0))
    assert driven.av_label is not None and not np.allclose(driven.av_pose, pose)
    assert dart_example(ex, np.random.default_rng(5), Dart(probability=0.0)) is ex

    class Packed:                                   # collate reads these packed fields only
        roadgraph = np.zeros((4, 7)); roadgraph_mask = np.ones(4, bool)          # noqa: E702
        route = np.zeros((3, 4)); route_mask = np.ones(3, bool)                  # noqa: E702
        lights = np.zeros((2, 3)); lights_mask = np.zeros(2, bool)               # noqa: E702
        ego = np.zeros((11, 7)); ego_mask = np.ones(11, bool)                    # noqa: E702
        signs = np.zeros((0, 4)); signs_mask = np.zeros(0, bool)                 # noqa: E702

    import dataclasses
    a, b = (dataclasses.replace(x, packed=Packed()) for x in (driven, ex))
    batch = collate([a, b], torch.float64)
    want = delta_actions(torch.stack([torch.as_tensor(driven.av_pose[:-1]), torch.as_tensor(driven.av_label[1:])],
                                     1)).squeeze(1)
    torch.testing.assert_close(batch.expert_actions[0], want, rtol=0, atol=1e-12)
    torch.testing.assert_close(batch.expert_actions[1], delta_actions(torch.as_tensor(pose)), rtol=0, atol=1e-12)
    torch.testing.assert_close(batch.reference_pose[0], torch.as_tensor(driven.av_reference), rtol=0, atol=1e-12)
    torch.testing.assert_close(batch.reference_pose[1], torch.as_tensor(pose), rtol=0, atol=1e-12)
