"""The AV's state relative to the goal route (lateral offset, heading error, the route's curvature): the
features a lane keeper steers by, joined to the ego group of route-frame policies
(``EncoderConfig.route_frame``), and the lane-keeping prior action the GMM's means are offsets from
(``PolicyConfig.lane_prior_gain``); both mirrored node by node in the fused ONNX step
(``export.prior_nodes.route_frame_nodes``)."""

from __future__ import annotations

from typing import NamedTuple

import torch

from core.scene import DT_S

ROUTE_FRAME_FEATURES = 3
ROUTE_OFFSET_SCALE_M = 2.0
PRIOR_MAX_CURVATURE = 0.25          # 1/m: a 4 m turning radius, tighter than any CARLA junction turn
PRIOR_MAX_GAIN = 0.5                # 1/m: the speed-scaled lane prior's gain at walking pace


class RouteState(NamedTuple):
    """The AV relative to the route, all (B, S, T): signed offset (m, left positive), sin and cos of the
    heading error (AV heading minus the route's), the route's curvature (1/m, left positive), the arc
    length along the route from its first point (m; the point spacing taken as half the centre triple's
    span) and valid (1 where the route has points, else 0). kappa and along: the curvature geometry only
    (0 for the vertex tangent)."""

    offset: torch.Tensor
    sin_err: torch.Tensor
    cos_err: torch.Tensor
    kappa: torch.Tensor
    along: torch.Tensor
    valid: torch.Tensor


