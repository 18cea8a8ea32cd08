"""Training losses (paper, "Training Losses"): L = lambda_D L_D + lambda_P L_P + lambda_BC L_BC.

* L_BC = -log pi(a_E | s_E): open loop, the GRU fed the expert's states over the history and future steps
  (teacher forcing); every step's GMM scores the expert's next delta action.
* L_D: binary cross-entropy with logits on *states* (expert = 1, policy = 0), i.e. softplus(-D(s_E)) +
  softplus(D(s_pi)). (The paper writes L_D = E_pi[log D] + E_E[log(1 - D)] with D the probability; read
  literally that is unbounded below, so we use the standard cross-entropy with the paper's labels.)
* L_P = -log D(s_pi) = softplus(-logit) on the states the policy reaches in closed-loop rollouts (the
  numerically stable form), differentiated through the delta dynamics back to earlier actions (BPTT).

Who gets which gradient (``mgail_bc_losses``): L_D is computed on *detached* rollout states, so it reaches
only the discriminator; L_P is computed with the discriminator's parameters frozen (``requires_grad``
off while its cache and logits are built), so it reaches only the policy, through the states. One
``total.backward()`` then leaves exactly lambda_D dL_D/domega (+ L2) on the discriminator and
lambda_P dL_P/dtheta + lambda_BC dL_BC/dtheta (+ L2) on the policy; step the two with two optimizers
(Adam, lr 3e-4, each clipped to an L2 norm of 10, as in the paper), or one optimizer over both groups:
Adam is per parameter, so the two are the same.

* L_traj (an extra, named variant ``*_traj*``; not in the paper): smooth-L1 between the closed-loop
  rollout's poses and the logged (or recovery) future, through the same delta dynamics and BPTT: a
  direct closed-loop imitation signal where the discriminator gives little (it sits near chance here).

Default weights: adversarial : BC = 2 : 1 (lambda_P = 2/3, lambda_BC = 1/3 of the policy's loss, the
paper's "relative MGAIL loss weight" 2/3), lambda_D = 1.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from training.batch import SceneBatch
from training.model import Discriminator, Policy, Rollout


@dataclass(frozen=True)
class LossWeights:
    discriminator: float = 1.0
    mgail: float = 2.0 / 3.0
    bc: float = 1.0 / 3.0
    l2: float = 0.01                 # on the group dense layers of both models (paper)
    trajectory: float = 0.0          # L_traj (the *_traj variants only)

    @classmethod
    def from_relative_mgail(cls, relative: float, discriminator: float = 1.0) -> LossWeights:
        """The paper's sweep variable: lambda_P / (lambda_P + lambda_BC)."""
        return cls(discriminator=discriminator, mgail=relative, bc=1.0 - relative)


def bc_loss(policy: Policy, batch: SceneBatch) -> torch.Tensor:
    """Mean -log pi(a_E | s_E) over every step of the batch that has a next expert pose."""
    s = batch.expert.pose.shape[1]
    cache = policy.encode_static(batch.static)
    dynamic = policy.encode_dynamic(cache, batch.steps.steps(0, s - 1))
    gmm = policy.teacher_forced(cache, dynamic, batch.expert.steps(0, s - 1))
    nll = -gmm.log_prob(batch.expert_actions)                              # (B, S - 1)
    valid = batch.expert.valid[:, :-1] & batch.expert.valid[:, 1:]
    return (nll * valid).sum() / valid.sum().clamp(min=1)


def discriminator_loss(expert_logits: torch.Tensor, policy_logits: torch.Tensor) -> torch.Tensor:
    """BCE with logits, expert = 1, policy = 0 (each side averaged, then summed)."""
    return (F.binary_cross_entropy_with_logits(expert_logits, torch.ones_like(expert_logits))
            + F.binary_cross_entropy_with_logits(policy_logits, torch.zeros_like(policy_logits)))


def mgail_policy_loss(policy_logits: torch.Tensor) -> torch.Tensor:
    """-log D(s) = softplus(-logit), averaged over the policy's states."""
    return F.softplus(-policy_logits).mean()


@contextlib.contextmanager
def frozen(module: nn.Module) -> Iterator[nn.Module]:
    """Parameters of ``module`` are constants for the graph built inside (gradients still flow through
    the inputs)."""
    flags = [(p, p.requires_grad) for p in module.parameters()]
    for p, _ in flags:
        p.requires_grad_(False)
    try:
        yield module
    finally:
        for p, flag in flags:
            p.requires_grad_(flag)


