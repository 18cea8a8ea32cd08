"""The scene encoder shared by the policy and the discriminator: five feature groups, their frames, and
the latent cross-attention stack (its block: ``training.attention``; ``training.model`` puts a GRU and a
GMM head, or a logit, behind it).

Frames. Inputs arrive in the *scene frame* (``core.features``: the AV's pose at the packing step). The
policy must act in the AV's *current* frame, which moves every rollout step. Each token is embedded as

    x_j = LN(MLP(f_j)) + G phi_j

f_j: the token's pose-free features (roadgraph type, light state, an agent's speed and size, a route
point's index); phi_j: its pose in the AV's current frame, phi = [u_x, u_y, u_x^2, u_x u_y, u_y^2, e_1, e_2]
with u the position (scaled by ``pos_scale_m``) and e_i unit directions (an agent also has its velocity
vector) rotated into the AV frame; G: a linear layer (part of the group's dense layers and their L2
penalty). Geometry enters linearly but to second order, so one attention head can still express
"points near c, elongated along the AV's heading" (its logits are quadratic in the relative position);
the nonlinearity on geometry happens in the latents' dense layers after attention.

Because phi is linear in the scene-frame monomials psi = [1, q_x, q_y, q_x^2, q_x q_y, q_y^2, d] with a
matrix M(AV pose) (``frame_matrix``), every attention logit and value splits exactly into a pose-free
part and a part where M acts on the *query* side:

    Q . W_k x_j = Q . (W_k h_j) + (M^T (W_k G)^T Q) . psi_j
    sum_j a_j W_v x_j = sum_j a_j (W_v h_j) + (W_v G) M (sum_j a_j psi_j)

Two encoder forms with the same parameters therefore give the same outputs (to rounding):
* naive (``naive=True``): at every step, move every token into the AV's current frame and re-encode all
  groups (MLPs, geometry, keys and values of every block) for every sample;
* efficient (the one to ship): roadgraph, route and light positions are encoded once per scene in the
  scene frame, with their keys/values precomputed *per cross-attention block* (``encode_static``);
  other agents' states and light states are shared by all samples of a scene (agents follow their
  logs), so they are encoded once per scene and step for all samples (``encode_dynamic``); per sample
  and step only the latents' queries, the 8- to 10-dimensional M-terms and the dense layers run. A
  block's cached keys are [W_k h_j, psi_j, padding bias] and values [W_v h_j, psi_j] with a learned null
  token first, so with queries [Q / sqrt(dh), M^T (W_k G)^T Q / sqrt(dh), 1] one matmul gives all logits
  and one matmul all values, and the S samples share the keys without copying them.
Both are exactly invariant to a rigid motion of the whole scene frame (tested), which the efficient form
would not be if static features went through an MLP on scene-frame coordinates.

The AV's own group is its pose-free current state (previous delta action as velocities, size); in its
own frame its pose is always the origin. It is added to every latent (a query-side term). Its history
reaches the policy through the GRU, which is warmed up over the packed history (teacher forcing).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from core.scene import DT_S, LIGHT_RED, LIGHT_YELLOW
from training.attention import CrossAttentionBlock
from training.inputs import StaticInputs, StepInputs
from training.lead import INPUT_GAIN as LEAD_INPUT_GAIN
from training.lead import LEAD_FEATURES, LeadState, agent_yaw_rates, lead_features, lead_state
from training.route_frame import ROUTE_FRAME_FEATURES, RouteState, features_of, route_state

GROUPS = ("roadgraph", "route", "lights", "agents")
STATIC_GROUPS = ("roadgraph", "route")


# ----------------------------------------------------------------------------------------------------
# Geometry: psi (scene-frame monomials) and M(pose) with phi(AV frame) = M psi


def psi_features(xy: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """xy (..., n, 2) scaled positions, dirs (..., n, nd, 2) -> (..., n, 6 + 2 nd)."""
    x, y = xy[..., 0], xy[..., 1]
    mono = torch.stack([torch.ones_like(x), x, y, x * x, x * y, y * y], dim=-1)
    return torch.cat([mono, dirs.flatten(-2)], dim=-1)


def phi_features(xy: torch.Tensor, dirs: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """The same tokens in the AV frame of ``pose`` (..., 1, 3) (position already scaled), computed directly
    (the naive form): xy (..., n, 2), dirs (..., n, nd, 2) -> (..., n, 5 + 2 nd); leading dims broadcast."""
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    wx, wy = xy[..., 0] - pose[..., 0], xy[..., 1] - pose[..., 1]
    ux, uy = c * wx + s * wy, -s * wx + c * wy
    cd, sd = c[..., None], s[..., None]
    ex = cd * dirs[..., 0] + sd * dirs[..., 1]
    ey = -sd * dirs[..., 0] + cd * dirs[..., 1]
    e = torch.stack([ex, ey], dim=-1).flatten(-2)
    return torch.cat([torch.stack([ux, uy, ux * ux, ux * uy, uy * uy], dim=-1), e], dim=-1)


def _frame_bases(num_dirs: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Constant tensors with translate = [1, px, py, px^2, px py, py^2] . A and
    rotate = [1, c, s, c^2, c s, s^2] . C (see ``frame_matrix``)."""
    nf, npsi = 5 + 2 * num_dirs, 6 + 2 * num_dirs
    a = torch.zeros(6, nf, npsi, dtype=torch.float64)
    one, px, py, pxx, pxy, pyy = range(6)
    for i in range(nf):                                          # w_x, w_y, w_xx, w_xy, w_yy, d: identity part
        a[one, i, i + 1] = 1.0
    a[px, 0, 0] = a[py, 1, 0] = -1.0                             # w = q - p
    a[pxx, 2, 0], a[px, 2, 1] = 1.0, -2.0                        # w_xx = q_xx - 2 p_x q_x + p_x^2
    a[pxy, 3, 0], a[py, 3, 1], a[px, 3, 2] = 1.0, -1.0, -1.0     # w_xy = q_xy - p_y q_x - p_x q_y + p_x p_y
    a[pyy, 4, 0], a[py, 4, 2] = 1.0, -2.0                        # w_yy = q_yy - 2 p_y q_y + p_y^2
    c = torch.zeros(6, nf, nf, dtype=torch.float64)
    _, cc, ss, c2, cs, s2 = range(6)
    for r0 in [0] + [5 + 2 * i for i in range(num_dirs)]:       # 2-vectors rotate by -heading
        c[cc, r0, r0] = c[cc, r0 + 1, r0 + 1] = 1.0
        c[ss, r0, r0 + 1], c[ss, r0 + 1, r0] = 1.0, -1.0
    c[c2, 2, 2], c[cs, 2, 3], c[s2, 2, 4] = 1.0, 2.0, 1.0        # u_xx
    c[cs, 3, 2], c[c2, 3, 3], c[s2, 3, 3], c[cs, 3, 4] = -1.0, 1.0, -1.0, 1.0   # u_xy
    c[s2, 4, 2], c[cs, 4, 3], c[c2, 4, 4] = 1.0, -2.0, 1.0       # u_yy
    return a, c