def route_state(pose: torch.Tensor, xy: torch.Tensor, dirs: torch.Tensor, mask: torch.Tensor,
                curvature: bool = True) -> RouteState:
    """pose (B, S, T, 3); xy, dirs (B, 1, 1, P, 2); mask (B, 1, 1, P) (scene frame, metres).

    With k the route point nearest the AV and ``curvature`` (new models): the offset is the signed distance
    to the polygon through the route points c - 1, c, c + 1, c = k moved inside [1, last - 1] (the nearer
    of its two chords; the AV starts at the route's first point, where k - 1 does not exist), and the
    heading error is measured against the tangent of the circle through those three points at the AV
    (t = (xy_{c+1} - xy_{c-1}) / |.|, the points being equally spaced, rotated by kappa u, kappa the Menger
    curvature, u = dot(t, pose - xy_c)). The packed directions are the headings
    of 2 m map segments and jump by up to 0.4 rad in tight junction turns, so both use positions only. On
    the expert's own turning steps (128 train segments): offset median 0.06 m / p90 0.20 m, heading error
    median 0.007 rad. Without it (models trained before) the line through k along dir_k: on curves that
    reads an AV exactly on its lane as 0.26 m off (median while turning, 0.50 m p90; correlation +0.85 with
    the expert's heading change). The index choice is piecewise constant; the rest is differentiable."""
    d2 = (xy - pose[..., None, :2]).square().sum(-1) + (~mask).to(pose.dtype) * 1e12      # (B, S, T, P)
    k = d2.argmin(-1, keepdim=True)                                                    # (B, S, T, 1)

    def pick(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        shape = (*idx.shape[:-1], 1, 2)
        return torch.gather(t.expand(*pose.shape[:-1], *t.shape[-2:]), -2,
                            idx.unsqueeze(-1).expand(shape))[..., 0, :]

    p, e = pick(xy, k), pick(dirs, k)
    w = pose[..., :2] - p
    offset = e[..., 0] * w[..., 1] - e[..., 1] * w[..., 0]
    kappa = along = torch.zeros_like(offset)
    if curvature:
        last = (mask.sum(-1, keepdim=True) - 1).clamp(min=0).expand_as(k)              # (B, S, T, 1)
        # the triple's centre stays inside the route, so its first and last points have a curvature too
        centre = torch.where(last >= 2, torch.minimum(k, last - 1).clamp(min=1), k)
        p = pick(xy, centre)
        w = pose[..., :2] - p
        a, c3 = pick(xy, (centre - 1).clamp(min=0)), pick(xy, torch.minimum(centre + 1, last))
        offset = _polygon_offset(pose[..., :2], a, p, c3)
        chord = c3 - a
        span = chord.norm(dim=-1, keepdim=True)
        e = torch.where(span > 1e-3, chord / span.clamp(min=1e-3), e)                  # the circle's tangent
        along = centre[..., 0].to(pose.dtype) * 0.5 * span[..., 0] + (e * w).sum(-1)
        ab, bc = p - a, c3 - p
        kappa = 2.0 * (ab[..., 0] * bc[..., 1] - ab[..., 1] * bc[..., 0]) / (
            ab.norm(dim=-1) * bc.norm(dim=-1) * span[..., 0]).clamp(min=1e-6)           # Menger curvature
        th = kappa * (e[..., 0] * w[..., 0] + e[..., 1] * w[..., 1])                  # kappa * along-track u
        ca, sa = torch.cos(th), torch.sin(th)
        e = torch.stack([e[..., 0] * ca - e[..., 1] * sa, e[..., 0] * sa + e[..., 1] * ca], -1)  # tangent at AV
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    sin_err, cos_err = s * e[..., 0] - c * e[..., 1], c * e[..., 0] + s * e[..., 1]
    valid = mask.any(-1).to(pose.dtype).expand_as(offset)                              # (B, S, T)
    return RouteState(offset, sin_err, cos_err, kappa, along, valid)


def route_frame_features(pose: torch.Tensor, xy: torch.Tensor, dirs: torch.Tensor, mask: torch.Tensor,
                         curvature: bool = True) -> torch.Tensor:
    """[tanh(lateral offset / 2 m), sin(heading error), cos(heading error) - 1] (``route_state``), zeros when
    the route has no points: (B, S, T, 3).

    Why the features at all: the attention reads a 0.5 m offset as a 2.5 % change of one token's scaled
    position among 500 and learned no response to it (``planner diagnose``: 1e-5 rad/step per 0.5 m)."""
    return features_of(route_state(pose, xy, dirs, mask, curvature))


def features_of(st: RouteState) -> torch.Tensor:
    """``route_frame_features`` from a ``route_state`` the caller already has."""
    feats = torch.stack([torch.tanh(st.offset / ROUTE_OFFSET_SCALE_M), st.sin_err, st.cos_err - 1.0], -1)
    return feats * st.valid[..., None]


def lane_prior_action(motion: torch.Tensor, st: RouteState, gain: float, rate: float = 0.0) -> torch.Tensor:
    """The lane keeper's next delta action (..., 3) [dx, dy, dheading] from the previous action ``motion``
    (..., 3) and the route state (``route_state`` with curvature): keep the speed (dx = the previous dx),
    steer along the route with a critically damped correction in arc length,

        dheading = ds * clamp(kappa - g^2 offset - 2 g sin(heading error), +-PRIOR_MAX_CURVATURE),

    ds = max(dx, 0), g = ``gain`` (1/m; an offset decays over ~3 / g metres), and dy = ds * dheading / 2
    (the chord of that arc in the AV's frame). Without route points it is the previous action (residual).
    ``rate`` (1/s; 0: off): the gain becomes rate / speed within [gain, PRIOR_MAX_GAIN], so an offset decays
    in time (~3 / rate s) at every speed, not in distance, with the lateral acceleration rate^2 * offset
    bounded alike (a fixed 0.1/m took 30 m, 6 s at 5 m/s, to recover: ``planner diagnose``'s recovery test).

    Why: the policy learned no lane keeping from its features (steering response ~1e-4 rad/step to a 0.5 m
    shift where a lane keeper needs ~1e-3, ``planner diagnose``), so it drifted off the road in 26 % of
    9 s segments; the shipped policy's own actions with this prior's heading instead left the road in 0 of
    256 validation segments (README, "Lane-keeping prior"). The GMM still predicts every action: its means
    are this prior plus the head's output, so the policy can leave the lane centre (swerve, change lanes)."""
    ds = motion[..., 0].clamp(min=0.0)
    g: torch.Tensor | float = gain
    if rate:
        g = (rate * DT_S / ds.clamp(min=1e-6)).clamp(gain, PRIOR_MAX_GAIN)
    turn = (st.kappa - g * g * st.offset - 2.0 * g * st.sin_err).clamp(-PRIOR_MAX_CURVATURE, PRIOR_MAX_CURVATURE)
    dh = ds * turn
    prior = torch.stack([motion[..., 0], 0.5 * ds * dh, dh], -1)
    v = st.valid[..., None]
    return v * prior + (1.0 - v) * motion


def _polygon_offset(q: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Signed offset (left positive) of points q (..., 2) from the polygon a -> b -> c (..., 2): the
    perpendicular distance to the line of the nearer chord (nearer by the distance to the chord itself;
    the line, so points before the route's first point still read their lateral offset; a degenerate
    chord, a = b at the route's start, never wins)."""
    def chord(p0: torch.Tensor, p1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d = p1 - p0
        n2 = (d * d).sum(-1)
        r = q - p0
        t = ((r * d).sum(-1) / n2.clamp(min=1e-9)).clamp(0.0, 1.0)
        dist = (r - t.unsqueeze(-1) * d).norm(dim=-1) + (n2 < 1e-6).to(q.dtype) * 1e9
        return dist, (d[..., 0] * r[..., 1] - d[..., 1] * r[..., 0]) / n2.clamp(min=1e-9).sqrt()

    d1, v1 = chord(a, b)
    d2, v2 = chord(b, c)
    return torch.where(d1 <= d2, v1, v2)
