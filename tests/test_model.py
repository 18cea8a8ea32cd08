"""Policy / discriminator / GMM / data adapter (training/, torch); the losses: tests/test_losses.py."""

from __future__ import annotations

import math
from dataclasses import fields, replace

import numpy as np
import pytest
import torch
from torch.distributions import Categorical, Independent, MixtureSameFamily, Normal

from core.data.episodes import EpisodeConfig, run_episode
from core.features import FeatureConfig, pack_segment
from core.maps import load_map
from core.scene import CURRENT_STEP
from training.batch import SceneBatch, collate, segment_example
from training.encoder import EncoderConfig, frame_matrix, phi_features, psi_features
from training.gmm import GaussianMixture, draw_noise
from training.inputs import AVTrack, StaticInputs, StepInputs, av_track_from_packed, delta_actions, delta_step
from training.losses import discriminator_logits, policy_rollout
from training.model import Discriminator, DiscriminatorConfig, Policy, PolicyConfig, with_route

HORIZON = 12
TINY_ENCODER = EncoderConfig(embed_dim=16, group_hidden=16, latent_dim=24, num_latents=2, heads=2, head_dim=6)
TINY_POLICY = PolicyConfig(encoder=TINY_ENCODER, gru_hidden=24)
TINY_DISC = DiscriminatorConfig(encoder=replace(TINY_ENCODER, heads=1, head_dim=12, ego_motion="speed"), hidden=16)


pytestmark = pytest.mark.usefixtures("torch_single_thread")


@pytest.fixture(scope="module")
def road_map():
    return load_map("synthetic_grid")


def model_segments():
    # seed 1: two AVs with other agents near, one turning (pi/2) through an intersection, lights changing
    segs = run_episode("synthetic_grid", 1, EpisodeConfig(num_agents=12, num_steps=160, egos_per_window=2))
    assert len(segs) == 2
    return segs


@pytest.fixture(scope="module")
def segments():
    return model_segments()


@pytest.fixture(scope="module")
def batch(segments, road_map) -> SceneBatch:
    return collate([segment_example(s, road_map, HORIZON) for s in segments])


def tiny_models(dtype=torch.float32, seed=0):
    torch.manual_seed(seed)
    return Policy(TINY_POLICY).to(dtype), Discriminator(TINY_DISC).to(dtype)


# ---------------------------------------------------------------------------------------------- GMM


def random_gmm(shape=(5, 4), k=8, seed=0, dtype=torch.float64) -> GaussianMixture:
    g = torch.Generator().manual_seed(seed)
    return GaussianMixture(torch.randn(*shape, k, generator=g, dtype=dtype),
                           torch.randn(*shape, k, 3, generator=g, dtype=dtype),
                           0.5 * torch.randn(*shape, k, 3, generator=g, dtype=dtype))