_BASES = {nd: _frame_bases(nd) for nd in (1, 2)}


def frame_matrix(pose: torch.Tensor, num_dirs: int = 2) -> torch.Tensor:
    """M (..., 5 + 2 nd, 6 + 2 nd) with phi(AV frame of pose) = M psi(scene frame); pose (..., 3) scaled.

    M = rotate(-heading) @ translate(-position), each a polynomial in the pose contracted with constant
    bases: two small matmuls and one batched 9 x 9 by 9 x 10 product per pose."""
    a, c_basis = (t.to(pose.dtype) for t in _BASES[num_dirs])
    px, py, h = pose[..., 0], pose[..., 1], pose[..., 2]
    c, s = torch.cos(h), torch.sin(h)
    one = torch.ones_like(px)
    tb = torch.stack([one, px, py, px * px, px * py, py * py], -1)
    rb = torch.stack([one, c, s, c * c, c * s, s * s], -1)
    translate = (tb @ a.flatten(1)).unflatten(-1, a.shape[1:])
    rotate = (rb @ c_basis.flatten(1)).unflatten(-1, c_basis.shape[1:])
    return rotate @ translate


# ----------------------------------------------------------------------------------------------------
# Modules


EGO_MOTION_FEATURES = {"full": 3, "speed": 1, "dynamics": 6}
ACCEL_SCALE_MPS2, JERK_SCALE_MPS3 = 3.0, 20.0


