"""The lane-keeping prior the GMM's means are offsets from (``training.route_frame.lane_prior_action``):
its closed loop against analytic solutions, its wiring into the policy, and its ONNX mirror."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from core.data.episodes import EpisodeConfig, run_episode
from core.maps import load_map
from training.batch import collate, segment_example
from training.inputs import delta_step
from training.model import Policy, PolicyConfig
from training.route_frame import lane_prior_action, route_state

GAIN = 0.1
pytestmark = pytest.mark.usefixtures("torch_single_thread")


@pytest.fixture(scope="module")
def batch():
    """Two AVs of a synthetic-grid episode (one turning through an intersection), 30 steps of future."""
    segs = run_episode("synthetic_grid", 1, EpisodeConfig(num_agents=12, num_steps=160, egos_per_window=2))
    return collate([segment_example(s, load_map("synthetic_grid"), 30) for s in segs])


def straight_route(n: int = 60, step: float = 4.0):
    xy = torch.stack([torch.arange(n, dtype=torch.float64) * step - 8.0, torch.zeros(n, dtype=torch.float64)], -1)
    dirs = torch.tensor([[1.0, 0.0]], dtype=torch.float64).expand(n, 2)
    return xy, dirs, torch.ones(n, dtype=torch.bool)


def circle_route(radius: float, turn: float, n: int = 36, step: float = 4.0):
    a = torch.arange(n, dtype=torch.float64) * step / radius
    xy = torch.stack([radius * torch.sin(a), turn * (radius - radius * torch.cos(a))], -1)
    dirs = torch.stack([torch.cos(a), turn * torch.sin(a)], -1)
    return xy, dirs, torch.ones(n, dtype=torch.bool)


def drive(pose: torch.Tensor, route, ds: float, steps: int, gain: float = GAIN, rate: float = 0.0) -> torch.Tensor:
    """The prior alone in closed loop through the delta dynamics: (steps + 1, 3) poses."""
    xy, dirs, mask = (t.view(1, 1, 1, *t.shape) for t in route)
    motion = torch.tensor([ds, 0.0, 0.0], dtype=torch.float64).view(1, 1, 3)
    pose = pose.view(1, 1, 3)
    out = [pose[0, 0]]
    for _ in range(steps):
        st = route_state(pose.unsqueeze(2), xy, dirs, mask)
        action = lane_prior_action(motion.unsqueeze(2), st, gain, rate)[:, :, 0]
        pose, motion = delta_step(pose, action), action
        out.append(pose[0, 0])
    return torch.stack(out)


def test_prior_returns_to_a_straight_lane_as_the_critically_damped_solution():
    """From 0.8 m left of a straight route, parallel to it: d(s) = d0 (1 + g s) exp(-g s) in arc length
    (d'' + 2 g d' + g^2 d = 0 for small heading errors); the discrete loop stays within 3 cm of it and
    never overshoots by more than 2 cm."""
    d0, ds = 0.8, 0.6
    poses = drive(torch.tensor([0.0, d0, 0.0], dtype=torch.float64), straight_route(), ds, 135)
    s = poses[:, 0].numpy()
    expected = d0 * (1 + GAIN * s) * np.exp(-GAIN * s)
    assert np.abs(poses[:, 1].numpy() - expected).max() < 0.03
    assert poses[:, 1].min() > -0.02 and abs(float(poses[-1, 1])) < 0.1


@pytest.mark.parametrize("speed", [4.0, 8.0])
def test_speed_scaled_prior_returns_in_time_at_every_speed(speed):
    """With ``rate`` the gain is rate / speed: an offset decays as d0 (1 + r t) exp(-r t) in *time* (within
    3 cm), so at 4 and at 8 m/s a 0.5 m offset is back within 0.2 m after 3 s (``planner diagnose``'s
    recovery criterion), where the fixed 0.1/m leaves 0.33 m at 4 m/s."""
    from core.scene import DT_S
    d0, rate = 0.5, 1.5
    ds = speed * DT_S
    poses = drive(torch.tensor([0.0, d0, 0.0], dtype=torch.float64), straight_route(), ds, 45, rate=rate)
    t = np.arange(46) * DT_S
    expected = d0 * (1 + rate * t) * np.exp(-rate * t)
    assert np.abs(poses[:, 1].numpy() - expected).max() < 0.03 and abs(float(poses[-1, 1])) < 0.2
    fixed = drive(torch.tensor([0.0, d0, 0.0], dtype=torch.float64), straight_route(), 4.0 * DT_S, 45)
    assert abs(float(fixed[-1, 1])) > 0.3


@pytest.mark.parametrize("turn", [1.0, -1.0])
def test_prior_follows_a_circular_route_in_both_directions(turn):
    """On a circle of radius 25 m sampled every 4 m, starting on it: the prior's heading change per
    metre is the route's curvature, so 9 s at 9 m/s (more than a half circle) stay within 0.12 m of the
    circle (the chords sit up to 8 cm inside it)."""
    r = 25.0
    poses = drive(torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64), circle_route(r, turn), 0.6, 135)
    centre = torch.tensor([0.0, turn * r], dtype=torch.float64)
    radial = (poses[:, :2] - centre).norm(dim=-1) - r
    assert radial.abs().max() < 0.12
    assert turn * float(poses[-1, 2]) > 0.6 * 135 / r * 0.95          # it turned the whole arc


def test_prior_without_route_points_is_the_previous_action():
    xy, dirs, mask = straight_route()
    motion = torch.tensor([0.5, 0.01, 0.02], dtype=torch.float64).view(1, 1, 1, 3)
    st = route_state(torch.tensor([0.0, 1.0, 0.2], dtype=torch.float64).view(1, 1, 1, 3), xy.view(1, 1, 1, -1, 2),
                     dirs.view(1, 1, 1, -1, 2), torch.zeros(1, 1, 1, len(mask), dtype=torch.bool))
    torch.testing.assert_close(lane_prior_action(motion, st, GAIN), motion)


def prior_config(cfg: PolicyConfig) -> PolicyConfig:
    return dataclasses.replace(cfg, residual_actions=True, lane_prior_gain=GAIN,
                               encoder=dataclasses.replace(cfg.encoder, route_frame=True))


def test_a_policy_with_a_zero_head_drives_the_prior(batch):
    """Policy.rollout's mode actions of a policy whose head outputs zero are the prior's own closed loop;
    a policy configured without the features it needs is refused."""
    torch.manual_seed(0)
    policy = Policy(prior_config(PolicyConfig())).double()
    with torch.no_grad():
        policy.head.weight.zero_()
        policy.head.bias.zero_()
    b = batch.to(torch.float64)
    from training.gmm import draw_noise
    from training.losses import policy_rollout

    noise = draw_noise((b.expert.pose.shape[0], 1, 20), 8, torch.Generator().manual_seed(1), torch.float64)
    ro = policy_rollout(policy, b, noise, mode=True)
    for i in range(b.expert.pose.shape[0]):
        route = (b.static.route[i, :, :2], b.static.route[i, :, 2:4], b.static.route_mask[i])
        if not bool(route[2].any()):
            continue
        xy, dirs, mask = (t.view(1, 1, 1, *t.shape) for t in route)
        pose, motion = b.history_track.pose[i, -1].view(1, 1, 3), b.history_track.motion[i, -1].view(1, 1, 3)
        for k in range(20):
            st = route_state(pose.unsqueeze(2), xy, dirs, mask)
            action = lane_prior_action(motion.unsqueeze(2), st, GAIN)[:, :, 0]
            pose, motion = delta_step(pose, action), action
            torch.testing.assert_close(ro.poses[i, 0, k + 1], pose[0, 0], rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="residual actions and route-frame"):
        Policy(dataclasses.replace(PolicyConfig(), lane_prior_gain=GAIN))


@pytest.mark.parametrize(("curvature", "rate"), [(True, 0.0), (False, 0.0), (True, 1.5)])
def test_lane_prior_policy_exports_with_parity(curvature, rate):
    """The fused ONNX step mirrors the prior: rollout poses and actions equal Policy.rollout, and its means
    minus the head's output are the prior computed in torch along the ONNX trajectory (for both route-frame
    feature geometries; the prior always uses the route polygon and circle)."""
    from export.onnx_export import export_graphs
    from tests.test_export import TINY_POLICY, onnx_and_torch_rollouts, torch_gmm_along

    torch.manual_seed(3)
    cfg = prior_config(TINY_POLICY)
    cfg = dataclasses.replace(cfg, lane_prior_rate=rate,
                              encoder=dataclasses.replace(cfg.encoder, route_frame_curvature=curvature))
    policy = Policy(cfg).eval()
    with torch.no_grad():
        policy.head.weight.mul_(5.0)
    from core.features import FeatureConfig

    model = export_graphs(policy, FeatureConfig(), step="fused").model
    out, inputs, ref, motions = onnx_and_torch_rollouts(policy, model, seed=7)
    np.testing.assert_allclose(out["poses"], ref.poses[0].numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(out["actions"], ref.actions[0].numpy(), atol=1e-5, rtol=0)
    _, means, _ = torch_gmm_along(policy, inputs, out["poses"], motions)
    np.testing.assert_allclose(out["means"], means, atol=1e-4, rtol=1e-4)
    route = torch.as_tensor(inputs["packed"].route, dtype=torch.float64)
    rmask = torch.as_tensor(inputs["packed"].route_mask)
    st = route_state(torch.as_tensor(out["poses"][None, :, :-1], dtype=torch.float64),
                     route[None, None, None, :, :2], route[None, None, None, :, 2:4], rmask[None, None, None])
    prior = lane_prior_action(torch.as_tensor(motions[None, :, :-1], dtype=torch.float64), st, GAIN, rate)[0].numpy()
    plain = Policy(dataclasses.replace(cfg, lane_prior_gain=0.0, residual_actions=False)).eval()
    plain.load_state_dict(policy.state_dict())
    plain.action_scale.copy_(policy.action_scale)
    _, head, _ = torch_gmm_along(plain, inputs, out["poses"], motions)
    np.testing.assert_allclose(means - head, np.broadcast_to(prior[:, :, None, :], means.shape), atol=1e-5)
    assert math.isfinite(float(np.abs(prior).max())) and np.abs(prior[..., 2]).max() > 0