def test_gmm_log_prob_matches_torch_distributions():
    gmm = random_gmm()
    ref = MixtureSameFamily(Categorical(logits=gmm.logits),
                            Independent(Normal(gmm.means, torch.exp(gmm.log_scales)), 1))
    a = torch.randn(5, 4, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 2
    torch.testing.assert_close(gmm.log_prob(a), ref.log_prob(a), rtol=1e-12, atol=1e-12)
    a32 = a.float()
    gmm32 = GaussianMixture(gmm.logits.float(), gmm.means.float(), gmm.log_scales.float())
    torch.testing.assert_close(gmm32.log_prob(a32), ref.log_prob(a).float(), rtol=1e-5, atol=1e-5)


def test_gmm_sample_is_the_chosen_component_and_reproducible():
    gmm = random_gmm()
    gumbel, normal = draw_noise((5, 4), 8, torch.Generator().manual_seed(3), dtype=torch.float64)
    a = gmm.sample(gumbel, normal)
    k = (gmm.logits + gumbel).argmax(-1)
    pick = lambda t: torch.gather(t, -2, k[..., None, None].expand(5, 4, 1, 3)).squeeze(-2)  # noqa: E731
    torch.testing.assert_close(a, pick(gmm.means) + pick(torch.exp(gmm.log_scales)) * normal)
    assert torch.equal(a, gmm.sample(gumbel, normal))
    # Gumbel-max draws components with the mixture weights
    g1 = GaussianMixture(gmm.logits[0, 0], gmm.means[0, 0], gmm.log_scales[0, 0])
    gum, _ = draw_noise((20000,), 8, torch.Generator().manual_seed(4), dtype=torch.float64)
    freq = torch.bincount((g1.logits + gum).argmax(-1), minlength=8).double() / 20000
    torch.testing.assert_close(freq, torch.softmax(g1.logits, -1), atol=0.015, rtol=0)


def test_gmm_sample_gradients_reach_means_scales_and_logits():
    gmm = random_gmm(shape=(6,), seed=5)
    params = [t.clone().requires_grad_(True) for t in (gmm.logits, gmm.means, gmm.log_scales)]
    gumbel, normal = draw_noise((6,), 8, torch.Generator().manual_seed(6), dtype=torch.float64)
    a = GaussianMixture(*params).sample(gumbel, normal, tau=1.0)
    (a.square().sum() + a.sum()).backward()
    for name, p in zip(("logits", "means", "log_scales"), params, strict=True):
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    # without straight-through the choice is exact and carries no gradient
    params = [t.clone().requires_grad_(True) for t in (gmm.logits, gmm.means, gmm.log_scales)]
    GaussianMixture(*params).sample(gumbel, normal, straight_through=False).sum().backward()
    assert params[0].grad is None or params[0].grad.abs().sum() == 0


# ------------------------------------------------------------------------------- geometry / dynamics


def test_frame_matrix_maps_scene_monomials_to_av_frame_features():
    g = torch.Generator().manual_seed(0)
    xy = torch.randn(7, 2, generator=g, dtype=torch.float64) * 3
    dirs = torch.randn(7, 2, 2, generator=g, dtype=torch.float64)
    pose = torch.tensor([1.3, -0.7, 2.1], dtype=torch.float64)
    direct = phi_features(xy, dirs, pose[None])
    via_m = psi_features(xy, dirs) @ frame_matrix(pose, num_dirs=2).T
    torch.testing.assert_close(via_m, direct, rtol=1e-12, atol=1e-12)
    # the AV frame: a point straight ahead of the pose lands on +x
    ahead = pose[:2] + 2.0 * torch.stack([torch.cos(pose[2]), torch.sin(pose[2])])
    u = phi_features(ahead[None], dirs[:1], pose[None])[0, :2]
    torch.testing.assert_close(u, torch.tensor([2.0, 0.0], dtype=torch.float64))


def test_delta_dynamics_reproduce_the_expert_track(batch):
    pose = batch.expert.pose.double()
    acts = delta_actions(pose)
    rebuilt = [pose[:, 0]]
    for t in range(acts.shape[1]):
        rebuilt.append(delta_step(rebuilt[-1], acts[:, t]))
    rebuilt = torch.stack(rebuilt, 1)
    torch.testing.assert_close(rebuilt[..., :2], pose[..., :2], rtol=0, atol=1e-9)
    dh = rebuilt[..., 2] - pose[..., 2]
    torch.testing.assert_close(torch.sin(dh), torch.zeros_like(dh), rtol=0, atol=1e-9)
    # float32 batch actions are the float64 ones, cast
    torch.testing.assert_close(batch.expert_actions.double(), acts, rtol=0, atol=1e-6)
    assert batch.expert_future_states.shape == (2, HORIZON + 1, 3)
    torch.testing.assert_close(batch.expert_future_states[:, 0], torch.zeros(2, 3), rtol=0, atol=1e-5)


def test_batch_agrees_with_the_packed_features(batch, segments, road_map):
    h = FeatureConfig().history
    assert batch.steps.agents.shape == (2, h + HORIZON, 16, 7) and batch.history == h
    torch.testing.assert_close(batch.steps.agents[:, :h], batch_packed_agents(segments, road_map), rtol=0, atol=1e-4)
    assert batch.steps.agents_mask[:, h:].any()                      # logged futures of the packed agents
    # light states at the current step equal the packed one-hot
    cur = batch.current
    torch.testing.assert_close(batch.steps.light_states[:, cur] * batch.static.lights_mask[..., None],
                               batch.static.lights[..., 4:])
    # per-step light states of the packed lights, checked against core's own packing: pack the segment at
    # CURRENT_STEP with step t's light states put in the current column
    examples = [(seg, segment_example(seg, road_map, 135)) for seg in segments]
    changing = [(seg, ex) for seg, ex in examples if (np.diff(ex.light_states, axis=0) != 0).any()]
    assert changing, "no packed light changes state in the test segments"
    seg, ex = changing[0]
    for t in range(0, len(ex.light_states), 9):
        states = seg.light_states.copy()
        states[:, CURRENT_STEP] = seg.light_states[:, CURRENT_STEP - h + 1 + t]
        p = pack_segment(replace(seg, light_states=states), road_map, FeatureConfig(), CURRENT_STEP)
        assert np.array_equal(np.where(p.lights_mask, p.lights[:, 4:].argmax(1), 0), ex.light_states[t]), t
    # the serving-side track from the packed history equals the batch's expert history
    track = av_track_from_packed(batch.ego, batch.ego_mask)
    torch.testing.assert_close(track.pose, batch.expert.pose[:, :h], rtol=0, atol=1e-4)
    torch.testing.assert_close(track.motion[:, 1:], batch.expert.motion[:, 1:h], rtol=0, atol=1e-4)
    torch.testing.assert_close(track.size, batch.expert.size)


def batch_packed_agents(segments, road_map):
    packed = [pack_segment(s, road_map, FeatureConfig(), CURRENT_STEP) for s in segments]
    return torch.as_tensor(np.stack([p.agents.transpose(1, 0, 2) for p in packed]))


# ---------------------------------------------------------------------------------- invariance etc.


def rigid(batch: SceneBatch, angle: float, shift: tuple[float, float]) -> SceneBatch:
    """The same scene with its scene frame moved: every position rotated by ``angle`` and shifted, every
    direction rotated, every heading + angle. AV-frame quantities (motions, actions) are unchanged."""
    c, s = math.cos(angle), math.sin(angle)
    sx, sy = shift

    def pts(t, i=0):
        x, y = t[..., i], t[..., i + 1]
        t = t.clone()
        t[..., i], t[..., i + 1] = c * x - s * y + sx, s * x + c * y + sy
        return t

    def dirs(t, i):
        x, y = t[..., i], t[..., i + 1]
        t = t.clone()
        t[..., i], t[..., i + 1] = c * x - s * y, s * x + c * y
        return t

    st = batch.static
    static = StaticInputs(dirs(pts(st.roadgraph), 2), st.roadgraph_mask, dirs(pts(st.route), 2), st.route_mask,
                          dirs(pts(st.lights), 2), st.lights_mask)
    steps = replace(batch.steps, agents=dirs(pts(batch.steps.agents), 2))
    pose = pts(batch.expert.pose)
    pose[..., 2] = pose[..., 2] + angle
    ego = dirs(pts(batch.ego), 2)
    return replace(batch, static=static, steps=steps, expert=replace(batch.expert, pose=pose), ego=ego)


def teacher_forced_gmm(policy, batch, naive):
    s = batch.expert.pose.shape[1]
    cache = policy.encode_static(batch.static, naive=naive)
    dyn = policy.encode_dynamic(cache, batch.steps.steps(0, s - 1))
    return policy.teacher_forced(cache, dyn, batch.expert.steps(0, s - 1))


def assert_gmm_close(a: GaussianMixture, b: GaussianMixture, tol: float):
    for f in fields(GaussianMixture):
        torch.testing.assert_close(getattr(a, f.name), getattr(b, f.name), rtol=tol, atol=tol, msg=f.name)


@pytest.mark.parametrize("naive", [False, True], ids=["efficient", "naive"])
def test_rigid_motion_of_the_scene_frame_leaves_av_frame_outputs_unchanged(batch, naive):
    policy, disc = tiny_models(torch.float64)
    b64 = batch.to(torch.float64)
    moved = rigid(b64, angle=2.4, shift=(37.0, -55.0))
    with torch.no_grad():
        assert_gmm_close(teacher_forced_gmm(policy, b64, naive), teacher_forced_gmm(policy, moved, naive), 1e-9)
        noise = draw_noise((2, 3, HORIZON), 8, torch.Generator().manual_seed(0), dtype=torch.float64)
        r0 = policy_rollout(policy, b64, noise, naive=naive)
        r1 = policy_rollout(policy, moved, noise, naive=naive)
        torch.testing.assert_close(r0.actions, r1.actions, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(r0.log_probs, r1.log_probs, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(rigid_poses(r0.poses, 2.4, (37.0, -55.0)), r1.poses, rtol=1e-9, atol=1e-9)
        d0 = discriminator_logits(disc, b64, r0.poses[:, :, 1:], r0.motions[:, :, 1:])
        d1 = discriminator_logits(disc, moved, r1.poses[:, :, 1:], r1.motions[:, :, 1:])
        torch.testing.assert_close(d0, d1, rtol=1e-9, atol=1e-9)
        # controls: moving only the map, or only the AV, does change the outputs
        only_map = replace(b64, static=rigid(b64, 2.4, (37.0, -55.0)).static)
        only_av = replace(b64, expert=moved.expert)
        base = teacher_forced_gmm(policy, b64, naive).means
        for other in (only_map, only_av):
            assert (teacher_forced_gmm(policy, other, naive).means - base).abs().max() > 1e-4
    # float32 (the shipped precision): the same to rounding
    p32 = tiny_models(torch.float32)[0]
    assert_gmm_close(teacher_forced_gmm(p32, batch, naive),
                     teacher_forced_gmm(p32, rigid(batch, 2.4, (37.0, -55.0)), naive), 1e-4)


def rigid_poses(p, angle, shift):
    c, s = math.cos(angle), math.sin(angle)
    return torch.stack([c * p[..., 0] - s * p[..., 1] + shift[0], s * p[..., 0] + c * p[..., 1] + shift[1],
                        p[..., 2] + angle], -1)


def test_efficient_and_naive_forms_are_the_same_function(batch):
    policy, _ = tiny_models(torch.float64, seed=1)
    b64 = batch.to(torch.float64)
    with torch.no_grad():
        assert_gmm_close(teacher_forced_gmm(policy, b64, False), teacher_forced_gmm(policy, b64, True), 1e-10)
        noise = draw_noise((2, 4, HORIZON), 8, torch.Generator().manual_seed(2), dtype=torch.float64)
        r0, r1 = policy_rollout(policy, b64, noise), policy_rollout(policy, b64, noise, naive=True)
        torch.testing.assert_close(r0.poses, r1.poses, rtol=1e-10, atol=1e-10)
    # the default (shipped) sizes in float32
    torch.manual_seed(0)
    full = Policy()
    with torch.no_grad():
        assert_gmm_close(teacher_forced_gmm(full, batch, False), teacher_forced_gmm(full, batch, True), 1e-4)


def test_without_route_variant_ignores_the_route(batch):
    torch.manual_seed(0)
    policy = Policy(with_route(TINY_POLICY, False))
    assert "route" not in policy.encoder.groups and "route" not in policy.encoder.block_groups
    assert sum(p.numel() for p in policy.parameters()) < sum(p.numel() for p in Policy(TINY_POLICY).parameters())
    other = replace(batch, static=replace(batch.static, route=torch.randn_like(batch.static.route)))
    with torch.no_grad():
        assert_gmm_close(teacher_forced_gmm(policy, batch, False), teacher_forced_gmm(policy, other, False), 0)


def test_step_api_matches_the_rollout(batch):
    """``step`` (what an exported per-step graph runs) reproduces the rollout's first action."""
    policy, _ = tiny_models(seed=8)
    noise = draw_noise((2, 3, 2), 8, torch.Generator().manual_seed(9))
    with torch.no_grad():
        ro = policy_rollout(policy, batch, noise)
        cache = policy.encode_static(batch.static)
        h = batch.history
        dyn = policy.encode_dynamic(cache, batch.steps.steps(0, h))
        state = policy.warm_up(cache, dyn.steps(0, h - 1), batch.history_track.steps(0, h - 1)).expand(2, 3, -1)
        track: AVTrack = batch.history_track
        gmm, _ = policy.step(cache, dyn.steps(h - 1, h), track.pose[:, -1:].expand(2, 3, 3),
                             track.motion[:, -1:].expand(2, 3, 3), track.size, state.contiguous())
        torch.testing.assert_close(gmm.sample(noise[0][:, :, 0], noise[1][:, :, 0]), ro.actions[:, :, 0])
        # ... and the rollout's first step is the BC (teacher-forced) step at the current pose
        tf = teacher_forced_gmm(policy, batch, naive=False)
        first = GaussianMixture(*(getattr(tf, f.name)[:, h - 1:h] for f in fields(GaussianMixture)))
        torch.testing.assert_close(first.log_prob(ro.actions[:, :, 0]), ro.log_probs[:, :, 0], rtol=1e-5, atol=1e-5)
    assert isinstance(batch.steps, StepInputs)


def test_route_frame_features_match_a_direct_geometric_reference():
    """Lateral offset and heading error of the AV against the nearest route point, from shapely-free
    hand geometry on a straight and a rotated route; padding points are never the nearest."""
    from training.route_frame import route_frame_features

    angle = 0.7
    rot = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]], dtype=torch.float64)
    along = torch.arange(10, dtype=torch.float64) * 4.0
    xy = torch.stack([along, torch.zeros(10, dtype=torch.float64)], -1) @ rot.T
    dirs = torch.tensor([[1.0, 0.0]], dtype=torch.float64).expand(10, 2) @ rot.T
    mask = torch.ones(10, dtype=torch.bool)
    mask[0] = False
    xy[0] = torch.tensor([0.3, 0.3])                     # a padding point right at the AV must be ignored
    # AV 9.5 m along, 0.8 m to the left, heading 0.1 rad to the left of the route
    local = torch.tensor([9.5, 0.8], dtype=torch.float64)
    pos = local @ rot.T
    pose = torch.tensor([pos[0], pos[1], angle + 0.1], dtype=torch.float64)
    f = route_frame_features(pose.view(1, 1, 1, 3), xy.view(1, 1, 1, 10, 2), dirs.view(1, 1, 1, 10, 2),
                             mask.view(1, 1, 1, 10))[0, 0, 0]
    torch.testing.assert_close(f, torch.tensor([math.tanh(0.8 / 2.0), math.sin(0.1), math.cos(0.1) - 1.0],
                                               dtype=torch.float64))
    none = route_frame_features(pose.view(1, 1, 1, 3), xy.view(1, 1, 1, 10, 2), dirs.view(1, 1, 1, 10, 2),
                                torch.zeros(1, 1, 1, 10, dtype=torch.bool))
    assert torch.all(none == 0)