@dataclass(frozen=True)
class EncoderConfig:
    embed_dim: int = 32                 # common group embedding width E (paper: dense layers (32, 32))
    group_hidden: int = 32
    latent_dim: int = 128               # latent width D (paper: 128 policy / 64 discriminator)
    num_latents: int = 1
    heads: int = 4
    head_dim: int = 8
    group_order: tuple[str, ...] = ("roadgraph", "route", "lights", "agents")
    num_repeats: int = 1                # the group stack is applied this many times
    use_route: bool = True              # False: the without-route variants (route group dropped)
    ego_motion: str = "full"            # "full": [vx, vy, yaw rate]; "speed": [vx] (the discriminator);
    #                                     "dynamics": full + [ax, yaw acceleration, jerk] over the T steps given
    #                                     (a discriminator that sees how the AV moves, bench/disc_probe.py)
    route_frame: bool = False           # the AV's state relative to the route (route_frame_features) joins
    #                                     the ego group (route variants only)
    route_frame_curvature: bool = True  # measured against the route's local arc, not the vertex tangent
    #                                     (stored configs without the field: False, what they were trained on)
    lead_features: bool = False         # the gap to the car ahead on the route and to a red light's stop
    #                                     line join the ego group (``training.lead``; route-frame policies)
    pos_scale_m: float = 20.0
    speed_scale_mps: float = 10.0
    size_scale_m: float = 5.0

    def blocks(self) -> tuple[str, ...]:
        order = tuple(g for g in self.group_order if self.use_route or g != "route")
        return order * self.num_repeats


_GROUP_SPEC = {  # group -> (pose-free feature count, direction count)
    "roadgraph": (3, 1),
    "route": (1, 1),
    "lights": (4, 1),
    "agents": (3, 2),
}


class GroupEncoder(nn.Module):
    """Dense (hidden, E) + LayerNorm on the pose-free features, plus a linear layer G on the AV-frame
    geometry phi (kept linear so attention can be factorised; see the module docstring)."""

    def __init__(self, in_features: int, num_dirs: int | None, cfg: EncoderConfig):
        super().__init__()
        self.num_dirs = num_dirs
        self.dense1 = nn.Linear(in_features, cfg.group_hidden)
        self.dense2 = nn.Linear(cfg.group_hidden, cfg.embed_dim)
        self.norm = nn.LayerNorm(cfg.embed_dim)
        # num_dirs None: a pose-free group (the AV's own state), no geometry layer
        self.geometry = None if num_dirs is None else nn.Linear(5 + 2 * num_dirs, cfg.embed_dim, bias=False)

    def content(self, f: torch.Tensor) -> torch.Tensor:
        return self.norm(self.dense2(F.relu(self.dense1(f))))

    def posed(self) -> tuple[nn.Linear, int]:
        """The geometry layer and direction count (every group but the AV's own, which has no pose)."""
        if self.geometry is None or self.num_dirs is None:
            raise ValueError("a pose-free group has no geometry")
        return self.geometry, self.num_dirs

    def l2(self) -> torch.Tensor:
        weights = [self.dense1.weight, self.dense2.weight] + ([] if self.geometry is None else [self.geometry.weight])
        return cast(torch.Tensor, sum(w.square().sum() for w in weights))


@dataclass
class GroupCache:
    """One group's encoded tokens. Efficient form: ``kv[i]`` = block i's ``factored_kv`` (pose-free keys
    and values with psi and the mask folded in); naive form: ``raw`` = (pose-free features, xy, dirs).
    Leading dims (B, S', T') broadcast against the samples' (B, S, T)."""

    mask: torch.Tensor
    psi: torch.Tensor | None = None
    kv: dict[int, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)
    raw: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None


@dataclass
class StaticCache:
    """``encode_static``'s result: roadgraph and route (and the light geometry) of B scenes."""

    groups: dict[str, GroupCache]
    light_xy: torch.Tensor                 # (B, 1, 1, L, 2) scaled
    light_dirs: torch.Tensor               # (B, 1, 1, L, 1, 2)
    light_psi: torch.Tensor                # (B, 1, 1, L, P)
    lights_mask: torch.Tensor              # (B, 1, 1, L)
    naive: bool
    geometry_kv: dict[int, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)  # per block
    route_points: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None  # xy m, dir, mask (B, 1, 1, P, .)
    signs: tuple[torch.Tensor, torch.Tensor] | None = None   # sign lines (B, 1, 1, G, 4) m and mask (B, 1, 1, G)


