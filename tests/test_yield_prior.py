"""The yield part of the longitudinal prior (``training.lead.yield_gap``): the expert's conflict rule on the
agents' constant-velocity paths, checked against hand-computed gaps and, in closed loop, against shapely
boxes of the AV and a crossing car."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from core.geometry import box_corners
from core.scene import DT_S
from core.sim.world import YIELD_BUFFER_M
from tests.test_lane_prior import straight_route
from training.lead import _FAR, idm_prior_accel, lead_state, yield_gap
from training.route_frame import route_state

pytestmark = pytest.mark.usefixtures("torch_single_thread")

f64 = torch.float64
LEN, WID = 4.5, 1.9


def _agents(agents):
    """[(x, y, heading, speed)] -> (1, 1, 1, N, 7) and an all-true mask."""
    a = torch.tensor([[x, y, math.cos(h), math.sin(h), v, LEN, WID] for x, y, h, v in agents], dtype=f64)
    return a.view(1, 1, 1, -1, 7), torch.ones(1, 1, 1, len(agents), dtype=torch.bool)


def gap_for(agents, av_x=0.0, av_speed=8.0) -> float:
    route = tuple(t.view(1, 1, 1, *t.shape) for t in straight_route())
    av = route_state(torch.tensor([av_x, 0.0, 0.0], dtype=f64).view(1, 1, 1, 3), *route)
    size = torch.tensor([[LEN, WID]], dtype=f64)
    return float(yield_gap(av, torch.tensor([[[av_speed]]], dtype=f64), size, route, *_agents(agents)))


def test_yields_to_a_crossing_car_that_gets_there_first():
    """A car 15 m to the right of the route at x = 30 m crossing it at 8 m/s reaches the route in ~1.7 s, the
    AV (8 m/s, 30 m away) in 3.75 s: the AV yields, its gap = 30 m - half its length - half the car's width -
    the expert's 1.5 m buffer (every point of the car's path lies at x = 30 m, 30 m along the route)."""
    want = 30.0 - LEN / 2 - WID / 2 - YIELD_BUFFER_M
    assert gap_for([(30.0, -15.0, math.pi / 2, 8.0)]) == pytest.approx(want, abs=1e-9)
    # from the left, heading -y, alike
    assert gap_for([(30.0, 15.0, -math.pi / 2, 8.0)]) == pytest.approx(want, abs=1e-9)


@pytest.mark.parametrize("agent, why", [
    ((30.0, -15.0, math.pi / 2, 2.0), "slower crossing car: it reaches the spot after the AV"),
    ((30.0, -90.0, math.pi / 2, 8.0), "crossing car beyond its 6 s reach"),
    ((-12.0, 0.0, 0.0, 14.0), "a faster follower in the AV's lane: car following, not a conflict"),
    ((20.0, 0.3, 0.0, 2.0), "a slow lead in the AV's lane: the lead's business"),
    ((30.0, 3.5, math.pi, 10.0), "oncoming in the next lane"),
    ((30.0, 5.0, math.pi / 2, 8.0), "a car leaving the route to the left"),
    ((-20.0, -15.0, math.pi / 2, 8.0), "crossing behind the AV"),
])
def test_no_yield(agent, why):
    assert gap_for([agent]) == _FAR, why


def test_the_nearest_conflict_of_those_it_yields_to():
    """Two crossing cars that both get there first: the gap is to the nearer spot; one the AV has priority
    over does not count."""
    near, far = (30.0, -15.0, math.pi / 2, 8.0), (50.0, -10.0, math.pi / 2, 8.0)
    late = (20.0, -15.0, math.pi / 2, 1.5)
    assert gap_for([far, late, near]) == pytest.approx(gap_for([near]), abs=1e-9)
    assert gap_for([far, late]) == pytest.approx(gap_for([far]), abs=1e-9)
    assert gap_for([far]) < _FAR


def test_a_batch_of_scenes_equals_each_alone():
    """Two scenes of different AVs (sizes, speeds) and agents in one batch, 2 samples each: each row equals the
    scene computed alone (broadcasting over the batch, sample and time axes)."""
    route = tuple(t.view(1, 1, 1, *t.shape) for t in straight_route())
    scenes = [((0.0, 8.0), (LEN, WID), [(30.0, -15.0, math.pi / 2, 8.0), (50.0, -10.0, math.pi / 2, 8.0)]),
              ((5.0, 3.0), (5.2, 2.1), [(40.0, 12.0, -math.pi / 2, 6.0), (-12.0, 0.0, 0.0, 14.0)])]

    def one(av_x, speeds, size, agents):
        pose = torch.tensor([[av_x, 0.0, 0.0], [av_x + 1.0, 0.2, 0.05]], dtype=f64).view(1, 2, 1, 3)
        av = route_state(pose, *route)
        a, m = _agents(agents)
        a[..., 5], a[..., 6] = size[0] - 0.3, size[1] - 0.1
        return yield_gap(av, torch.tensor(speeds, dtype=f64).view(1, 2, 1), torch.tensor([size], dtype=f64),
                         route, a, m), (pose, a, m)

    alone = [one(x, (v, v + 2.0), size, ag) for (x, v), size, ag in scenes]
    pose = torch.cat([p for _, (p, _, _) in alone])
    av = route_state(pose, *(t.expand(2, *t.shape[1:]) for t in route))
    speeds = torch.tensor([[v, v + 2.0] for (_, v), _, _ in scenes], dtype=f64).view(2, 2, 1)
    got = yield_gap(av, speeds, torch.tensor([s for _, s, _ in scenes], dtype=f64),
                    tuple(t.expand(2, *t.shape[1:]) for t in route), torch.cat([a for _, (_, a, _) in alone]),
                    torch.cat([m for _, (_, _, m) in alone]))
    assert got.shape == (2, 2, 1)
    torch.testing.assert_close(got, torch.cat([g for g, _ in alone]))
    assert (got < _FAR).any() and (got == _FAR).any()


def _drive_across(yield_prior: bool, steps: int = 240):
    """The longitudinal prior alone along a straight route (x axis) from x = 0 at 8 m/s, a car crossing at
    x = 30 m from 25 m to the right at 8 m/s (constant velocity, as log playback of a car that does not stop):
    the AV's and the car's boxes (shapely) per step."""
    route = tuple(t.view(1, 1, 1, *t.shape) for t in straight_route())
    no_light = torch.tensor([0.0, -50.0, 1.0, 0.0], dtype=f64).view(1, 1, 1, 1, 4)
    length, size = torch.tensor([LEN], dtype=f64), torch.tensor([[LEN, WID]], dtype=f64)
    x, v = 0.0, 8.0
    av_boxes, car_boxes = [], []
    for t in range(steps):
        cy = -25.0 + 8.0 * DT_S * t
        agents, mask = _agents([(30.0, cy, math.pi / 2, 8.0)])
        av = route_state(torch.tensor([x, 0.0, 0.0], dtype=f64).view(1, 1, 1, 3), *route)
        lead = lead_state(av, length, route, agents, mask, no_light, torch.ones(1, 1, 1, 1, dtype=torch.bool),
                          torch.zeros(1, 1, 1, 1, dtype=torch.bool))
        speed = torch.tensor([[[v]]], dtype=f64)
        conflict = yield_gap(av, speed, size, route, agents, mask) if yield_prior else None
        acc = float(idm_prior_accel(lead, speed, length, None, None, conflict))
        dx = max(v * DT_S + DT_S * DT_S * acc, 0.0)
        x, v = x + dx, dx / DT_S
        av_boxes.append(Polygon(box_corners(np.array([x, 0.0, LEN, WID, 0.0]))))
        car_boxes.append(Polygon(box_corners(np.array([30.0, cy + 8.0 * DT_S, LEN, WID, math.pi / 2]))))
    return av_boxes, car_boxes, x


def test_closed_loop_the_av_lets_the_crossing_car_pass_then_goes():
    """With the yield part the AV's box never touches the crossing car's (shapely) and it has driven past the
    crossing by the end; without it (the prior before) the same drive runs into the car: the test can fail."""
    av, car, x_end = _drive_across(True)
    assert min(a.distance(c) for a, c in zip(av, car, strict=True)) > 0.5
    assert x_end > 45.0
    av, car, _ = _drive_across(False)
    assert any(a.intersects(c) for a, c in zip(av, car, strict=True))



YIELD_TOWN, YIELD_SEED = "carla_Town03", 4     # the zero-head prior's rollout yields in the first AV's segment


def assert_prior_change_exports(town: str, seed: int, segment: int, before: dict, after: dict) -> None:
    """The zero-head prior policy (``tests.test_lead.sign_policy``) with the ``PolicyConfig`` fields ``before``
    and with ``after`` on the given segment of a real episode: ``after`` drives differently (> 0.5 m: the
    changed branch acts in this rollout), and its fused ONNX rollout equals its ``Policy.rollout``."""
    import dataclasses

    from core.data.episodes import EpisodeConfig, run_episode
    from core.features import FeatureConfig
    from core.maps import load_map
    from export.references import reference_rollout, runtime_inputs
    from tests.test_lead import assert_onnx_matches, sign_policy
    from training.batch import segment_example
    from training.model import Policy

    seg = run_episode(town, seed, EpisodeConfig(num_agents=24, num_steps=160, egos_per_window=2))[segment]
    base = sign_policy(zero_head=True)
    first, second = (Policy(dataclasses.replace(base.cfg, **change)).eval() for change in (before, after))
    first.load_state_dict(base.state_dict())
    second.load_state_dict(base.state_dict())
    feat = FeatureConfig(max_signs=8)
    horizon, samples = 90, 2
    inputs = runtime_inputs(segment_example(seg, load_map(town), horizon, feat))
    rng = np.random.default_rng(0)
    noise = (rng.gumbel(size=(samples, horizon, 8)).astype(np.float32), np.zeros((samples, horizon, 3), np.float32))
    ref = reference_rollout(second, **inputs, noise=noise)
    assert (ref.poses - reference_rollout(first, **inputs, noise=noise).poses).abs().max() > 0.5
    assert_onnx_matches(second, feat, inputs, noise, ref)


@pytest.mark.maps
def test_yield_prior_exports_with_parity_on_a_real_junction():
    """Town03 seed 4: the zero-head prior with the yield part drives differently from without it (> 0.5 m: the
    yield branch acts in this rollout), and the fused ONNX rollout equals Policy.rollout's."""
    assert_prior_change_exports(YIELD_TOWN, YIELD_SEED, 0, {}, {"yield_prior": True})
