"""The yield prior's turning paths (``PolicyConfig.yield_turning``, ``training.lead.agent_paths``): arcs at each
agent's yaw rate against the exact circle, yaw rates against numpy's unwrapped heading differences, a turning
car that the straight path wrongly yields to, and the fused ONNX rollout against torch on a real junction."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from core.scene import DT_S
from tests.test_lane_prior import straight_route
from tests.test_yield_prior import LEN, WID, _agents, assert_prior_change_exports
from training.lead import _FAR, YIELD_MAX_CURVATURE, agent_paths, agent_yaw_rates, yield_gap
from training.route_frame import route_state

pytestmark = pytest.mark.usefixtures("torch_single_thread")

f64 = torch.float64


@pytest.mark.parametrize("yaw_rate,speed", [(0.5, 5.0), (-0.3, 9.0), (2.0, 5.0), (1e-6, 8.0)])
def test_arc_points_lie_on_the_exact_circle(yaw_rate, speed):
    """Curvature yaw rate / speed (clamped at 0.2 1/m): the centre of the turn at distance 1 / kappa to the
    side of the heading, every point on that circle at the arc angle kappa d."""
    h = 0.7
    a = torch.tensor([[3.0, -2.0, math.cos(h), math.sin(h), speed, LEN, WID]], dtype=f64)
    d = torch.linspace(0.0, 25.0, 16, dtype=f64)[None]
    pts, heading = agent_paths(a, d, torch.tensor([yaw_rate], dtype=f64))
    kappa = max(-YIELD_MAX_CURVATURE, min(YIELD_MAX_CURVATURE, yaw_rate / speed))
    ang = h + kappa * d[0].numpy()
    if kappa != 0.0:
        cx, cy = 3.0 - math.sin(h) / kappa, -2.0 + math.cos(h) / kappa
        ref = np.stack([cx + np.sin(ang) / kappa, cy - np.cos(ang) / kappa], -1)
    else:
        ref = np.stack([3.0 + d[0].numpy() * math.cos(h), -2.0 + d[0].numpy() * math.sin(h)], -1)
    assert np.abs(pts[0].numpy() - ref).max() < 1e-6
    assert np.abs(heading[0].numpy() - ang).max() < 1e-9


def test_yaw_rates_are_the_unwrapped_heading_differences():
    rng = np.random.default_rng(3)
    heading = np.cumsum(rng.normal(0.0, 0.1, size=(2, 12, 5)), axis=1) + 3.0          # crosses +-pi
    mask = rng.random((2, 12, 5)) > 0.1
    agents = np.zeros((2, 12, 5, 7))
    agents[..., 2], agents[..., 3] = np.cos(heading), np.sin(heading)
    got = agent_yaw_rates(torch.tensor(agents), torch.tensor(mask)).numpy()
    ref = np.diff(np.unwrap(heading, axis=1), axis=1) / DT_S
    ref = np.where(mask[:, 1:] & mask[:, :-1], ref, 0.0)
    assert np.abs(got[:, 1:] - ref).max() < 1e-9
    assert (got[:, 0] == 0.0).all()


def _gap(agent, yaw_rate):
    route = tuple(t.view(1, 1, 1, *t.shape) for t in straight_route())
    av = route_state(torch.tensor([0.0, 0.0, 0.0], dtype=f64).view(1, 1, 1, 3), *route)
    agents, mask = _agents([agent])
    yaw = None if yaw_rate is None else torch.tensor([yaw_rate], dtype=f64).view(1, 1, 1, 1)
    return float(yield_gap(av, torch.tensor([[[8.0]]], dtype=f64), torch.tensor([[LEN, WID]], dtype=f64), route,
                           agents, mask, yaw))


def test_a_car_turning_away_claims_no_conflict_a_straight_one_does():
    """A car 25 m ahead, 12 m to the left, heading across the route (south) at 6 m/s: on a straight path it
    reaches the route first, so the AV yields; turning left at 0.75 rad/s (radius 8 m) it curves east, 4 m to
    the route's left at the closest (beyond the half widths + 0.4 m = 2.3 m): no yield.
    Turning the other way (towards the AV's lane heading west) it still crosses: a yield."""
    car = (25.0, 12.0, -math.pi / 2, 6.0)
    assert _gap(car, None) < _FAR
    assert _gap(car, 0.0) == pytest.approx(_gap(car, None), abs=1e-9)
    assert _gap(car, 0.75) == _FAR
    assert _gap(car, -0.3) < _FAR


TURN_TOWN, TURN_SEED, TURN_SEGMENT = "carla_Town03", 6, 1     # the turning paths change this rollout by 3.2 m


@pytest.mark.maps
def test_turning_paths_export_with_parity_on_a_real_junction():
    """Town03 seed 6, its second segment: the turning paths change the zero-head prior's rollout (> 0.5 m: the
    branch acts), and the fused ONNX rollout with them equals Policy.rollout's (the agents' yaw rates from the
    packed history and the rollout steps, as torch reads them)."""
    assert_prior_change_exports(TURN_TOWN, TURN_SEED, TURN_SEGMENT, {"yield_prior": True},
                                {"yield_prior": True, "yield_turning": True})