@dataclass
class DynamicCache:
    """``encode_dynamic``'s result: agents and lights of B scenes over ``num_steps`` steps, (B, 1, T', ...);
    tensors that do not vary in time (the light geometry and mask) keep a time dim of 1."""

    groups: dict[str, GroupCache]
    num_steps: int
    # lead features: the raw agents (B, 1, T', N, 7), their mask (B, 1, T', N), red-or-yellow and yellow
    # (B, 1, T', L), the agents' yaw rates (B, 1, T', N) (``agent_yaw_rates``)
    context: tuple[torch.Tensor, ...] | None = None

    def steps(self, start: int, stop: int) -> DynamicCache:
        if not 0 <= start < stop <= self.num_steps:
            raise ValueError(f"steps [{start}, {stop}) outside the cache's {self.num_steps} steps")

        def cut(t):
            return t[:, :, start:stop] if t is not None and t.shape[2] == self.num_steps else t

        out = {name: GroupCache(mask=cut(g.mask), psi=cut(g.psi),
                                kv={i: (cut(k), cut(v)) for i, (k, v) in g.kv.items()},
                                raw=None if g.raw is None else tuple(cut(r) for r in g.raw))
               for name, g in self.groups.items()}
        context = None if self.context is None else tuple(cut(t) for t in self.context)
        return DynamicCache(out, stop - start, context)


