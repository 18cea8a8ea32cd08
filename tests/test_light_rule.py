"""The dilemma-zone rule of the longitudinal prior (``PolicyConfig.light_dilemma``, ``training.lead.lead_state``):
the AV stops for a yellow or red line only when it can, as the expert does (``core.sim.world``), checked on
hand-computed cases, in closed loop, and torch against the fused ONNX rollout on a real junction."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from core.scene import DT_S, LIGHT_GREEN, LIGHT_RED, LIGHT_YELLOW
from tests.test_lane_prior import straight_route
from training.lead import LIGHT_RED_DECEL_MPS2, LIGHT_YELLOW_DECEL_MPS2, idm_prior_accel, lead_state
from training.route_frame import route_state

pytestmark = pytest.mark.usefixtures("torch_single_thread")

f64 = torch.float64
LEN = 4.5
LINE_X = 40.0           # the stop line on the straight route, facing along it


def stops(av_x: float, speed: float, yellow: bool, rule: bool = True) -> bool:
    """Does the prior stop for the line at LINE_X (red, or yellow) with the AV's centre at av_x?"""
    route = tuple(t.view(1, 1, 1, *t.shape) for t in straight_route())
    av = route_state(torch.tensor([av_x, 0.0, 0.0], dtype=f64).view(1, 1, 1, 3), *route)
    no_car = torch.zeros(1, 1, 1, 1, 7, dtype=f64)
    light = torch.tensor([LINE_X, 0.0, 1.0, 0.0], dtype=f64).view(1, 1, 1, 1, 4)
    on = torch.ones(1, 1, 1, 1, dtype=torch.bool)
    y = torch.full((1, 1, 1, 1), yellow)
    st = lead_state(av, torch.tensor([LEN], dtype=f64), route, no_car, ~on, light, on, on,
                    y if rule else None, torch.tensor([[[speed]]], dtype=f64) if rule else None)
    assert bool(st.has_red)                                     # the features see the line either way
    return bool(st.has_stop)


def bumper_x(gap: float) -> float:
    """The AV centre whose bumper gap to the line, as the expert measures it, is ``gap``."""
    return LINE_X - gap - 0.5 * LEN - 0.5


@pytest.mark.parametrize("yellow, limit", [(True, LIGHT_YELLOW_DECEL_MPS2), (False, LIGHT_RED_DECEL_MPS2)])
def test_stops_only_when_it_can(yellow, limit):
    v = 12.0
    can = v * v / (2 * limit)                  # the shortest gap it stops in at the limit
    assert stops(bumper_x(can * 1.05), v, yellow)
    assert not stops(bumper_x(can * 0.95), v, yellow)
    assert stops(bumper_x(can * 0.95), v, yellow, rule=False)   # without the rule: every red or yellow line
    # standing just past the line (bumper 0.2 m over): a red one holds it, a yellow one not
    assert stops(bumper_x(-0.2), 0.5, yellow) == (not yellow)
    assert not stops(bumper_x(-0.7), 0.5, yellow)               # further past: drive on


def _drive(light_at_s: float, rule: bool, v0: float = 12.0, x0: float = 0.0, steps: int = 150):
    """The AV driven by the prior alone toward the line, green until ``light_at_s``, then yellow for 3 s, then
    red: its positions (T,) and the states it saw."""
    route = tuple(t.view(1, 1, 1, *t.shape) for t in straight_route())
    no_car = torch.zeros(1, 1, 1, 1, 7, dtype=f64)
    light = torch.tensor([LINE_X, 0.0, 1.0, 0.0], dtype=f64).view(1, 1, 1, 1, 4)
    on = torch.ones(1, 1, 1, 1, dtype=torch.bool)
    length = torch.tensor([LEN], dtype=f64)
    x, v, xs, seen = x0, v0, [], []
    for k in range(steps):
        t = k * DT_S
        state = LIGHT_GREEN if t < light_at_s else LIGHT_YELLOW if t < light_at_s + 3.0 else LIGHT_RED
        av = route_state(torch.tensor([x, 0.0, 0.0], dtype=f64).view(1, 1, 1, 3), *route)
        speed = torch.tensor([[[v]]], dtype=f64)
        red = torch.full((1, 1, 1, 1), state != LIGHT_GREEN)
        lead = lead_state(av, length, route, no_car, ~on, light, on, red,
                          torch.full((1, 1, 1, 1), state == LIGHT_YELLOW) if rule else None, speed if rule else None)
        dx = max(v * DT_S + DT_S * DT_S * float(idm_prior_accel(lead, speed, length)), 0.0)
        x, v = x + dx, dx / DT_S
        xs.append(x)
        seen.append(state)
    return np.array(xs), np.array(seen)


