"""Policy and discriminator: group encoders, latent cross-attention, GRU (policy), GMM head.

Structure (paper, "Observation Encoding"): five feature groups (AV, other agents, roadgraph, traffic
lights, route) are each encoded by dense layers (32, 32) + LayerNorm into a common embedding width E = 32;
a learned latent array attends to the groups in turn through a stack of cross-attention blocks (residual
attention, then a residual dense layer); the policy integrates the latents over time with a GRU and
predicts a K = 8 Gaussian mixture over delta actions (``training.gmm``); the discriminator maps the
latents of one state to one logit.

Latents: "a fixed-dimensional learnable latent bottleneck (sizes 128 and 64 for the policy and
discriminator)" is read as the *width* of the latent vector (``latent_dim`` = 128 / 64); their *count*
(``num_latents``) is a separate knob, 1 by default for both: the serving budget (32 samples x 90 steps in
~40 ms on 2 CPU cores) pays for every latent at every step, and one 128-wide latent read by 4 heads per
group (16 reads per step) with a GRU behind it is the cheapest reading of the paper's bottleneck. Heads:
4 x 8 for the policy, 1 x 32 for the discriminator (the paper's draft: "four for the policy, one for the
discriminator"). The GRU's input is the flattened latents (num_latents * latent_dim), its width 128.

The scene encoder (groups, frames, the naive and efficient forms, the AV's own group) is
``training.encoder``; the inputs and the delta dynamics are ``training.inputs``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import nn

from core.scene import DT_S
from training.encoder import DynamicCache, EncoderConfig, SceneEncoder, StaticCache
from training.gmm import ACTION_DIM, GaussianMixture, squash_log_scales
from training.inputs import AVTrack, StaticInputs, StepInputs, delta_step
from training.lead import (
    SIGN_STATE,
    curve_speed,
    idm_prior_accel,
    initial_sign_state,
    sign_lines,
    sign_scan,
    yield_gap,
)
from training.route_frame import lane_prior_action, route_state


@dataclass(frozen=True)
class PolicyConfig:
    encoder: EncoderConfig = EncoderConfig()
    gru_hidden: int = 128
    num_components: int = 8
    action_scale: tuple[float, float, float] = (1.0, 0.1, 0.05)        # m, m, rad per step: output units
    log_scale_min: tuple[float, float, float] = (math.log(1e-3), math.log(1e-3), math.log(1e-4))
    log_scale_max: tuple[float, float, float] = (math.log(1.0), math.log(0.3), math.log(0.1))
    # residual actions: the component means are the previous action plus the head's output in units of
    # residual_scale (m, m, rad per step: 0.05 m/step of dx change is 11 m/s^2 at 15 Hz), so "repeat the last
    # action" is the zero output and the head only learns the change. Without (the first models): absolute
    # means in units of action_scale, where a 1 mm/step bias in dx, integrated over 135 steps, is 2 m/s.
    residual_actions: bool = False
    residual_scale: tuple[float, float, float] = (0.05, 0.02, 0.01)
    # lane-keeping prior (needs residual actions and route-frame features): the means are offsets from
    # ``training.route_frame.lane_prior_action`` with this gain (1/m) instead of from the previous action;
    # 0 = off (the models trained before it)
    lane_prior_gain: float = 0.0
    # ... scaled with speed to this rate (1/s; ``lane_prior_action``'s rate, the gain its floor; 0 = off)
    lane_prior_rate: float = 0.0
    # longitudinal prior (needs the lane prior and the lead features): the prior's dx follows IDM on the lead
    # and the red light (``training.lead.idm_prior_accel``) instead of keeping the previous speed
    idm_prior: bool = False
    # stop and yield signs in the longitudinal prior (needs it and ``FeatureConfig.max_signs``): stop at the
    # line, stand 1 s, go, as the expert does (``training.lead.sign_scan``); the policy's state then carries
    # SIGN_STATE more channels after the GRU's (still-time, the last sign cleared)
    sign_prior: bool = False
    # ... and slows for curves as the expert does (``training.lead.curve_speed``: the desired speed capped by
    # the route's curvature ahead)
    curve_prior: bool = False
    # ... and yields at conflicts with crossing and merging traffic as the expert does (``training.lead.
    # yield_gap``: whoever reaches the shared spot later waits)
    yield_prior: bool = False
    # ... with the agents' paths bent at their yaw rates (``training.lead.agent_paths``): a straight path
    # crossed the route where a turning car never came (``bench/yield_census.py``: 15 of the 16 followers
    # that ran into an AV yielding where the expert did not had a logged path that never met the route)
    yield_turning: bool = False
    # ... and drives through a yellow or red light it is too close to stop for, as the expert does
    # (``training.lead.lead_state``'s dilemma-zone rule; off: it stops at every one)
    light_dilemma: bool = False


@dataclass
class Rollout:
    """Closed-loop rollout of S samples per scene over T steps (scene frame).

    poses (B, S, T+1, 3): index 0 the current pose; motions (B, S, T+1, 3): the action into each pose
    (index 0 from the history); actions (B, S, T, 3) AV-frame deltas; log_probs (B, S, T);
    step_actions: the T per-step action tensors as used downstream (for gradient checks)."""

    poses: torch.Tensor
    motions: torch.Tensor
    actions: torch.Tensor
    log_probs: torch.Tensor
    step_actions: list[torch.Tensor]


class Policy(nn.Module):
    """pi(a | s): encoder -> GRU -> GMM over AV-frame delta actions."""

    action_scale: torch.Tensor          # buffers (registered in __init__)
    log_scale_min: torch.Tensor
    log_scale_max: torch.Tensor

    def __init__(self, cfg: PolicyConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or PolicyConfig()
        self.encoder = SceneEncoder(cfg.encoder)
        self.gru = nn.GRU(self.encoder.output_dim, cfg.gru_hidden, batch_first=True)
        self.head = nn.Linear(cfg.gru_hidden, cfg.num_components * (1 + 2 * ACTION_DIM))
        self.register_buffer("action_scale", torch.tensor(cfg.residual_scale if cfg.residual_actions
                                                          else cfg.action_scale))
        self.register_buffer("log_scale_min", torch.tensor(cfg.log_scale_min))
        self.register_buffer("log_scale_max", torch.tensor(cfg.log_scale_max))
        if cfg.lane_prior_gain and not (cfg.residual_actions and self.encoder.route_frame):
            raise ValueError("the lane-keeping prior needs residual actions and route-frame features")
        if cfg.idm_prior and not (cfg.lane_prior_gain and self.encoder.lead):
            raise ValueError("the longitudinal prior needs the lane-keeping prior and the lead features")
        if (cfg.sign_prior or cfg.curve_prior or cfg.yield_prior or cfg.light_dilemma) and not cfg.idm_prior:
            raise ValueError("the sign, curve and yield priors and the light rule are parts of the longitudinal prior "
                             "(idm_prior)")
        if cfg.yield_turning and not cfg.yield_prior:
            raise ValueError("yield_turning bends the yield prior's paths: it needs yield_prior")

    def l2_penalty(self, weight: float = 0.01) -> torch.Tensor:
        """L2 regularisation of the group dense layers (paper: weight 0.01), to add to the policy loss."""
        return weight * self.encoder.l2_penalty()

    def encode_static(self, static: StaticInputs, naive: bool = False) -> StaticCache:
        return self.encoder.encode_static(static, naive)

    def encode_dynamic(self, cache: StaticCache, steps: StepInputs) -> DynamicCache:
        return self.encoder.encode_dynamic(cache, steps)

    @property
    def state_size(self) -> int:
        """Channels of the recurrent state: the GRU's, then the sign prior's."""
        return self.cfg.gru_hidden + (SIGN_STATE if self.cfg.sign_prior else 0)

    def initial_state(self, batch: int, samples: int, like: torch.Tensor) -> torch.Tensor:
        state = like.new_zeros((batch, samples, self.cfg.gru_hidden))
        if self.cfg.sign_prior:
            state = torch.cat([state, initial_sign_state(state[..., 0])], -1)
        return state

    def _encode(self, cache: StaticCache, dynamic: DynamicCache, pose: torch.Tensor, motion: torch.Tensor,
                size: torch.Tensor, signs: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Latents and what the means are offsets from (``gmm``) for poses and previous actions (B, S, T, 3); the
        route state (curvature geometry) is computed once for the prior and the encoder's route features.
        ``signs``: the sign prior's state (B, S, SIGN_STATE) before these T steps; the third value is the
        state after them (None without the sign prior)."""
        if not self.cfg.lane_prior_gain:
            return self.encoder(cache, dynamic, pose, motion, size), motion, None
        assert cache.route_points is not None
        st = route_state(pose, *cache.route_points)
        lead = (self.encoder.lead_state(cache, dynamic, st, size,
                                        motion[..., 0] / DT_S if self.cfg.light_dilemma else None)
                if self.encoder.lead else None)
        prior = lane_prior_action(motion, st, self.cfg.lane_prior_gain, self.cfg.lane_prior_rate)
        if self.cfg.idm_prior:
            assert lead is not None
            speed, sign_gap = motion[..., 0] / DT_S, None
            if self.cfg.sign_prior and cache.signs is not None:
                assert signs is not None
                sign_gap, signs = sign_scan(sign_lines(st, size[:, 0], cache.route_points, *cache.signs), speed, signs)
            v0 = curve_speed(st, size[:, 0], cache.route_points) if self.cfg.curve_prior else None
            conflict = None
            if self.cfg.yield_prior:
                assert dynamic.context is not None
                agents, agents_mask, *_, yaw_rate = dynamic.context
                conflict = yield_gap(st, speed, size, cache.route_points, agents, agents_mask,
                                     yaw_rate if self.cfg.yield_turning else None)
            accel = idm_prior_accel(lead, speed, size[:, 0], sign_gap, v0, conflict)
            dx = (motion[..., 0] + DT_S * DT_S * accel).clamp(min=0.0)
            dx = st.valid * dx + (1.0 - st.valid) * motion[..., 0]
            prior = torch.cat([dx[..., None], prior[..., 1:]], -1)
        return self.encoder(cache, dynamic, pose, motion, size, route=st, lead=lead), prior, signs

    def gmm(self, hidden: torch.Tensor, base: torch.Tensor) -> GaussianMixture:
        """GMM parameters from GRU outputs (..., hidden) and what the means are offsets from (..., 3) with
        residual actions: the lane-keeping prior, or the previous action itself."""
        raw = self.head(hidden).unflatten(-1, (self.cfg.num_components, 1 + 2 * ACTION_DIM))
        means = raw[..., 1:1 + ACTION_DIM] * self.action_scale
        if self.cfg.residual_actions:
            means = means + base.unsqueeze(-2)
        log_scales = squash_log_scales(raw[..., 1 + ACTION_DIM:], self.log_scale_min, self.log_scale_max)
        return GaussianMixture(raw[..., 0], means, log_scales)

    def _gru_step(self, x: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """x (B, S, F), state (B, S, Hd) -> new state (B, S, Hd)."""
        b, s = x.shape[:2]
        _, h = self.gru(x.reshape(b * s, 1, -1), state.reshape(1, b * s, -1))
        return h.reshape(b, s, -1)

    def step(self, cache: StaticCache, dynamic: DynamicCache, pose: torch.Tensor, motion: torch.Tensor,
             size: torch.Tensor, state: torch.Tensor) -> tuple[GaussianMixture, torch.Tensor]:
        """One step for S samples: pose, motion (B, S, 3), state (B, S, Hd), ``dynamic`` one step (T' = 1).
        Returns the GMM (B, S, K, ...) and the new state (``state_size`` channels)."""
        hd = self.cfg.gru_hidden
        signs = state[..., hd:] if self.cfg.sign_prior else None
        x, base, signs = self._encode(cache, dynamic, pose.unsqueeze(2), motion.unsqueeze(2), size, signs)
        h = self._gru_step(x.squeeze(2), state[..., :hd])
        return self.gmm(h, base.squeeze(2)), (h if signs is None else torch.cat([h, signs], -1))

    def warm_up(self, cache: StaticCache, dynamic: DynamicCache, track: AVTrack) -> torch.Tensor:
        """Teacher-forced GRU state (B, 1, Hd) after the T steps of ``track`` (invalid steps skipped);
        ``dynamic`` covers the same T steps. With the sign prior the state goes on with the sign state after
        the track (the expert's own stops at signs count)."""
        pose, motion = track.pose.unsqueeze(1), track.motion.unsqueeze(1)
        signs = None
        if self.cfg.sign_prior:
            x, _, signs = self._encode(cache, dynamic, pose, motion, track.size, initial_sign_state(pose[:, :, 0, 0]))
        else:
            x = self.encoder(cache, dynamic, pose, motion, track.size)
        x = x[:, 0]
        state = x.new_zeros((x.shape[0], 1, self.cfg.gru_hidden))
        for t in range(x.shape[1]):
            new = self._gru_step(x[:, t:t + 1], state)
            state = torch.where(track.valid[:, t, None, None], new, state)
        return state if signs is None else torch.cat([state, signs], -1)

    def teacher_forced(self, cache: StaticCache, dynamic: DynamicCache, track: AVTrack) -> GaussianMixture:
        """BC: the GMM (B, T, K, ...) at every step of an expert track (B, T, ...), the GRU fed the expert's
        states (open loop). The GMM at step t predicts the action from pose t to pose t+1."""
        pose = track.pose.unsqueeze(1)
        signs = initial_sign_state(pose[:, :, 0, 0]) if self.cfg.sign_prior else None
        x, base, _ = self._encode(cache, dynamic, pose, track.motion.unsqueeze(1), track.size, signs)
        x, base = x[:, 0], base[:, 0]
        if bool(track.valid.all()):
            out, _ = self.gru(x)
        else:
            state = x.new_zeros((x.shape[0], 1, self.cfg.gru_hidden))
            outs = []
            for t in range(x.shape[1]):
                new = self._gru_step(x[:, t:t + 1], state)
                state = torch.where(track.valid[:, t, None, None], new, state)
                outs.append(state[:, 0])
            out = torch.stack(outs, dim=1)
        return self.gmm(out, base)

    def rollout(self, cache: StaticCache, dynamic: DynamicCache, history: AVTrack,
                noise: tuple[torch.Tensor, torch.Tensor], bptt_window: int | None = None, tau: float = 1.0,
                straight_through: bool = True, mode: bool = False) -> Rollout:
        """Closed loop: S samples x T steps with delta dynamics from the last pose of ``history`` (B, H, ...).

        ``dynamic`` covers steps [0, H - 1 + T) of the sequence that starts with the history (agents follow
        their logs); noise = (gumbel (B, S, T, K), normal (B, S, T, 3)) fixes the samples. Differentiable
        end to end; with ``bptt_window`` W the pose, motion and GRU state are detached every W steps.
        ``mode``: every action is the mean of the most likely component (deterministic; diagnosis and the
        reference column of the evaluation), the noise only fixes the shapes."""
        gumbel, normal = noise
        b, s, horizon = normal.shape[:3]
        h_len = history.pose.shape[1]
        if h_len > 1:
            state = self.warm_up(cache, dynamic.steps(0, h_len - 1), history.steps(0, h_len - 1))
            state = state.expand(b, s, -1).contiguous()
        else:
            state = self.initial_state(b, s, normal)
        pose = history.pose[:, -1:].expand(b, s, 3)
        motion = history.motion[:, -1:].expand(b, s, 3)
        poses, motions, actions, log_probs = [pose], [motion], [], []
        for k in range(horizon):
            if bptt_window and k > 0 and k % bptt_window == 0:
                pose, motion, state = pose.detach(), motion.detach(), state.detach()
            step_dyn = dynamic.steps(h_len - 1 + k, h_len + k)
            gmm, state = self.step(cache, step_dyn, pose, motion, history.size, state)
            action = (gmm.mode_of_best_component() if mode
                      else gmm.sample(gumbel[:, :, k], normal[:, :, k], tau, straight_through))
            log_probs.append(gmm.log_prob(action))
            actions.append(action)
            pose = delta_step(pose, action)
            motion = action
            poses.append(pose)
            motions.append(motion)
        return Rollout(torch.stack(poses, 2), torch.stack(motions, 2), torch.stack(actions, 2),
                       torch.stack(log_probs, 2), actions)


@dataclass(frozen=True)
class DiscriminatorConfig:
    encoder: EncoderConfig = EncoderConfig(latent_dim=64, num_latents=1, heads=1, head_dim=32, ego_motion="speed")
    hidden: int = 64


class Discriminator(nn.Module):
    """D(s): the same kind of encoder on the AV's state (pose, speed, size) and context at one step, no GRU,
    -> one logit (expert = 1)."""

    def __init__(self, cfg: DiscriminatorConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or DiscriminatorConfig()
        self.encoder = SceneEncoder(cfg.encoder)
        self.head = nn.Sequential(nn.Linear(self.encoder.output_dim, cfg.hidden), nn.GELU(), nn.Linear(cfg.hidden, 1))

    def l2_penalty(self, weight: float = 0.01) -> torch.Tensor:
        return weight * self.encoder.l2_penalty()

    def encode_static(self, static: StaticInputs, naive: bool = False) -> StaticCache:
        return self.encoder.encode_static(static, naive)

    def encode_dynamic(self, cache: StaticCache, steps: StepInputs) -> DynamicCache:
        return self.encoder.encode_dynamic(cache, steps)

    def forward(self, cache: StaticCache, dynamic: DynamicCache, pose: torch.Tensor, motion: torch.Tensor,
                size: torch.Tensor) -> torch.Tensor:
        """Logits (B, S, T) for states pose, motion (B, S, T, 3); ``dynamic`` has T steps (or 1)."""
        return self.head(self.encoder(cache, dynamic, pose, motion, size)).squeeze(-1)


def with_route(cfg: PolicyConfig | DiscriminatorConfig, use_route: bool):
    """The same configuration with or without the route group."""
    return replace(cfg, encoder=replace(cfg.encoder, use_route=use_route))
