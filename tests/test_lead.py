"""The lead features (``training.lead``): the car ahead on the route and the next red stop line against hand
geometry, a widened policy that computes what its source did, and the fused ONNX step's mirror."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from core.data.episodes import EpisodeConfig, run_episode
from core.maps import load_map
from core.scene import DT_S
from tests.test_lane_prior import GAIN, circle_route, prior_config, straight_route
from training.batch import collate, segment_example
from training.lead import lead_features, lead_state
from training.model import Policy
from training.route_frame import route_state

pytestmark = pytest.mark.usefixtures("torch_single_thread")
LEN = 4.5


def features(route, av_xyh, av_speed, agents, lights=None, red=None):
    """lead_features for one AV pose (x, y, heading) and agents [(x, y, heading, speed)]; lights [(x, y,
    heading)] with red flags."""
    xy, dirs, mask = (t.view(1, 1, 1, *t.shape) for t in route)
    pose = torch.tensor(av_xyh, dtype=torch.float64).view(1, 1, 1, 3)
    av = route_state(pose, xy, dirs, mask)
    a = torch.tensor([[x, y, math.cos(h), math.sin(h), v, LEN, 1.9] for x, y, h, v in agents],
                     dtype=torch.float64).view(1, 1, 1, -1, 7)
    lights = lights or [(0.0, -50.0, 0.0)]
    red = red if red is not None else [False] * len(lights)
    lt = torch.tensor([[x, y, math.cos(h), math.sin(h)] for x, y, h in lights], dtype=torch.float64)
    f64 = torch.float64
    st = lead_state(av, torch.tensor([LEN], dtype=f64), (xy, dirs, mask), a,
                    torch.ones(1, 1, 1, len(agents), dtype=torch.bool), lt.view(1, 1, 1, -1, 4),
                    torch.ones(1, 1, 1, len(lights), dtype=torch.bool), torch.tensor(red).view(1, 1, 1, -1))
    return lead_features(st, torch.tensor([[[av_speed]]], dtype=f64))[0, 0, 0]


def test_the_lead_is_the_nearest_car_ahead_in_the_routes_corridor():
    """Straight route along x: a car 20 m ahead in the lane (0.5 m off centre) is the lead over a farther one,
    a car in the next lane (3.5 m), one behind and one facing the other way; gap = centre distance minus
    half of both lengths. A red stop line 30 m ahead on the route counts, a green one or one off the route
    does not."""
    agents = [(40.0, 0.0, 0.0, 8.0), (20.0, 0.5, 0.0, 5.0), (10.0, 3.5, 0.0, 9.0), (-10.0, 0.0, 0.0, 9.0),
              (15.0, 0.2, math.pi, 9.0)]
    f = features(straight_route(), (0.0, 0.0, 0.0), 10.0, agents, [(30.0, 0.0, 0.0), (12.0, 3.5, 0.0)],
                 [True, True])
    torch.testing.assert_close(f, torch.tensor([1.0, math.tanh((20.0 - LEN) / 20.0), 0.5, -0.5, 1.0,
                                                math.tanh(30.0 / 20.0)], dtype=torch.float64))
    none = features(straight_route(), (0.0, 0.0, 0.0), 10.0, agents[2:4], [(30.0, 0.0, 0.0)], [False])
    torch.testing.assert_close(none, torch.tensor([0.0, 1.0, 0.0, 0.0, 0.0, 1.0], dtype=torch.float64))


@pytest.mark.parametrize("turn", [1.0, -1.0])
def test_on_a_curve_the_gap_is_measured_along_the_route(turn):
    """Circle of radius 25 m: a car 24 m ahead along the arc is the lead at a gap of 24 m minus the lengths
    (within 0.2 m: the route's 4 m chords); a car as far straight ahead, off the curving lane, is not."""
    r, arc = 25.0, 24.0
    phi = arc / r
    on_arc = (r * math.sin(phi), turn * (r - r * math.cos(phi)), turn * phi, 6.0)
    f = features(circle_route(r, turn), (0.0, 0.0, 0.0), 10.0, [on_arc])
    assert f[0] == 1.0 and abs(20.0 * math.atanh(float(f[1])) - (arc - LEN)) < 0.2
    assert abs(float(f[2]) - 0.6) < 1e-3
    off = features(circle_route(r, turn), (0.0, 0.0, 0.0), 10.0, [(arc, 0.0, 0.0, 6.0)])
    assert off[0] == 0.0


def test_a_widened_policy_computes_what_its_source_did():
    """--init-from a policy without the lead features: the new input columns start at zero, so the rollout
    equals the source's to rounding; a layer that does not fit is refused."""
    from core.errors import PlannerError
    from tests.test_export import TINY_POLICY
    from training.gmm import draw_noise
    from training.losses import policy_rollout
    from training.train import load_widened

    segs = run_episode("synthetic_grid", 3, EpisodeConfig(num_agents=12, num_steps=160, egos_per_window=2))
    b = collate([segment_example(s, load_map("synthetic_grid"), 20) for s in segs]).to(torch.float64)
    torch.manual_seed(0)
    source = Policy(prior_config(TINY_POLICY)).double()
    cfg = prior_config(TINY_POLICY)
    wide = Policy(dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, lead_features=True))).double()
    load_widened(wide, source.state_dict())
    noise = draw_noise((2, 2, 20), 8, torch.Generator().manual_seed(1), torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(policy_rollout(wide, b, noise).poses, policy_rollout(source, b, noise).poses)
    with pytest.raises(PlannerError, match="does not fit"):
        load_widened(source, wide.state_dict())


@pytest.mark.parametrize("prior", ["lane", "none", "lane+idm", "lane+idm+curve"])
def test_lead_feature_policy_exports_with_parity(prior):
    """The fused ONNX step mirrors the lead features (the car ahead on the route, the next red stop line) on
    a real synthetic-grid scene where both occur: rollout poses, actions and log-probs equal Policy.rollout's,
    with and without the lane prior, with the longitudinal (IDM) prior on top of it, and with its curve
    speed (where a turning AV's desired speed falls below the limit)."""
    from core.features import FeatureConfig
    from export.onnx_export import PACKED_INPUTS, export_graphs
    from export.references import reference_rollout, runtime_inputs
    from tests.test_export import TINY_POLICY, run_onnx

    torch.manual_seed(4)
    cfg = prior_config(TINY_POLICY)
    cfg = dataclasses.replace(cfg, lane_prior_gain=GAIN if prior != "none" else 0.0, idm_prior="idm" in prior,
                              curve_prior="curve" in prior,
                              encoder=dataclasses.replace(cfg.encoder, lead_features=True))
    policy = Policy(cfg).eval()
    with torch.no_grad():
        policy.head.weight.mul_(5.0)
        policy.encoder.ego.dense1.weight[:, -6:].mul_(20.0)        # make the lead columns matter
    # seed 3: one AV follows a car for the whole segment, both meet red lights
    segs = run_episode("synthetic_grid", 3, EpisodeConfig(num_agents=12, num_steps=160, egos_per_window=2))
    horizon, samples = 40, 4
    examples = [segment_example(s, load_map("synthetic_grid"), horizon) for s in segs]
    # at the current step (where the rollout starts) one AV has a lead, and red lights occur
    b = collate(examples)
    cache = policy.encode_static(b.static)
    dyn = policy.encode_dynamic(cache, b.steps)
    pose, motion = b.expert.pose.unsqueeze(1), b.expert.motion.unsqueeze(1)
    f = lead_features(policy.encoder.lead_state(cache, dyn, route_state(pose, *cache.route_points), b.expert.size),
                      motion[..., 0] / DT_S)
    assert f[:, 0, b.history - 1, 0].any() and f[..., 4].any()
    if policy.cfg.curve_prior:
        from training.lead import IDM_DESIRED_SPEED_MPS, curve_speed
        v0 = curve_speed(route_state(pose, *cache.route_points), b.expert.size[:, 0], cache.route_points)
        assert float(v0.min()) < 0.7 * IDM_DESIRED_SPEED_MPS
    model = export_graphs(policy, FeatureConfig(), step="fused").model
    rng = np.random.default_rng(0)
    for example in examples:
        inputs = runtime_inputs(example)
        noise = (rng.gumbel(size=(samples, horizon, 8)).astype(np.float32),
                 rng.standard_normal((samples, horizon, 3)).astype(np.float32))
        x = {k: torch.as_tensor(getattr(inputs["packed"], k)) for k in PACKED_INPUTS}
        x.update({k: torch.as_tensor(inputs[k]) for k in ("agents_future", "agents_future_mask", "light_states")})
        x.update(gumbel=torch.as_tensor(noise[0]), normal=torch.as_tensor(noise[1]))
        out = run_onnx(model, x)
        ref = reference_rollout(policy, **inputs, noise=noise)
        np.testing.assert_allclose(out["poses"], ref.poses[0].numpy(), atol=1e-4, rtol=0)
        np.testing.assert_allclose(out["actions"], ref.actions[0].numpy(), atol=1e-5, rtol=0)
        np.testing.assert_allclose(out["log_probs"], ref.log_probs[0].numpy(), atol=1e-3, rtol=1e-4)


def test_idm_prior_is_the_experts_idm_at_the_middle_parameters():
    """``training.lead.idm_accel`` against the scripted expert's numpy IDM (``core.sim.driver.idm_accel``)
    with every parameter at the prior's value, over speeds, gaps (free road included) and approach rates."""
    from core.sim.driver import DriverParams
    from core.sim.driver import idm_accel as expert_idm
    from training.lead import (
        IDM_ACCEL_MPS2,
        IDM_DECEL_MPS2,
        IDM_DESIRED_SPEED_MPS,
        IDM_HEADWAY_S,
        IDM_MIN_GAP_M,
        idm_accel,
    )
    v, gap, dv = np.meshgrid(np.linspace(0, 16, 9), [0.5, 3.0, 10.0, 40.0, np.inf], np.linspace(-5, 8, 6))
    one = np.ones(v.size)
    p = DriverParams(speed_factor=one, headway_s=IDM_HEADWAY_S * one, min_gap_m=IDM_MIN_GAP_M * one,
                     accel_mps2=IDM_ACCEL_MPS2 * one, decel_mps2=IDM_DECEL_MPS2 * one, lat_accel_mps2=one,
                     yellow_decel_mps2=one)
    want = expert_idm(v.ravel(), IDM_DESIRED_SPEED_MPS, gap.ravel(), dv.ravel(), p)
    got = idm_accel(*(torch.as_tensor(np.where(np.isinf(a), 1e4, a).ravel()) for a in (v, gap, dv)))
    finite = np.isfinite(gap.ravel())
    np.testing.assert_allclose(got.numpy()[finite], want[finite], rtol=1e-9, atol=1e-9)
    # the prior's free road is the lead state's "none" gap of 1e4 m: an interaction term below 1e-4 m/s^2
    np.testing.assert_allclose(got.numpy()[~finite], want[~finite], rtol=0, atol=1e-4)


def _idm_drive(route, agents, lights, red, v0: float, steps: int = 300):
    """The longitudinal prior alone in closed loop along a straight route (x axis) from x = 0 at v0 m/s:
    (x of the AV centre per step, speed per step). agents: static [(x, y, heading, speed)]."""
    from training.lead import idm_prior_accel
    xy, dirs, mask = (t.view(1, 1, 1, *t.shape) for t in route)
    f64 = torch.float64
    a = torch.tensor([[x, y, math.cos(h), math.sin(h), v, LEN, 1.9] for x, y, h, v in agents],
                     dtype=f64).view(1, 1, 1, -1, 7)
    lt = torch.tensor([[x, y, math.cos(h), math.sin(h)] for x, y, h in lights], dtype=f64).view(1, 1, 1, -1, 4)
    x, v, xs, vs = 0.0, v0, [], []
    for _ in range(steps):
        pose = torch.tensor([x, 0.0, 0.0], dtype=f64).view(1, 1, 1, 3)
        st = lead_state(route_state(pose, xy, dirs, mask), torch.tensor([LEN], dtype=f64), (xy, dirs, mask), a,
                        torch.ones(1, 1, 1, a.shape[3], dtype=torch.bool), lt,
                        torch.ones(1, 1, 1, lt.shape[3], dtype=torch.bool), torch.tensor(red).view(1, 1, 1, -1))
        acc = float(idm_prior_accel(st, torch.tensor([[[v]]], dtype=f64), torch.tensor([LEN], dtype=f64)))
        dx = max(v * DT_S + DT_S * DT_S * acc, 0.0)          # the policy's delta dynamics along x
        x, v = x + dx, dx / DT_S
        xs.append(x)
        vs.append(v)
    return np.array(xs), np.array(vs)


def test_idm_prior_stops_behind_a_stopped_car_and_at_a_red_stop_line():
    """Closed loop from 10 m/s: behind a car standing 45 m ahead the AV stops at about IDM's minimum gap
    (bumper to bumper) without touching it; at a red stop line 45 m ahead its front bumper stops at most
    0.5 m short of the line (the expert's IDM target), never past it; on a free road it speeds up to the
    desired speed."""
    from training.lead import IDM_DESIRED_SPEED_MPS, IDM_MIN_GAP_M
    far_light = [(0.0, -50.0, 0.0)]
    xs, vs = _idm_drive(straight_route(), [(45.0, 0.0, 0.0, 0.0)], far_light, [False], 10.0)
    gaps = 45.0 - xs - LEN
    assert gaps.min() > IDM_MIN_GAP_M - 0.3 and gaps[-1] < IDM_MIN_GAP_M + 0.3 and vs[-1] < 0.05
    xs, vs = _idm_drive(straight_route(), [(-30.0, 0.0, 0.0, 0.0)], [(45.0, 0.0, 0.0)], [True], 10.0)
    front = xs + LEN / 2
    assert front.max() <= 45.0 and front[-1] > 44.0 and vs[-1] < 0.05
    _, vs = _idm_drive(straight_route(), [(-30.0, 0.0, 0.0, 0.0)], far_light, [False], 5.0)
    assert abs(vs[-1] - IDM_DESIRED_SPEED_MPS) < 0.6 and np.all(np.diff(vs) > -1e-9)


def test_reset_dx_residual_makes_every_components_dx_the_longitudinal_prior():
    """``--init-from`` a policy without the longitudinal prior into one with it zeroes the head's dx outputs
    (``training.train.reset_dx_residual``): every component's mean dx is then the prior's dx, IDM on the
    scene, while the lateral means keep what the source learned."""
    from tests.test_export import TINY_POLICY
    from training.lead import idm_prior_accel
    from training.train import reset_dx_residual
    torch.manual_seed(0)
    cfg = prior_config(TINY_POLICY)
    cfg = dataclasses.replace(cfg, idm_prior=True, encoder=dataclasses.replace(cfg.encoder, lead_features=True))
    policy = Policy(cfg).eval()
    segs = run_episode("synthetic_grid", 3, EpisodeConfig(num_agents=12, num_steps=160, egos_per_window=2))
    b = collate([segment_example(s, load_map("synthetic_grid"), 20) for s in segs])
    with torch.no_grad():
        cache = policy.encode_static(b.static)
        dyn = policy.encode_dynamic(cache, b.steps)
        before = policy.teacher_forced(cache, dyn, b.expert).means
        reset_dx_residual(policy)
        after = policy.teacher_forced(cache, dyn, b.expert).means
        pose, motion = b.expert.pose.unsqueeze(1), b.expert.motion.unsqueeze(1)
        st = route_state(pose, *cache.route_points)
        lead = policy.encoder.lead_state(cache, dyn, st, b.expert.size)
        dx = (motion[..., 0] + DT_S ** 2 * idm_prior_accel(lead, motion[..., 0] / DT_S, b.expert.size[:, 0]))
        want = (st.valid * dx.clamp(min=0.0) + (1 - st.valid) * motion[..., 0])[:, 0]
    torch.testing.assert_close(after[..., 0], want[..., None].expand_as(after[..., 0]))
    assert (before[..., 0] - after[..., 0]).abs().max() > 1e-4          # the source's head did move dx
    torch.testing.assert_close(after[..., 1:], before[..., 1:])


def _sign_drive(route, signs, v0: float, steps: int = 400):
    """The longitudinal prior alone in closed loop along a straight route (x axis) from x = 0 at v0 m/s with
    stop or yield signs [(x, y, heading)] and no other car or light: (AV centre x, speed) per step."""
    from training.lead import idm_prior_accel, initial_sign_state, sign_lines, sign_scan
    xy, dirs, mask = (t.view(1, 1, 1, *t.shape) for t in route)
    f64 = torch.float64
    st_signs = torch.tensor([[x, y, math.cos(h), math.sin(h)] for x, y, h in signs], dtype=f64).view(1, 1, 1, -1, 4)
    no_car = torch.zeros(1, 1, 1, 1, 7, dtype=f64)
    far_light = torch.tensor([0.0, -50.0, 1.0, 0.0], dtype=f64).view(1, 1, 1, 1, 4)
    length = torch.tensor([LEN], dtype=f64)
    x, v, xs, vs = 0.0, v0, [], []
    state = initial_sign_state(torch.zeros(1, 1, dtype=f64))
    for _ in range(steps):
        av = route_state(torch.tensor([x, 0.0, 0.0], dtype=f64).view(1, 1, 1, 3), xy, dirs, mask)
        lead = lead_state(av, length, (xy, dirs, mask), no_car, torch.zeros(1, 1, 1, 1, dtype=torch.bool), far_light,
                          torch.ones(1, 1, 1, 1, dtype=torch.bool), torch.zeros(1, 1, 1, 1, dtype=torch.bool))
        speed = torch.tensor([[[v]]], dtype=f64)
        lines = sign_lines(av, length, (xy, dirs, mask), st_signs,
                           torch.ones(1, 1, 1, st_signs.shape[3], dtype=torch.bool))
        gap, state = sign_scan(lines, speed, state)
        acc = float(idm_prior_accel(lead, speed, length, gap))
        dx = max(v * DT_S + DT_S * DT_S * acc, 0.0)
        x, v = x + dx, dx / DT_S
        xs.append(x)
        vs.append(v)
    return np.array(xs), np.array(vs)


def test_sign_prior_stops_at_each_stop_sign_stands_a_second_and_goes():
    """The expert's stop-wait-go (``core.sim.world``): from 10 m/s toward stop signs 45 m and 110 m ahead
    on the route, the AV's front bumper stops within 2 m short of each line and never past it while it has
    not stood still (< 0.1 m/s) for 1 s there, then drives on past it; a sign facing the other way and one
    in the next lane (3.5 m off the route) are no obstacle."""
    from training.lead import STILL_MPS
    xs, vs = _sign_drive(straight_route(), [(45.0, 0.0, 0.0), (110.0, 0.0, 0.0)], 10.0, steps=600)
    front = xs + LEN / 2
    for line in (45.0, 110.0):
        before = front <= line
        crossed = int(np.argmax(~before))
        assert not before.all(), f"never passed the sign at {line} m"
        still = (vs[:crossed] < STILL_MPS) & (front[:crossed] > line - 2.0)
        assert still.sum() * DT_S >= 1.0 - 1e-9, f"stood {still.sum() * DT_S:.2f} s at {line} m"
        assert front[:crossed].max() <= line + 1e-6
    xs, vs = _sign_drive(straight_route(), [(45.0, 0.0, math.pi), (45.0, 3.5, 0.0)], 10.0, steps=150)
    assert vs.min() > 9.0 and xs[-1] > 60.0


SIGN_TOWN, SIGN_SEED = "carla_Town07", 6      # the expert's first AV stops at a stop sign 16.6 m ahead


@pytest.fixture(scope="module")
def stop_sign_segment():
    return run_episode(SIGN_TOWN, SIGN_SEED, EpisodeConfig(num_agents=6, num_steps=160, egos_per_window=2))[0]


def sign_policy(zero_head: bool) -> Policy:
    from tests.test_export import TINY_POLICY
    cfg = prior_config(TINY_POLICY)
    cfg = dataclasses.replace(cfg, idm_prior=True, sign_prior=True,
                              encoder=dataclasses.replace(cfg.encoder, lead_features=True))
    torch.manual_seed(0)
    policy = Policy(cfg).eval()
    if zero_head:
        with torch.no_grad():
            policy.head.weight.zero_()
            policy.head.bias.zero_()
    return policy


@pytest.mark.maps
def test_packed_signs_sit_on_their_lanes_and_the_routes_come_first(stop_sign_segment):
    """Each packed sign point lies on the centreline of a lane its stop line controls, facing along it
    (shapely distance to the raw lanelet centreline); the sign on the AV's route is first; without
    ``max_signs`` nothing is packed."""
    from shapely.geometry import LineString, Point

    from core.features import FeatureConfig, from_frame, pack_segment
    road_map = load_map(SIGN_TOWN)
    packed = pack_segment(stop_sign_segment, road_map, FeatureConfig(max_signs=8))
    assert packed.signs_mask.sum() >= 2
    lanes = [(lid, ls) for sl in road_map.stop_lines if sl.kind != "traffic_light"
             for lid, ls in zip(sl.lane_ids, sl.lane_s_m, strict=True)]
    for row in packed.signs[packed.signs_mask]:
        xy = from_frame(row[:2].astype(np.float64), packed.frame)
        heading = math.atan2(row[3], row[2]) + packed.frame[2]
        near = [(LineString(road_map.lanes[lid].centerline).distance(Point(xy)), lid, ls) for lid, ls in lanes]
        d, lid, ls = min(near)
        line = LineString(road_map.lanes[lid].centerline)
        assert d < 1e-3 and abs(line.project(Point(xy)) - ls) < 0.05
        a, b = line.interpolate(max(ls - 0.5, 0.0)), line.interpolate(ls + 0.5)
        assert math.cos(math.atan2(b.y - a.y, b.x - a.x) - heading) > 0.999
    first = packed.signs[0]
    assert abs(first[1]) < 0.5 and 10.0 < first[0] < 25.0          # on the route, ahead (scene frame: x along)
    assert pack_segment(stop_sign_segment, road_map, FeatureConfig()).signs.shape == (0, 4)


@pytest.mark.maps
def test_teacher_forced_sign_prior_equals_stepping_along_the_expert(stop_sign_segment):
    """BC's teacher-forced pass (the stop-wait-go scanned over the whole track at once) gives the same mixture
    at every future step as ``warm_up`` + ``step`` along the expert's own poses (the sign state carried in
    the policy state), over 8 s in which the expert stops at the sign and the sign state changes."""
    from core.features import FeatureConfig

    policy = sign_policy(zero_head=False)
    horizon = 120
    b = collate([segment_example(stop_sign_segment, load_map(SIGN_TOWN), horizon, FeatureConfig(max_signs=8))])
    h = b.history
    with torch.no_grad():
        cache = policy.encode_static(b.static)
        dyn = policy.encode_dynamic(cache, b.steps)
        tf = policy.teacher_forced(cache, dyn, b.expert)
        state = policy.warm_up(cache, dyn.steps(0, h - 1), b.history_track.steps(0, h - 1))
        waits = []
        for k in range(horizon):
            t = h - 1 + k
            gmm, state = policy.step(cache, dyn.steps(t, t + 1), b.expert.pose[:, t:t + 1], b.expert.motion[:, t:t + 1],
                                     b.expert.size, state)
            torch.testing.assert_close(gmm.means[:, 0], tf.means[:, t], rtol=1e-4, atol=1e-5)
            waits.append(float(state[0, 0, -2]))
    assert max(waits) >= 0.5                       # the expert stood still at the sign within the horizon


def assert_onnx_matches(policy: Policy, feat, inputs: dict, noise, ref) -> None:
    """The fused ONNX rollout of ``policy`` on ``runtime_inputs`` and noise equals ``ref`` (its torch
    ``reference_rollout``): poses to 1 mm, actions to 1e-5."""
    from export.onnx_export import export_graphs, model_inputs, prepare_inputs
    from tests.test_export import run_onnx

    packed = inputs["packed"]
    x = {k: torch.as_tensor(getattr(packed, k)) for k in prepare_inputs(policy) if hasattr(packed, k)}
    x.update({k: torch.as_tensor(inputs[k]) for k in ("agents_future", "agents_future_mask", "light_states")})
    x.update(gumbel=torch.as_tensor(noise[0]), normal=torch.as_tensor(noise[1]))
    out = run_onnx(export_graphs(policy, feat, step="fused").model, x, model_inputs(policy))
    np.testing.assert_allclose(out["poses"], ref.poses[0].numpy(), atol=1e-3, rtol=0)
    np.testing.assert_allclose(out["actions"], ref.actions[0].numpy(), atol=1e-5, rtol=0)


@pytest.mark.maps
def test_sign_prior_exports_with_parity_on_a_real_stop_sign(stop_sign_segment):
    """Town07, an expert approaching a stop sign 16.6 m ahead at 6.9 m/s (seed 6): the sign prior alone (a
    zero head, no Gaussian noise) stops at the line, stands 1 s and drives on within 8 s, and the fused ONNX
    rollout (the sign state carried in the Loop after the GRU's) equals Policy.rollout's."""
    from core.features import FeatureConfig
    from export.references import reference_rollout, runtime_inputs
    from training.lead import STILL_MPS

    policy = sign_policy(zero_head=True)
    feat = FeatureConfig(max_signs=8)
    horizon, samples = 120, 2
    inputs = runtime_inputs(segment_example(stop_sign_segment, load_map(SIGN_TOWN), horizon, feat))
    rng = np.random.default_rng(0)
    noise = (rng.gumbel(size=(samples, horizon, 8)).astype(np.float32), np.zeros((samples, horizon, 3), np.float32))
    ref = reference_rollout(policy, **inputs, noise=noise)
    speed = ref.motions[0, :, 1:, 0].numpy() / DT_S                                         # (S, T)
    for v in speed:
        still = np.flatnonzero(v < STILL_MPS)
        assert len(still) >= round(1.0 / DT_S), "never stood 1 s at the sign"
        assert v[still[-1]:].max() > 0.5, "did not drive on after the stop"
    assert_onnx_matches(policy, feat, inputs, noise, ref)


def _bend_route(radius: float = 15.0, straight: float = 48.0, step: float = 4.0, n: int = 40):
    """Route points every ``step`` m: ``straight`` m along x, a 90-degree left arc of ``radius``, then straight
    along y; and the position / heading / curvature at arc length s (numpy)."""
    arc = math.pi / 2 * radius

    def at(s: float):
        if s <= straight:
            return (s, 0.0), 0.0, 0.0
        if s <= straight + arc:
            a = (s - straight) / radius
            return (straight + radius * math.sin(a), radius - radius * math.cos(a)), a, 1.0 / radius
        return (straight + radius, radius + s - straight - arc), math.pi / 2, 0.0

    pts = [at(-8.0 + i * step) for i in range(n)]
    xy = torch.tensor([p[0] for p in pts], dtype=torch.float64)
    dirs = torch.tensor([[math.cos(p[1]), math.sin(p[1])] for p in pts], dtype=torch.float64)
    return (xy, dirs, torch.ones(n, dtype=torch.bool)), at


def test_curve_prior_slows_for_a_bend_to_the_experts_lateral_acceleration():
    """From 12.5 m/s on a straight toward a 15 m radius bend (no car, no light): with the curve speed the
    prior (driven along the route) takes the bend at 4.4 m/s^2 of lateral acceleration (IDM follows a falling
    desired speed with a lag, the expert's IDM alike; verification allows 6) braking at most 3.2 m/s^2 before
    it; with the towns' fixed desired speed it takes it at 11 m/s^2."""
    from training.lead import curve_speed, idm_prior_accel
    route, at = _bend_route()
    xy, dirs, mask = (t.view(1, 1, 1, *t.shape) for t in route)
    f64 = torch.float64
    length = torch.tensor([LEN], dtype=f64)
    no_car = torch.zeros(1, 1, 1, 1, 7, dtype=f64)
    far_light = torch.tensor([0.0, -50.0, 1.0, 0.0], dtype=f64).view(1, 1, 1, 1, 4)
    results = {}
    for curve in (True, False):
        s, v, lat, acc = 0.0, 12.5, [], []
        for _ in range(120):
            (x, y), h, k = at(s)
            av = route_state(torch.tensor([x, y, h], dtype=f64).view(1, 1, 1, 3), xy, dirs, mask)
            lead = lead_state(av, length, (xy, dirs, mask), no_car, torch.zeros(1, 1, 1, 1, dtype=torch.bool),
                              far_light, torch.ones(1, 1, 1, 1, dtype=torch.bool),
                              torch.zeros(1, 1, 1, 1, dtype=torch.bool))
            speed = torch.tensor([[[v]]], dtype=f64)
            v0 = curve_speed(av, length, (xy, dirs, mask)) if curve else None
            a = float(idm_prior_accel(lead, speed, length, None, v0))
            v = max(v + DT_S * a, 0.0)
            s += v * DT_S
            lat.append(v * v * k)
            acc.append(a)
        results[curve] = (max(lat), min(acc))
    assert results[True][0] <= 5.0 and results[True][1] >= -3.5
    assert results[False][0] > 9.0