@pytest.mark.parametrize("turn", [1.0, -1.0])
def test_route_frame_on_a_curve_reads_the_offset_from_the_route_polygon(turn):
    """A route sampled every 4 m on a circle of radius 20 m (left or right turn), AVs between its points:
    the new offset is the signed distance to the polygon through the route points (shapely), the heading
    error against the circle's tangent vanishes for an AV driving along it; the legacy tangent-line features
    read an AV on the polygon as off by ~u^2 / (2R) and its heading as off."""
    from shapely.geometry import LineString, Point

    from training.route_frame import route_frame_features

    r, n = 20.0, 12
    a = torch.arange(n, dtype=torch.float64) * 4.0 / r
    centre = torch.tensor([0.0, turn * r], dtype=torch.float64)
    xy = torch.stack([r * torch.sin(a), turn * (r - r * torch.cos(a))], -1)
    dirs = torch.stack([torch.cos(a), turn * torch.sin(a)], -1)
    mask = torch.ones(n, dtype=torch.bool)
    line = LineString(xy.numpy())

    def feats(pose, curvature=True):
        return route_frame_features(pose.view(1, 1, 1, 3), xy.view(1, 1, 1, n, 2), dirs.view(1, 1, 1, n, 2),
                                    mask.view(1, 1, 1, n), curvature=curvature)[0, 0, 0]

    for phi in (0.37, 0.55, 1.3):                          # between route points (every 0.2 rad)
        for lateral in (0.0, 0.5, -0.8):                   # metres to the left of the lane
            rad = r - turn * lateral
            pos = centre + rad * torch.tensor([math.sin(phi), -turn * math.cos(phi)], dtype=torch.float64)
            pose = torch.tensor([pos[0], pos[1], turn * phi], dtype=torch.float64)
            inside = Point(*pos.tolist()).distance(Point(*centre.tolist())) < r
            gap = line.distance(Point(*pos.tolist()))
            f = feats(pose)
            assert abs(2.0 * math.atanh(f[0]) - (gap if inside == (turn > 0) else -gap)) < 1e-3
            assert abs(float(f[1])) < 0.01
    on_lane = torch.tensor([r * math.sin(0.3), turn * (r - r * math.cos(0.3)), turn * 0.3], dtype=torch.float64)
    legacy = feats(on_lane, curvature=False)
    assert turn * 2.0 * math.atanh(legacy[0]) > 0.05 and abs(float(legacy[1])) > 0.05


