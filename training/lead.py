"""What a car-following model reads, as ego features: the gap along the goal route to the nearest car in the
route's corridor ahead and that car's speed, and the gap to the next red (or yellow) light on the route.
Joined to the ego group of policies with ``EncoderConfig.lead_features``; mirrored node by node in the fused
ONNX step (``export.prior_nodes.lead_nodes``).

Why: with lateral control solved by the lane-keeping prior, the shipped policy's remaining failures are speed
errors against other cars (``planner diagnose``: 8.2 % of segments it hit something while > 2 m/s faster
than its log, 5.9 % it was hit from behind while far behind its log). IDM, which the expert runs, brakes on
exactly these quantities; the attention over 16 agent tokens and 12 light tokens has to find the one car in
the AV's own lane and measure its gap along a curved route, which it has not learned at our compute (the
same story as the lateral offset, which it did not learn until it was given as a feature).

Every quantity is measured along the route (``training.route_frame.route_state`` of the AV, the agents and
the stop lines against the same route points), so the lead in a turn is the car ahead on the route, not the
nearest car in front of the bumper."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from core.planning.sign_memory import (
    ALIGNED_COS,
    RANGE_M,
    SIGN_CLEAR_GAP_M,
    SIGN_CLEAR_MPS,
    STILL_MPS,
    STOP_LINE_CORRIDOR_M,
)
from core.scene import DT_S
from core.sim.driver import MAX_BRAKE_MPS2
from core.sim.world import CONFLICT_HORIZON_S, CONFLICT_MARGIN_M, STOP_SIGN_WAIT_S, WINDOW_M, YIELD_BUFFER_M
from training.route_frame import RouteState, route_state

LEAD_FEATURES = 6
CORRIDOR_M = 1.75          # |lateral offset| of a car's centre from the route: the AV's lane (lanes ~3.5 m)
# a stop line (or a car) within 45 deg of the route's direction is on it (ALIGNED_COS); beyond RANGE_M (4 s at the
# 50 km/h limit) no lead; the sign constants live with the service's replay of the same rule
GAP_SCALE_M = 20.0
SPEED_SCALE_MPS = 10.0
_FAR = 1e4
# the features enter the ego layer at this gain: Adam moves every weight by about the learning rate per step,
# so the zero-initialised columns of a policy widened with them (``--init-from``) reach a useful size ten times
# sooner than at gain 1, while the pretrained columns move as before (measured: at gain 1 and lr 1e-4 their
# norms were 0.004-0.014 after 100 steps against 1.3 for the route-frame columns)
INPUT_GAIN = 10.0
# the longitudinal prior (``PolicyConfig.idm_prior``): IDM at the middle of the expert's parameter ranges
# (``core.sim.driver.DriverParams.sample``); its desired speed is the mean speed factor times the towns'
# 50 km/h limit (the CARLA files carry no other)
IDM_ACCEL_MPS2, IDM_DECEL_MPS2, IDM_HEADWAY_S, IDM_MIN_GAP_M = 1.6, 2.0, 1.5, 2.75
IDM_DESIRED_SPEED_MPS = 0.925 * 50 / 3.6
# stop and yield signs, as the expert treats them (``core.sim.world``): stop at the line, stand still for
# STOP_SIGN_WAIT_S, then go; a sign counts as stopped at within SIGN_CLEAR_GAP_M of its line below
# SIGN_CLEAR_MPS, and standing still is below STILL_MPS (all from ``core.planning.sign_memory``)
SIGN_STATE = 2             # the carried state: [seconds standing still, route arc of the last sign cleared]
# curves, as the expert takes them: its desired speed is capped by sqrt(a_lat / curvature) of the path ahead,
# reachable with comfortable braking (a_lat the middle of its [1.8, 2.8] m/s^2, the braking IDM's b)
CURVE_LAT_ACCEL_MPS2, CURVE_PREVIEW_M = 2.3, 60.0
# lights, as the expert obeys them (``core.sim.world``): it stops for a yellow line only when that takes at most
# its yellow deceleration (the middle of its [2.5, 4.0] m/s^2), for a red one up to 5 m/s^2 (or when it stands
# at the line), and otherwise drives through
LIGHT_YELLOW_DECEL_MPS2, LIGHT_RED_DECEL_MPS2 = 3.25, 5.0
NO_SIGN_CLEARED = -_FAR
# conflicts with crossing and merging traffic, as the expert yields (``core.sim.world._yield_gaps``): each
# agent's path ahead, here its constant-velocity extrapolation (the expert reads the true paths of the cars it
# simulates; a policy sees only their states), in YIELD_POINTS points over its reach
YIELD_POINTS = 16
YIELD_TIE_S = 0.1          # the expert yields when it reaches the shared spot more than this later
YIELD_MIN_REACH_M = 8.0
# with ``PolicyConfig.yield_turning`` the path bends at the agent's yaw rate over the last step, as a
# constant-curvature arc (|curvature| at most YIELD_MAX_CURVATURE: a 5 m turn radius)
YIELD_MAX_CURVATURE = 0.2


def _on_route(xy: torch.Tensor, dirs: torch.Tensor, mask: torch.Tensor, pose: torch.Tensor) -> RouteState:
    """``route_state`` of objects (..., N, 3) against route points (B, 1, 1, P, 2) (curvature geometry)."""
    return route_state(pose, xy.unsqueeze(-3), dirs.unsqueeze(-3), mask.unsqueeze(-2))


class LeadState(NamedTuple):
    """What a car-following model reads, all (B, S, T): has a lead (bool), its bumper gap along the route (m;
    ``_FAR`` without one), its speed along the route (m/s; 0 without), has a red or yellow stop line ahead
    (bool) and the AV centre's distance to it along the route (m; ``_FAR`` without); the same two for the
    nearest such line the AV stops at (``lead_state``'s dilemma-zone rule; without it, every one)."""

    has: torch.Tensor
    gap: torch.Tensor
    speed: torch.Tensor
    has_red: torch.Tensor
    line: torch.Tensor
    has_stop: torch.Tensor
    stop_line: torch.Tensor


def lead_state(av: RouteState, av_length: torch.Tensor,
               route: tuple[torch.Tensor, torch.Tensor, torch.Tensor], agents: torch.Tensor,
               agents_mask: torch.Tensor, lights: torch.Tensor, lights_mask: torch.Tensor,
               red: torch.Tensor, yellow: torch.Tensor | None = None, av_speed: torch.Tensor | None = None
               ) -> LeadState:
    """The lead and the red light of the AV (B, S, T).

    av: the AV's ``route_state`` (curvature geometry) (B, S, T); av_length (B,);
    route: the route points (xy, dirs, mask) (B, 1, 1, P, .); agents (B, 1, T, N, 7) [x, y, cos, sin, speed,
    length, width] and agents_mask (B, 1, T, N) at the same steps; lights (B, 1, 1, L, 4) [x, y, dx, dy] of
    the stop lines, lights_mask (B, 1, 1, L); red (B, 1, T, L): the light is red or yellow then.

    A lead: a valid agent whose centre is within 1.75 m of the route, heading within 45 deg of it, ahead
    of the AV along the route (centre to centre), bumper gap below 60 m; the nearest such. A red light: a
    red or yellow stop line within 1.5 m of the route, facing along it, from 1 m behind the AV's centre to
    60 m ahead.

    With ``yellow`` (B, 1, T, L) (the yellow ones of ``red``) and the AV's speed ``av_speed`` (B, S, T) m/s,
    the line it stops at follows the expert's dilemma-zone rule, without its memory of a decision: a yellow
    line when stopping before it takes at most ``LIGHT_YELLOW_DECEL_MPS2`` (v^2 / 2 gap, the bumper gap as
    the expert measures it: line - front - 0.5 m), a red one up to ``LIGHT_RED_DECEL_MPS2`` or when the AV
    stands (< 1 m/s) at most 0.5 m past it; the others it drives through.

    Why: the prior stopped at every red or yellow line, where the expert, too close to stop, drove on; a
    follower on its log then ran into the AV (``planner diagnose``'s "not its fault, slower than the log":
    3 of the 7 such collisions in 512 validation segments had the light as the binding term)."""
    xy, dirs, mask = route
    heading = torch.atan2(agents[..., 3], agents[..., 2])
    on = _on_route(xy, dirs, mask, torch.cat([agents[..., :2], heading[..., None]], -1))      # (B, 1, T, N)
    ahead = on.along - av.along[..., None]                                                  # (B, S, T, N)
    gap = ahead - 0.5 * (agents[..., 5] + av_length.view(-1, 1, 1, 1))
    cand = (agents_mask & (on.offset.abs() < CORRIDOR_M) & (on.cos_err > ALIGNED_COS) & (on.valid > 0)
            & (ahead > 0) & (gap < RANGE_M))
    g, idx = torch.where(cand, gap, torch.full_like(gap, _FAR)).min(-1)                     # (B, S, T)
    has = cand.any(-1)
    lead_v = torch.gather((agents[..., 4] * on.cos_err).expand_as(gap), -1, idx[..., None])[..., 0]

    lh = torch.atan2(lights[..., 3], lights[..., 2])
    ls = _on_route(xy, dirs, mask, torch.cat([lights[..., :2], lh[..., None]], -1))          # (B, 1, 1, L)
    to_line = ls.along - av.along[..., None]                                                # (B, S, T, L)
    stop = (red & lights_mask & (ls.offset.abs() < STOP_LINE_CORRIDOR_M) & (ls.cos_err > ALIGNED_COS)
            & (ls.valid > 0) & (to_line > -1.0) & (to_line < RANGE_M))
    gl = torch.where(stop, to_line, torch.full_like(to_line, _FAR)).min(-1).values
    obey, gs = stop.any(-1), gl
    if yellow is not None and av_speed is not None:
        bumper = to_line - 0.5 * av_length.view(-1, 1, 1, 1) - 0.5
        need = av_speed.clamp(min=0.0)[..., None] ** 2 / (2.0 * bumper.clamp(min=0.1))
        stops = stop & torch.where(yellow, (bumper > 0.0) & (need <= LIGHT_YELLOW_DECEL_MPS2),
                                   ((bumper > 0.0) & (need <= LIGHT_RED_DECEL_MPS2))
                                   | ((bumper > -0.5) & (av_speed[..., None] < 1.0)))
        obey = stops.any(-1)
        gs = torch.where(stops, to_line, torch.full_like(to_line, _FAR)).min(-1).values
    return LeadState(has, g, lead_v * has.to(g.dtype), stop.any(-1), gl, obey, gs)


def lead_features(lead: LeadState, av_speed: torch.Tensor) -> torch.Tensor:
    """(B, S, T, 6): [has lead, tanh(gap / 20 m), lead speed / 10, (lead speed - AV speed) / 10, has red
    light, tanh(gap to its stop line / 20 m)]; a missing lead or light reads (0, 1, 0, 0) and (0, 1).
    av_speed (B, S, T) m/s."""
    hf = lead.has.to(lead.gap.dtype)
    return torch.stack([
        hf, torch.where(lead.has, torch.tanh(lead.gap.clamp(min=0.0) / GAP_SCALE_M), torch.ones_like(lead.gap)),
        lead.speed / SPEED_SCALE_MPS, hf * (lead.speed - av_speed) / SPEED_SCALE_MPS,
        lead.has_red.to(lead.line.dtype),
        torch.where(lead.has_red, torch.tanh(lead.line.clamp(min=0.0) / GAP_SCALE_M), torch.ones_like(lead.line))],
        -1)


def idm_accel(v: torch.Tensor, gap: torch.Tensor, dv: torch.Tensor,
              v0: torch.Tensor | float = IDM_DESIRED_SPEED_MPS) -> torch.Tensor:
    """IDM (``core.sim.driver.idm_accel``) with the prior's parameters: speed v, bumper gap, approach rate dv,
    desired speed v0."""
    s_star = IDM_MIN_GAP_M + (v * IDM_HEADWAY_S + v * dv / (2.0 * math.sqrt(IDM_ACCEL_MPS2 * IDM_DECEL_MPS2))
                              ).clamp(min=0.0)
    free = 1.0 - (v / v0) ** 4
    return IDM_ACCEL_MPS2 * (free - (s_star / gap.clamp(min=0.1)) ** 2)


def agent_yaw_rates(agents: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Each agent's heading change from the step before over DT_S (rad/s), (..., T, N) from agents (..., T, N, 7)
    [x, y, cos, sin, ...] and mask (..., T, N); 0 at the first step and where either step is padding."""
    c, s = agents[..., 2], agents[..., 3]
    # atan of the tangent (ONNX has no Atan2): a heading change below 90 deg in one step
    turn = torch.atan((s[..., 1:, :] * c[..., :-1, :] - c[..., 1:, :] * s[..., :-1, :])
                      / (c[..., 1:, :] * c[..., :-1, :] + s[..., 1:, :] * s[..., :-1, :]).clamp(min=1e-6)) / DT_S
    turn = torch.where(mask[..., 1:, :] & mask[..., :-1, :], turn, torch.zeros_like(turn))
    return torch.cat([torch.zeros_like(turn[..., :1, :]), turn], -2)


def yield_gap(av: RouteState, av_speed: torch.Tensor, av_size: torch.Tensor,
              route: tuple[torch.Tensor, torch.Tensor, torch.Tensor], agents: torch.Tensor,
              agents_mask: torch.Tensor, yaw_rate: torch.Tensor | None = None) -> torch.Tensor:
    """The bumper gap (B, S, T) to the nearest conflict the AV yields at (``yield_gaps``, min over agents)."""
    return yield_gaps(av, av_speed, av_size, route, agents, agents_mask, yaw_rate).min(-1).values


def agent_paths(agents: torch.Tensor, dist: torch.Tensor, yaw_rate: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Points (..., N, K, 2) and headings (..., N, K) of each agent's path at distances ``dist`` (..., N, K) along
    it, from agents (..., N, 7): straight along its heading, or with ``yaw_rate`` (..., N) rad/s an arc of
    curvature yaw rate / max(speed, 1 m/s) (clamped to YIELD_MAX_CURVATURE): the chord to arc length d has
    length d sinc(kappa d / 2) and points half the turn ahead."""
    heading = torch.atan2(agents[..., 3], agents[..., 2])[..., None]                     # (..., N, 1)
    if yaw_rate is None:
        return agents[..., None, :2] + dist[..., None] * agents[..., None, 2:4], heading.expand_as(dist)
    kappa = (yaw_rate / agents[..., 4].clamp(min=1.0)).clamp(-YIELD_MAX_CURVATURE, YIELD_MAX_CURVATURE)
    half = 0.5 * kappa[..., None] * dist                                                  # (..., N, K)
    small = half.abs() < 1e-4
    sinc = torch.where(small, torch.ones_like(half), torch.sin(half) / torch.where(small, torch.ones_like(half), half))
    chord, ch, sh = dist * sinc, torch.cos(half), torch.sin(half)
    c, s = agents[..., 2:3], agents[..., 3:4]                # the chord's direction: the heading turned by half
    pts = agents[..., None, :2] + chord[..., None] * torch.stack([c * ch - s * sh, s * ch + c * sh], -1)
    return pts, heading + 2.0 * half


def yield_gaps(av: RouteState, av_speed: torch.Tensor, av_size: torch.Tensor,
               route: tuple[torch.Tensor, torch.Tensor, torch.Tensor], agents: torch.Tensor,
               agents_mask: torch.Tensor, yaw_rate: torch.Tensor | None = None) -> torch.Tensor:
    """Per agent (B, S, T, N), the bumper gap to the spot where the route first meets the path of an agent that
    reaches it sooner (``_FAR``: none), the expert's conflict rule without its memory: whoever reaches the shared spot
    later yields, and stops ``YIELD_BUFFER_M`` short of it.

    av: the AV's route state (curvature geometry) (B, S, T); av_speed (B, S, T) m/s; av_size (B, 2) [length,
    width]; route points (B, 1, 1, P, .); agents (B, 1, T, N, 7) [x, y, cos, sin, speed, length, width] with
    agents_mask (B, 1, T, N). Each agent's path: YIELD_POINTS points from its centre along its heading over
    max(speed * 6 s, 8 m) + its length (at most 60 m); with ``yaw_rate`` (B, 1, T, N) an arc bending at it
    (``agent_paths``). A conflict: a path point within (widths / 2 + 0.4 m)
    of the route, on the route ahead of the AV's centre within the AV's own reach (the same rule) and before
    the route's end. Agents in the AV's lane heading along it (a lead or a follower: car following, as the
    expert excludes them) have none. Times: distance / max(speed, 1 m/s) on both sides.

    Why: Table 1's progress ratio (112.5 %) and the AV's collisions while ahead of and faster than its log
    (``planner diagnose``: 2.7 % of segments) are where the expert waited for crossing traffic and the prior,
    which knew only leads, lights, signs and curves, drove on."""
    xy, dirs, mask = route
    length, width = av_size[:, 0].view(-1, 1, 1, 1), av_size[:, 1].view(-1, 1, 1, 1)
    v_j, len_j, wid_j = agents[..., 4], agents[..., 5], agents[..., 6]                     # (B, 1, T, N)
    heading = torch.atan2(agents[..., 3], agents[..., 2])
    me = _on_route(xy, dirs, mask, torch.cat([agents[..., :2], heading[..., None]], -1))
    following = (me.offset.abs() < CORRIDOR_M) & (me.cos_err > ALIGNED_COS) & (me.valid > 0)
    reach_j = (v_j.clamp(min=0.0) * CONFLICT_HORIZON_S).clamp(min=YIELD_MIN_REACH_M) + len_j
    dist_j = reach_j.clamp(max=WINDOW_M)[..., None] * torch.linspace(0.0, 1.0, YIELD_POINTS,
                                                                     dtype=agents.dtype)  # (B, 1, T, N, K)
    pts, path_heading = agent_paths(agents, dist_j, yaw_rate)
    n, k = pts.shape[-3], pts.shape[-2]
    flat = torch.cat([pts, path_heading[..., None]], -1).flatten(-3, -2)
    on = _on_route(xy, dirs, mask, flat)                                                # (B, 1, T, N * K)
    along, offset = on.along.unflatten(-1, (n, k)), on.offset.unflatten(-1, (n, k))
    chord = (xy[..., 1:, :] - xy[..., :-1, :]).norm(dim=-1) * (mask[..., 1:] & mask[..., :-1])
    route_end = chord.sum(-1)[..., None, None]                                           # (B, 1, 1, 1, 1)
    d_i = along - av.along[..., None, None]                                              # (B, S, T, N, K)
    reach_av = (av_speed.clamp(min=0.0) * CONFLICT_HORIZON_S).clamp(min=YIELD_MIN_REACH_M) + length[..., 0]
    thr = 0.5 * (width + wid_j) + CONFLICT_MARGIN_M                                      # (B, 1, T, N)
    conflict = ((offset.abs() < thr[..., None]) & (on.valid.unflatten(-1, (n, k)) > 0) & (along < route_end)
                & (d_i > 0.0) & (d_i < reach_av[..., None, None])
                & (agents_mask & ~following)[..., None])
    far = torch.full_like(d_i, _FAR)
    first_i = torch.where(conflict, d_i, far).min(-1).values                             # (B, S, T, N)
    first_j = torch.where(conflict, dist_j.expand_as(d_i), far).min(-1).values
    has = conflict.any(-1)
    t_i = first_i / av_speed.clamp(min=1.0)[..., None]
    t_j = first_j / v_j.clamp(min=1.0)
    yields = has & (t_i > t_j + YIELD_TIE_S)
    gap = (first_i - 0.5 * length - 0.5 * wid_j - YIELD_BUFFER_M).clamp(min=0.0)
    return torch.where(yields, gap, torch.full_like(gap, _FAR))


def idm_prior_accel(lead: LeadState, av_speed: torch.Tensor, av_length: torch.Tensor,
                    sign_gap: torch.Tensor | None = None, v0: torch.Tensor | None = None,
                    conflict_gap: torch.Tensor | None = None) -> torch.Tensor:
    """The longitudinal prior's acceleration (B, S, T) m/s^2: IDM on the lead and on a red light's stop line
    (a standing obstacle ``IDM_MIN_GAP_M`` past the line, as the expert places it), the more cautious of the
    two, within [-MAX_BRAKE_MPS2, IDM_ACCEL_MPS2]. av_length (B,). ``sign_gap`` (B, S, T): the bumper gap
    to a sign's line the AV must stop at (``sign_scan``), a third obstacle placed the same way; ``v0``
    (B, S, T): the desired speed (``curve_speed``; default the towns' limit); ``conflict_gap`` (B, S, T): the
    bumper gap to a conflict the AV yields at (``yield_gap``), a standing obstacle there (the expert's).

    Why: the policy's own speed changes are half the expert's (teacher-forced slope of the predicted on the
    expert's acceleration 0.56, R^2 0.50), so it brakes late for stopped cars (14 of its 32 collisions in
    256 validation segments) and starts late from a stop (13 rear-ended); this prior, with the policy's
    lateral actions and no learned speed change at all, took the same segments from 87.9 to 93.4 % success
    and 31 to 17 collisions (README, "Longitudinal prior")."""
    half = 0.5 * av_length.view(-1, *([1] * (av_speed.dim() - 1)))
    line_gap = torch.where(lead.has_stop, lead.stop_line - half - 0.5 + IDM_MIN_GAP_M,
                           torch.full_like(lead.line, _FAR))
    v0_ = IDM_DESIRED_SPEED_MPS if v0 is None else v0
    a = torch.minimum(idm_accel(av_speed, lead.gap, av_speed - lead.speed, v0_),
                      idm_accel(av_speed, line_gap, av_speed, v0_))
    if sign_gap is not None:
        a = torch.minimum(a, idm_accel(av_speed, sign_gap.clamp(min=0.0) + IDM_MIN_GAP_M, av_speed, v0_))
    if conflict_gap is not None:
        a = torch.minimum(a, idm_accel(av_speed, conflict_gap, av_speed, v0_))
    return a.clamp(-MAX_BRAKE_MPS2, IDM_ACCEL_MPS2)


class SignLines(NamedTuple):
    """Stop lines of stop and yield signs against the AV, all (B, S, T, G): ``along`` the line's route arc
    (m), ``gap`` the AV's bumper gap to it as the expert measures it (line - front bumper - 0.5 m), ``on``:
    a real line within 1.5 m of the route, facing along it, between 1 m behind the bumper and 60 m ahead."""

    along: torch.Tensor
    gap: torch.Tensor
    on: torch.Tensor


def sign_lines(av: RouteState, av_length: torch.Tensor, route: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
               signs: torch.Tensor, signs_mask: torch.Tensor) -> SignLines:
    """av: the AV's route state (B, S, T); av_length (B,); route points (B, 1, 1, P, .); signs (B, 1, 1, G, 4)
    [x, y, dx, dy] (m, scene frame) with signs_mask (B, 1, 1, G)."""
    xy, dirs, mask = route
    h = torch.atan2(signs[..., 3], signs[..., 2])
    ls = _on_route(xy, dirs, mask, torch.cat([signs[..., :2], h[..., None]], -1))           # (B, 1, 1, G)
    along = ls.along.expand(*av.along.shape, ls.along.shape[-1])
    gap = along - av.along[..., None] - 0.5 * av_length.view(-1, 1, 1, 1) - 0.5
    on = (signs_mask & (ls.offset.abs() < STOP_LINE_CORRIDOR_M) & (ls.cos_err > ALIGNED_COS) & (ls.valid > 0)
          & (gap > -1.0) & (gap < RANGE_M))
    return SignLines(along, gap, on)


def sign_scan(lines: SignLines, speed: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The expert's stop-wait-go over T steps: the bumper gap (B, S, T) to the sign line the AV must stop at
    (``_FAR``: none) and the carried state (B, S, SIGN_STATE) after the last step. speed (B, S, T) m/s;
    state (B, S, SIGN_STATE) before the first step.

    At each step the still-time grows while the AV stands (else resets); the nearest line ahead not yet
    cleared is cleared once the AV has stood within 2 m of it for 1 s, and is then no obstacle any more."""
    wait, cleared = state[..., 0], state[..., 1]
    gaps = []
    for t in range(speed.shape[-1]):
        v, along, gap = speed[..., t], lines.along[..., t, :], lines.gap[..., t, :]
        wait = torch.where(v < STILL_MPS, wait + DT_S, torch.zeros_like(wait))
        open_ = lines.on[..., t, :] & (along > cleared[..., None] + 0.1)
        g, idx = torch.where(open_, gap, torch.full_like(gap, _FAR)).min(-1)
        clear = open_.any(-1) & (g < SIGN_CLEAR_GAP_M) & (v < SIGN_CLEAR_MPS) & (wait >= STOP_SIGN_WAIT_S)
        cleared = torch.where(clear, torch.gather(along, -1, idx[..., None])[..., 0], cleared)
        open_ = open_ & (along > cleared[..., None] + 0.1)
        gaps.append(torch.where(open_, gap, torch.full_like(gap, _FAR)).min(-1).values)
    return torch.stack(gaps, -1), torch.stack([wait, cleared], -1)


def initial_sign_state(like: torch.Tensor) -> torch.Tensor:
    """(..., SIGN_STATE) for ``like`` (...): not standing, no sign cleared."""
    return torch.stack([torch.zeros_like(like), torch.full_like(like, NO_SIGN_CLEARED)], -1)


def curve_speed(av: RouteState, av_length: torch.Tensor,
                route: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """The expert's curve-capped desired speed (B, S, T) m/s (``core.sim.world``): the towns' limit, capped by
    sqrt(a_lat / curvature + 2 b d) over the route points up to 60 m ahead, d their distance beyond the AV's
    front bumper (a curve's speed reachable with comfortable braking), and by sqrt(a_lat / curvature) of the
    route where the AV is. The curvature at route point i is the
    turn between the directions at i - 1 and i + 1 over the chords between them (8 m at the 4 m spacing).
    av: the AV's route state (curvature geometry); av_length (B,); route points (B, 1, 1, P, .).

    Why: the expert slows for every junction turn and the IDM prior did not (a fixed desired speed), so the
    policy's candidates entered turns fast: in the served answers where none passed verification, 45 % of
    the candidates failed its lateral-acceleration limit of 6 m/s^2 (``bench/verify_fault.py``)."""
    xy, dirs, mask = route
    chord = (xy[..., 1:, :] - xy[..., :-1, :]).norm(dim=-1)                                # (B, 1, 1, P - 1)
    s = torch.cat([torch.zeros_like(chord[..., :1]), chord.cumsum(-1)], -1)               # (B, 1, 1, P)
    a, c = dirs[..., :-2, :], dirs[..., 2:, :]
    turn = torch.acos((a * c).sum(-1).clamp(-1.0, 1.0))          # unit directions (acos: ONNX has no atan2)
    kappa = turn / (s[..., 2:] - s[..., :-2]).clamp(min=1e-3)                             # (B, 1, 1, P - 2)
    ahead = s[..., 1:-1] - av.along[..., None]                                            # (B, S, T, P - 2)
    d = (ahead - 0.5 * av_length.view(-1, 1, 1, 1)).clamp(min=0.0)
    v2 = CURVE_LAT_ACCEL_MPS2 / kappa.clamp(min=1e-4) + 2.0 * IDM_DECEL_MPS2 * d
    cand = mask[..., 2:] & mask[..., :-2] & (ahead > -2.0) & (ahead < CURVE_PREVIEW_M)
    v = torch.where(cand, v2, torch.full_like(v2, IDM_DESIRED_SPEED_MPS ** 2)).min(-1).values
    here = CURVE_LAT_ACCEL_MPS2 / (av.kappa.abs() * av.valid).clamp(min=1e-4)           # the curve the AV is in
    return torch.minimum(v, here).clamp(max=IDM_DESIRED_SPEED_MPS ** 2).sqrt()
