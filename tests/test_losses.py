"""The MGAIL, BC and discriminator losses and their gradients (training/losses.py, torch), on tests/test_model.py's
tiny models and batch."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from core.maps import load_map
from tests.test_model import HORIZON, model_segments, tiny_models
from training.batch import SceneBatch, collate, segment_example
from training.gmm import draw_noise
from training.losses import (
    LossWeights,
    bc_loss,
    discriminator_logits,
    discriminator_loss,
    mgail_bc_losses,
    mgail_policy_loss,
    policy_rollout,
)

pytestmark = pytest.mark.usefixtures("torch_single_thread")


@pytest.fixture(scope="module")
def batch() -> SceneBatch:
    """tests/test_model.py's batch: its two AVs, HORIZON steps of future."""
    return collate([segment_example(s, load_map("synthetic_grid"), HORIZON) for s in model_segments()])


def test_mgail_loss_at_the_last_step_reaches_the_first_action(batch):
    policy, disc = tiny_models()
    noise = draw_noise((2, 2, HORIZON), 8, torch.Generator().manual_seed(0))
    ro = policy_rollout(policy, batch, noise)
    logits = discriminator_logits(disc, batch, ro.poses[:, :, 1:], ro.motions[:, :, 1:])
    last = mgail_policy_loss(logits[:, :, -1])
    (g,) = torch.autograd.grad(last, ro.step_actions[0], retain_graph=True)
    assert g.abs().sum() > 0
    # a BPTT window shorter than the horizon cuts exactly that path
    ro_w = policy_rollout(policy, batch, noise, bptt_window=4)
    logits_w = discriminator_logits(disc, batch, ro_w.poses[:, :, 1:], ro_w.motions[:, :, 1:])
    (g_w,) = torch.autograd.grad(mgail_policy_loss(logits_w[:, :, -1]), ro_w.step_actions[0], allow_unused=True)
    assert g_w is None or g_w.abs().sum() == 0
    torch.testing.assert_close(ro_w.poses, ro.poses)                 # same forward values


def test_mgail_gradient_matches_finite_differences(batch):
    policy, disc = tiny_models(torch.float64, seed=3)
    b64 = batch.to(torch.float64)
    b64 = replace(b64, static=replace(b64.static, roadgraph=b64.static.roadgraph[:, :48],
                                      roadgraph_mask=b64.static.roadgraph_mask[:, :48]))
    t = 6
    gumbel, normal = draw_noise((2, 1, t), 8, torch.Generator().manual_seed(1), dtype=torch.float64)

    def last_step_loss(eps0: torch.Tensor) -> torch.Tensor:
        n = torch.cat([eps0[:, :, None], normal[:, :, 1:]], dim=2)
        cache = policy.encode_static(b64.static)
        dyn = policy.encode_dynamic(cache, b64.steps.steps(0, b64.history - 1 + t))
        # exact component choice: a finite difference sees no straight-through surrogate
        ro = policy.rollout(cache, dyn, b64.history_track, (gumbel, n), straight_through=False)
        logits = discriminator_logits(disc, b64, ro.poses[:, :, 1:], ro.motions[:, :, 1:])
        return mgail_policy_loss(logits[:, :, -1])

    eps0 = normal[:, :, 0].clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(last_step_loss(eps0), eps0)
    fd = torch.zeros_like(grad)
    h = 1e-6
    with torch.no_grad():
        for idx in np.ndindex(*grad.shape):
            e = torch.zeros_like(grad)
            e[idx] = h
            fd[idx] = (last_step_loss(eps0 + e) - last_step_loss(eps0 - e)) / (2 * h)
    assert grad.abs().max() > 1e-8
    torch.testing.assert_close(grad, fd, rtol=1e-5, atol=1e-9)