def discriminator_logits(disc: Discriminator, batch: SceneBatch, poses: torch.Tensor, motions: torch.Tensor
                         ) -> torch.Tensor:
    """D's logits (B, S, T) for states at steps CURRENT + 1 .. CURRENT + T: poses, motions (B, S, T, 3)."""
    h, t = batch.history, poses.shape[2]
    cache = disc.encode_static(batch.static)
    dynamic = disc.encode_dynamic(cache, batch.steps.steps(h, h + t))
    return disc(cache, dynamic, poses, motions, batch.expert.size)


def policy_rollout(policy: Policy, batch: SceneBatch, noise: tuple[torch.Tensor, torch.Tensor],
                   bptt_window: int | None = None, naive: bool = False, mode: bool = False) -> Rollout:
    """Closed-loop rollout from the batch's current step; T = noise[1].shape[2] <= batch.horizon."""
    t = noise[1].shape[2]
    if t > batch.horizon:
        raise ValueError(f"rollout of {t} steps exceeds the batch horizon {batch.horizon}")
    cache = policy.encode_static(batch.static, naive=naive)
    dynamic = policy.encode_dynamic(cache, batch.steps.steps(0, batch.history - 1 + t))
    return policy.rollout(cache, dynamic, batch.history_track, noise, bptt_window, mode=mode)


HEADING_WEIGHT_M_PER_RAD = 5.0      # 0.1 rad of heading error costs like 0.5 m of position error


def trajectory_loss(rollout: Rollout, batch: SceneBatch, beta_m: float = 0.5) -> torch.Tensor:
    """Mean smooth-L1 (metres; quadratic below ``beta_m``) between rollout poses (B, S, T + 1, 3) and the
    batch's reference poses (the expert's, or DART's clean continuation) at the same steps, heading error
    wrapped and weighted ``HEADING_WEIGHT_M_PER_RAD``."""
    t, h = rollout.poses.shape[2] - 1, batch.history
    target = batch.reference_pose[:, None, h:h + t]
    pred = rollout.poses[:, :, 1:]
    dh = torch.atan2(torch.sin(pred[..., 2] - target[..., 2]), torch.cos(pred[..., 2] - target[..., 2]))
    err = torch.cat([pred[..., :2] - target[..., :2], (HEADING_WEIGHT_M_PER_RAD * dh)[..., None]], -1)
    return F.smooth_l1_loss(err, torch.zeros_like(err), beta=beta_m, reduction="none").sum(-1).mean()


@dataclass
class Losses:
    total: torch.Tensor
    discriminator: torch.Tensor
    mgail: torch.Tensor
    bc: torch.Tensor
    trajectory: torch.Tensor
    l2_policy: torch.Tensor
    l2_discriminator: torch.Tensor
    expert_logits: torch.Tensor
    policy_logits: torch.Tensor
    rollout: Rollout


def mgail_bc_losses(policy: Policy, disc: Discriminator | None, batch: SceneBatch,
                    noise: tuple[torch.Tensor, torch.Tensor], weights: LossWeights | None = None,
                    bptt_window: int | None = None) -> Losses:
    """All terms and the total (see the module docstring for the gradient routing); ``disc`` None: no
    adversarial terms (a BC + trajectory run)."""
    w = weights or LossWeights()
    bc = bc_loss(policy, batch) if w.bc else batch.expert.pose.new_zeros(())
    rollout = policy_rollout(policy, batch, noise, bptt_window)
    t = rollout.actions.shape[2]
    h = batch.history
    states, motions = rollout.poses[:, :, 1:], rollout.motions[:, :, 1:]
    zero = batch.expert.pose.new_zeros(())
    traj = trajectory_loss(rollout, batch) if w.trajectory else zero
    l2_p = policy.l2_penalty(w.l2)
    if disc is None:
        total = w.bc * bc + w.trajectory * traj + l2_p
        empty = zero.new_zeros((0,))
        return Losses(total, zero, zero, bc, traj, l2_p, zero, empty, empty, rollout)

    # expert (1 "sample") and detached policy states (S samples) through D in one pass
    both = discriminator_logits(disc, batch, torch.cat([batch.expert.pose[:, None, h:h + t], states.detach()], 1),
                                torch.cat([batch.expert.motion[:, None, h:h + t], motions.detach()], 1))
    expert_logits, policy_logits_d = both[:, :1], both[:, 1:]
    l_d = discriminator_loss(expert_logits, policy_logits_d)
    with frozen(disc):
        policy_logits = discriminator_logits(disc, batch, states, motions)
    l_p = mgail_policy_loss(policy_logits)

    l2_d = disc.l2_penalty(w.l2)
    total = w.discriminator * l_d + w.mgail * l_p + w.bc * bc + w.trajectory * traj + l2_p + l2_d
    return Losses(total, l_d, l_p, bc, traj, l2_p, l2_d, expert_logits.detach(), policy_logits.detach(), rollout)