def test_route_frame_policy_efficient_equals_naive_and_steers_with_the_offset(batch):
    cfg = replace(PolicyConfig(), encoder=replace(PolicyConfig().encoder, route_frame=True))
    torch.manual_seed(0)
    policy = Policy(cfg).double()
    b = batch.to(torch.float64)
    noise = draw_noise((b.expert.pose.shape[0], 2, 5), 8, torch.Generator().manual_seed(1), torch.float64)
    a = policy_rollout(policy, b, noise)
    n = policy_rollout(policy, b, noise, naive=True)
    torch.testing.assert_close(a.poses, n.poses, rtol=1e-9, atol=1e-9)
    # the ego group's input responds to a lateral shift of the AV: its route-frame features change
    cache = policy.encode_static(b.static)
    hist = b.history_track
    shifted = hist.pose.clone()
    shifted[..., 1] += 0.5
    f0 = route_frame_of(policy, cache, hist.pose)
    f1 = route_frame_of(policy, cache, shifted)
    assert torch.all((f1[..., 0] - f0[..., 0])[b.static.route_mask.any(-1)].abs() > 0.05)


def route_frame_of(policy, cache, pose):
    from training.route_frame import route_frame_features

    return route_frame_features(pose.unsqueeze(1), *cache.route_points)