def test_combined_loss_routes_each_term_to_its_model(batch):
    policy, disc = tiny_models(seed=4)
    noise = draw_noise((2, 2, HORIZON), 8, torch.Generator().manual_seed(5))
    w = LossWeights()
    losses = mgail_bc_losses(policy, disc, batch, noise, w)
    assert abs(w.mgail / (w.mgail + w.bc) - 2 / 3) < 1e-12
    losses.total.backward()
    pol = dict(policy.named_parameters())
    dis = dict(disc.named_parameters())
    got_p = {k: p.grad.clone() if p.grad is not None else torch.zeros_like(p) for k, p in pol.items()}
    got_d = {k: p.grad.clone() if p.grad is not None else torch.zeros_like(p) for k, p in dis.items()}

    # references, one term at a time
    policy.zero_grad()
    disc.zero_grad()
    ref = mgail_bc_losses(policy, disc, batch, noise, w)
    ref_p = torch.autograd.grad(w.mgail * ref.mgail + w.bc * ref.bc + ref.l2_policy, list(pol.values()),
                                allow_unused=True, retain_graph=True)
    ref_d = torch.autograd.grad(w.discriminator * ref.discriminator + ref.l2_discriminator, list(dis.values()),
                                allow_unused=True, retain_graph=True)
    for (k, got), r in zip(got_p.items(), ref_p, strict=True):
        torch.testing.assert_close(got, torch.zeros_like(got) if r is None else r, rtol=1e-4, atol=1e-6, msg=k)
    for (k, got), r in zip(got_d.items(), ref_d, strict=True):
        torch.testing.assert_close(got, torch.zeros_like(got) if r is None else r, rtol=1e-4, atol=1e-6, msg=k)
    # L_D alone gives the policy nothing; L_P alone gives the discriminator nothing
    assert all(g is None for g in torch.autograd.grad(ref.discriminator, list(pol.values()), allow_unused=True,
                                                      retain_graph=True))
    assert all(g is None for g in torch.autograd.grad(ref.mgail, list(dis.values()), allow_unused=True))
    assert any(g.abs().sum() > 0 for g in got_p.values()) and any(g.abs().sum() > 0 for g in got_d.values())


def test_losses_are_the_stable_forms():
    moderate = torch.tensor([-3.0, -1.0, 0.0, 3.0], dtype=torch.float64)
    torch.testing.assert_close(mgail_policy_loss(moderate), -torch.log(torch.sigmoid(moderate)).mean())
    extreme = torch.tensor([-200.0, 200.0])              # -log(sigmoid(-200)) overflows in float32
    assert torch.isfinite(mgail_policy_loss(extreme)) and torch.isfinite(discriminator_loss(extreme, extreme))
    torch.testing.assert_close(mgail_policy_loss(extreme), torch.tensor(100.0))
    p = torch.sigmoid(torch.tensor([0.3, -0.4], dtype=torch.float64))
    expected = -(torch.log(p[0]) + torch.log(1 - p[1]))
    torch.testing.assert_close(discriminator_loss(torch.tensor([0.3]).double(), torch.tensor([-0.4]).double()),
                               expected)


def test_l2_penalty_covers_the_group_dense_layers_only():
    policy, _ = tiny_models()
    expected = 0.01 * sum(p.square().sum() for n, p in policy.named_parameters()
                          if (".groups." in f".{n}" or n.startswith("encoder.ego.")) and n.endswith("weight")
                          and ".norm." not in n)
    torch.testing.assert_close(policy.l2_penalty(), expected)
    policy.l2_penalty().backward()
    touched = {n for n, p in policy.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert touched and all(n.startswith(("encoder.groups.", "encoder.ego.")) for n in touched)


def test_bc_overfits_one_batch(batch):
    policy, _ = tiny_models(seed=7)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    losses = []
    for _ in range(100):
        loss = bc_loss(policy, batch)
        opt.zero_grad()
        (loss + policy.l2_penalty()).backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] - 8.0, (losses[0], losses[-1])
    assert losses[-1] < 0.0                      # nats per step: well inside the action scales