class SceneEncoder(nn.Module):
    """Group encoders + latent cross-attention stack, in either form (see the module docstring)."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.block_groups = cfg.blocks()
        self.groups = nn.ModuleDict({g: GroupEncoder(*_GROUP_SPEC[g], cfg) for g in GROUPS
                                     if g in self.block_groups})
        ego_in = (EGO_MOTION_FEATURES[cfg.ego_motion] + 2 + (ROUTE_FRAME_FEATURES if self.route_frame else 0)
                  + (LEAD_FEATURES if self.lead else 0))
        self.ego = GroupEncoder(ego_in, None, cfg)
        self.ego_to_latent = nn.Linear(cfg.embed_dim, cfg.latent_dim)
        self.latents = nn.Parameter(torch.randn(cfg.num_latents, cfg.latent_dim) * 0.1)
        self.blocks = nn.ModuleList([CrossAttentionBlock(cfg.latent_dim, cfg.embed_dim, cfg.heads, cfg.head_dim)
                                     for _ in self.block_groups])

    @property
    def output_dim(self) -> int:
        return self.cfg.num_latents * self.cfg.latent_dim

    @property
    def route_frame(self) -> bool:
        return self.cfg.route_frame and self.cfg.use_route

    @property
    def lead(self) -> bool:
        return self.cfg.lead_features and self.route_frame

    def group(self, name: str) -> GroupEncoder:
        return cast(GroupEncoder, self.groups[name])

    def block(self, i: int) -> CrossAttentionBlock:
        return cast(CrossAttentionBlock, self.blocks[i])

    def l2_penalty(self) -> torch.Tensor:
        return cast(torch.Tensor, sum(self.group(g).l2() for g in self.groups) + self.ego.l2())

    # -- token features ------------------------------------------------------------------------------
    def _static_raw(self, static: StaticInputs, name: str):
        sc = self.cfg.pos_scale_m
        if name == "roadgraph":
            rg = static.roadgraph
            return rg[..., 4:7], rg[..., :2] / sc, rg[..., None, 2:4], static.roadgraph_mask
        rt = static.route
        index = torch.arange(rt.shape[-2], dtype=rt.dtype, device=rt.device) / rt.shape[-2]
        return index.expand(rt.shape[:-1]).unsqueeze(-1), rt[..., :2] / sc, rt[..., None, 2:4], static.route_mask

    def _agents_raw(self, steps: StepInputs):
        a, cfg = steps.agents, self.cfg
        f = torch.stack([a[..., 4] / cfg.speed_scale_mps, a[..., 5] / cfg.size_scale_m,
                         a[..., 6] / cfg.size_scale_m], dim=-1)
        heading = a[..., 2:4]
        dirs = torch.stack([heading, heading * (a[..., 4:5] / cfg.speed_scale_mps)], dim=-2)
        return f, a[..., :2] / cfg.pos_scale_m, dirs

    @staticmethod
    def _sample_dims(t: torch.Tensor, n_tail: int) -> torch.Tensor:
        """(B, ...) -> (B, 1, 1, ...) for per-scene tensors with ``n_tail`` trailing dims."""
        return t.reshape(t.shape[0], 1, 1, *t.shape[t.dim() - n_tail:])

    # -- caches --------------------------------------------------------------------------------------
    def _factored(self, name: str, content: torch.Tensor, psi: torch.Tensor, mask: torch.Tensor) -> GroupCache:
        kv = {i: self.block(i).factored_kv(content, psi, mask) for i, g in enumerate(self.block_groups)
              if g == name}
        return GroupCache(mask=mask, psi=psi, kv=kv)

    def encode_static(self, static: StaticInputs, naive: bool = False) -> StaticCache:
        groups = {}
        for name in STATIC_GROUPS:
            if name not in self.groups:
                continue
            f, xy, dirs, mask = self._static_raw(static, name)
            f, xy, dirs, mask = (self._sample_dims(f, 2), self._sample_dims(xy, 2), self._sample_dims(dirs, 3),
                                 self._sample_dims(mask, 1))
            if naive:
                groups[name] = GroupCache(mask=mask, raw=(f, xy, dirs))
            else:
                groups[name] = self._factored(name, self.group(name).content(f), psi_features(xy, dirs), mask)
        lxy = self._sample_dims(static.lights[..., :2] / self.cfg.pos_scale_m, 2)
        ldirs = self._sample_dims(static.lights[..., None, 2:4], 3)
        geometry_kv = {} if naive else {i: self.block(i).geometry_kv(self.group(g).posed()[0].weight)
                                        for i, g in enumerate(self.block_groups)}
        route_points = ((self._sample_dims(static.route[..., :2], 2), self._sample_dims(static.route[..., 2:4], 2),
                         self._sample_dims(static.route_mask, 1)) if self.route_frame else None)
        signs = None
        if static.signs is not None and static.signs_mask is not None and static.signs.shape[1]:
            signs = (self._sample_dims(static.signs, 2), self._sample_dims(static.signs_mask, 1))
        return StaticCache(groups, lxy, ldirs, psi_features(lxy, ldirs), self._sample_dims(static.lights_mask, 1),
                           naive, geometry_kv, route_points, signs)

    def encode_dynamic(self, cache: StaticCache, steps: StepInputs) -> DynamicCache:
        """Agents and light states over T' steps, once for all samples: (B, T', ...) -> (B, 1, T', ...)."""
        groups = {}
        if "agents" in self.groups:
            f, xy, dirs = (t.unsqueeze(1) for t in self._agents_raw(steps))
            mask = steps.agents_mask.unsqueeze(1)
            if cache.naive:
                groups["agents"] = GroupCache(mask=mask, raw=(f, xy, dirs))
            else:
                groups["agents"] = self._factored("agents", self.group("agents").content(f),
                                                  psi_features(xy, dirs), mask)
        if "lights" in self.groups:
            f = steps.light_states.unsqueeze(1)                                   # (B, 1, T', L, 4)
            if cache.naive:
                groups["lights"] = GroupCache(mask=cache.lights_mask, raw=(f, cache.light_xy, cache.light_dirs))
            else:
                groups["lights"] = self._factored("lights", self.group("lights").content(f), cache.light_psi,
                                                  cache.lights_mask)
        context = None
        if self.lead:
            red = (steps.light_states[..., LIGHT_RED] + steps.light_states[..., LIGHT_YELLOW]) > 0.5
            yellow = steps.light_states[..., LIGHT_YELLOW] > 0.5
            context = (steps.agents.unsqueeze(1), steps.agents_mask.unsqueeze(1), red.unsqueeze(1),
                       yellow.unsqueeze(1), agent_yaw_rates(steps.agents, steps.agents_mask).unsqueeze(1))
        return DynamicCache(groups, steps.agents.shape[1], context)

    def lead_state(self, cache: StaticCache, dynamic: DynamicCache, av: RouteState, size: torch.Tensor,
                   speed: torch.Tensor | None = None) -> LeadState:
        """``training.lead.lead_state`` for the AV's route state (curvature geometry) at the steps of
        ``dynamic``; size (B, 2); ``speed`` (B, S, T): the lines it stops at follow the dilemma-zone rule."""
        assert cache.route_points is not None and dynamic.context is not None
        agents, agents_mask, red, yellow = dynamic.context[:4]
        lights = torch.cat([cache.light_xy * self.cfg.pos_scale_m, cache.light_dirs[..., 0, :]], -1)
        return lead_state(av, size[:, 0], cache.route_points, agents, agents_mask, lights, cache.lights_mask, red,
                          None if speed is None else yellow, speed)

    # -- encoding ------------------------------------------------------------------------------------
    def ego_features(self, motion: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
        """motion (B, S, T, 3) previous delta action, size (B, 2) -> pose-free AV features."""
        cfg = self.cfg
        v = motion / DT_S
        size = (size / cfg.size_scale_m)[:, None, None, :].expand(*motion.shape[:-1], 2)
        if cfg.ego_motion in ("full", "dynamics"):
            kin = torch.stack([v[..., 0] / cfg.speed_scale_mps, v[..., 1] / cfg.speed_scale_mps, v[..., 2]], -1)
        else:
            kin = v[..., :1] / cfg.speed_scale_mps
        if cfg.ego_motion == "dynamics":          # differences along the T steps (the first repeats: zero)
            acc = torch.diff(v, dim=-2, prepend=v[..., :1, :]) / DT_S
            jerk = torch.diff(acc[..., 0], dim=-1, prepend=acc[..., :1, 0]) / DT_S
            kin = torch.cat([kin, torch.stack([acc[..., 0] / ACCEL_SCALE_MPS2, acc[..., 2],
                                               jerk / JERK_SCALE_MPS3], -1)], -1)
        return torch.cat([kin, size], dim=-1)

    def forward(self, cache: StaticCache, dynamic: DynamicCache, pose: torch.Tensor, motion: torch.Tensor,
                size: torch.Tensor, route: RouteState | None = None, lead: LeadState | None = None) -> torch.Tensor:
        """Latents (B, S, T, L*D) for AV poses (B, S, T, 3) (scene frame), motions (B, S, T, 3), size (B, 2).
        ``dynamic`` has T' = T steps or 1 (broadcast). ``route``: the route state at ``pose`` in the curvature
        geometry when the caller has it (the lane prior's), else computed here; ``lead`` likewise (the
        longitudinal prior's)."""
        cfg = self.cfg
        ego_f = self.ego_features(motion, size)
        if self.route_frame:
            assert cache.route_points is not None
            if route is None and (self.lead or cfg.route_frame_curvature):
                route = route_state(pose, *cache.route_points)
            own = route if cfg.route_frame_curvature else route_state(pose, *cache.route_points, curvature=False)
            assert own is not None
            ego_f = torch.cat([ego_f, features_of(own)], dim=-1)
            if self.lead:
                assert route is not None
                lead = lead if lead is not None else self.lead_state(cache, dynamic, route, size)
                ego_f = torch.cat([ego_f, LEAD_INPUT_GAIN * lead_features(lead, motion[..., 0] / DT_S)], dim=-1)
        ego = self.ego.content(ego_f)
        z = self.latents + self.ego_to_latent(ego).unsqueeze(-2)                   # (B, S, T, L, D)
        scaled = torch.cat([pose[..., :2] / cfg.pos_scale_m, pose[..., 2:]], dim=-1)
        groups = {**cache.groups, **dynamic.groups}
        if cache.naive:
            tokens = {}
            for name in dict.fromkeys(self.block_groups):
                f, xy, dirs = cast(tuple[torch.Tensor, torch.Tensor, torch.Tensor], groups[name].raw)
                phi = phi_features(xy, dirs, scaled.unsqueeze(-2))                 # (B, S, T, n, F)
                tokens[name] = self.group(name).content(f) + self.group(name).posed()[0](phi)
            for i, name in enumerate(self.block_groups):
                z = self.block(i).attend_naive(z, tokens[name], groups[name].mask)
        else:
            frame = frame_matrix(scaled, num_dirs=2)                               # (B, S, T, 9, 10)
            for i, name in enumerate(self.block_groups):
                enc = self.group(name)
                nf = 5 + 2 * enc.posed()[1]
                k, v = groups[name].kv[i]
                z = self.block(i).attend_factored(z, k, v, frame[..., :nf, :nf + 1], *cache.geometry_kv[i])
        return z.flatten(-2)