def test_closed_loop_drives_through_a_late_yellow_and_stops_for_an_early_one():
    front = lambda xs: xs + 0.5 * LEN       # noqa: E731
    # yellow when the bumper is ~9 m short at 12 m/s (it would take 8 m/s^2): the rule drives through before red
    late = (LINE_X - 0.5 * LEN - 9.0) / 12.0
    xs, seen = _drive(late, rule=True)
    crossed = np.flatnonzero(front(xs) > LINE_X)
    assert len(crossed) and seen[crossed[0]] == LIGHT_YELLOW
    xs_old, _ = _drive(late, rule=False)                         # without it the prior brakes at 9 m/s^2
    assert front(xs_old).max() < LINE_X + 3.0 and xs_old[-1] < xs[-1] - 20.0
    # yellow 40 m short (1.8 m/s^2 needed): it stops before the line and stays while red
    xs, _ = _drive((LINE_X - 0.5 * LEN - 40.0) / 12.0, rule=True)
    assert front(xs).max() < LINE_X and np.ptp(xs[-30:]) < 0.5          # IDM's creep to the line, < 0.3 m/s


@pytest.mark.maps
def test_light_rule_exports_with_parity_on_a_real_junction():
    """Town03 seed 4 (a real scene; its first packed light's stop line moved onto the route just ahead, where
    stopping takes 4 m/s^2, yellow for 3 s, then red): the zero-head prior with the rule drives through, the
    one without brakes (> 0.5 m apart), and the fused ONNX rollout of the rule's policy equals
    Policy.rollout's."""
    from core.data.episodes import EpisodeConfig, run_episode
    from core.features import FeatureConfig
    from core.maps import load_map
    from export.references import reference_rollout, runtime_inputs
    from tests.test_lead import assert_onnx_matches, sign_policy
    from training.batch import segment_example
    from training.model import Policy

    seg = run_episode("carla_Town03", 4, EpisodeConfig(num_agents=24, num_steps=160, egos_per_window=2))[0]
    without = sign_policy(zero_head=True)
    policy = Policy(dataclasses.replace(without.cfg, light_dilemma=True)).eval()
    policy.load_state_dict(without.state_dict())
    feat = FeatureConfig(max_signs=8)
    horizon, samples = 90, 2
    ex = segment_example(seg, load_map("carla_Town03"), horizon, feat)
    inputs = runtime_inputs(ex)
    v = float(ex.av_speed[ex.history - 1])
    assert v > 3.0 and np.abs(ex.av_pose[ex.history - 1]).max() < 1e-6      # the scene frame is the AV's
    route = inputs["packed"].route[inputs["packed"].route_mask]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route[:, :2], axis=0), axis=1))])
    at = 0.5 * float(ex.packed.ego[-1, 5]) + 0.5 + v * v / (2 * 4.0)      # the route turns at once: follow it
    lights = inputs["packed"].lights.copy()
    lights[0, :2] = [np.interp(at, arc, route[:, i]) for i in (0, 1)]
    lights[0, 2:4] = route[np.searchsorted(arc, at), 2:4]
    inputs["packed"] = dataclasses.replace(inputs["packed"], lights=lights)
    states = np.full(inputs["light_states"].shape[:2], LIGHT_GREEN)
    states[:, 0] = LIGHT_RED
    states[:45, 0] = LIGHT_YELLOW
    inputs["light_states"] = np.eye(4, dtype=np.float32)[states]
    rng = np.random.default_rng(0)
    noise = (rng.gumbel(size=(samples, horizon, 8)).astype(np.float32), np.zeros((samples, horizon, 3), np.float32))
    ref = reference_rollout(policy, **inputs, noise=noise)
    old = reference_rollout(without, **inputs, noise=noise)
    assert (ref.poses[..., 0] - old.poses[..., 0]).min() > -1e-6 and (ref.poses - old.poses).abs().max() > 0.5
    assert_onnx_matches(policy, feat, inputs, noise, ref)
