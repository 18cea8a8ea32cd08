"""The AV's state relative to the goal route (lateral offset, heading error): the features a lane keeper
steers by, joined to the ego group of route-frame policies (``EncoderConfig.route_frame``) and mirrored node
by node in the fused ONNX step (``export.fused_step.route_frame_nodes``)."""

from __future__ import annotations

import torch

ROUTE_FRAME_FEATURES = 3
ROUTE_OFFSET_SCALE_M = 2.0


def route_frame_features(pose: torch.Tensor, xy: torch.Tensor, dirs: torch.Tensor, mask: torch.Tensor,
                         curvature: bool = True) -> torch.Tensor:
    """The AV's state relative to the goal route, what a lane keeper steers by: with k the route point
    nearest the AV (scene frame, metres), [tanh(lateral offset / 2 m), sin(heading error), cos(heading
    error) - 1], zeros when the route has no points. pose (B, S, T, 3); xy, dirs (B, 1, 1, P, 2); mask
    (B, 1, 1, P) -> (B, S, T, 3).

    ``curvature`` (new models): the offset is the signed distance to the polygon through the route points
    k - 1, k, k + 1 (neighbours clamped to the valid points; the nearer of its two chords), and the heading
    error is measured against the tangent of the circle through those three points at the AV
    (t = (xy_{k+1} - xy_{k-1}) / |.|, the points being equally spaced, rotated by kappa u, kappa the
    Menger curvature, u = dot(t, pose - xy_k)). The packed directions are the headings of 2 m map segments
    and jump by up to 0.4 rad in tight junction turns, so both use positions only. On the expert's own
    turning steps (128 train segments): offset median 0.06 m / p90 0.20 m, heading error median 0.007 rad.
    Without it
    (models trained before) the line through k along dir_k: on curves that reads an AV exactly on its lane
    as 0.26 m off (median while turning, 0.50 m p90; correlation +0.85 with the expert's heading change),
    so the offset said "turn" rather than "steer back" and the policy learned no lane keeping from it.

    Why the features at all: the attention reads a 0.5 m offset as a 2.5 % change of one token's scaled
    position among 500 and learned no response to it (``planner diagnose``: 1e-5 rad/step per 0.5 m). The
    index choice is piecewise constant; the features are differentiable in the pose."""
    d2 = (xy - pose[..., None, :2]).square().sum(-1) + (~mask).to(pose.dtype) * 1e12      # (B, S, T, P)
    k = d2.argmin(-1, keepdim=True)                                                    # (B, S, T, 1)

    def pick(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        shape = (*idx.shape[:-1], 1, 2)
        return torch.gather(t.expand(*pose.shape[:-1], *t.shape[-2:]), -2,
                            idx.unsqueeze(-1).expand(shape))[..., 0, :]

    p, e = pick(xy, k), pick(dirs, k)
    w = pose[..., :2] - p
    offset = e[..., 0] * w[..., 1] - e[..., 1] * w[..., 0]
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    sin_err, cos_err = s * e[..., 0] - c * e[..., 1], c * e[..., 0] + s * e[..., 1]
    if curvature:
        last = (mask.sum(-1, keepdim=True) - 1).clamp(min=0).expand_as(k)              # (B, S, T, 1)
        a, c3 = pick(xy, (k - 1).clamp(min=0)), pick(xy, torch.minimum(k + 1, last))
        offset = _polygon_offset(pose[..., :2], a, p, c3)
        chord = c3 - a
        span = chord.norm(dim=-1, keepdim=True)
        e = torch.where(span > 1e-3, chord / span.clamp(min=1e-3), e)                  # the circle's tangent
        ab, bc = p - a, c3 - p
        kappa = 2.0 * (ab[..., 0] * bc[..., 1] - ab[..., 1] * bc[..., 0]) / (
            ab.norm(dim=-1) * bc.norm(dim=-1) * span[..., 0]).clamp(min=1e-6)           # Menger curvature
        th = kappa * (e[..., 0] * w[..., 0] + e[..., 1] * w[..., 1])                  # kappa * along-track u
        ca, sa = torch.cos(th), torch.sin(th)
        ex, ey = e[..., 0] * ca - e[..., 1] * sa, e[..., 0] * sa + e[..., 1] * ca       # tangent at the AV
        sin_err, cos_err = s * ex - c * ey, c * ex + s * ey
    valid = mask.any(-1).to(pose.dtype)                                                # (B, 1, 1)
    return torch.stack([torch.tanh(offset / ROUTE_OFFSET_SCALE_M), sin_err, cos_err - 1.0], -1) * valid[..., None]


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