def test_dynamics_ego_motion_is_the_acceleration_and_jerk_of_the_motions():
    """``ego_motion="dynamics"`` (the discriminator of ``--disc-dynamics``): [vx, vy, yaw rate] as "full", then
    the finite-difference acceleration, yaw acceleration and jerk along the T steps (zero at the first), scaled;
    a constant acceleration of 1.5 m/s^2 reads 1.5 / ACCEL_SCALE_MPS2 with no jerk after the second step."""
    import dataclasses

    from core.scene import DT_S
    from training.encoder import ACCEL_SCALE_MPS2, EncoderConfig, SceneEncoder

    t = 12
    v = 5.0 + 1.5 * DT_S * torch.arange(t, dtype=torch.float32)                 # m/s, +1.5 m/s^2
    yaw = 0.02 * torch.arange(t, dtype=torch.float32)                            # rad/s, +0.3 rad/s^2 per s
    motion = torch.stack([v * DT_S, torch.zeros(t), yaw * DT_S], -1).view(1, 1, t, 3)
    size = torch.tensor([[4.5, 1.9]])
    cfg = EncoderConfig()
    full = SceneEncoder(cfg).ego_features(motion, size)
    dyn = SceneEncoder(dataclasses.replace(cfg, ego_motion="dynamics")).ego_features(motion, size)
    assert dyn.shape[-1] == full.shape[-1] + 3
    torch.testing.assert_close(dyn[..., :3], full[..., :3])
    acc, yaw_acc, jerk = dyn[0, 0, :, 3], dyn[0, 0, :, 4], dyn[0, 0, :, 5]
    assert float(acc[0]) == 0.0
    torch.testing.assert_close(acc[1:], torch.full((t - 1,), 1.5 / ACCEL_SCALE_MPS2), atol=1e-4, rtol=0)
    torch.testing.assert_close(yaw_acc[1:], torch.full((t - 1,), 0.02 / DT_S), atol=1e-3, rtol=0)
    torch.testing.assert_close(jerk[2:], torch.zeros(t - 2), atol=1e-2, rtol=0)
