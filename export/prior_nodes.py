"""The policy's priors and route quantities as ONNX nodes, node for node the torch code they mirror: the route
state and route-frame features (``training.route_frame``), the lane-keeping prior, the lead features, the
longitudinal (IDM) prior and its stop-wait-go at signs (``training.lead``). ``export.fused_step`` calls them
inside the rollout's ``Loop`` body; tests/test_lead.py and tests/test_export.py check them against torch.

Split by what they depend on: whatever does not depend on the AV's pose, motion or state (the route points'
tables, ``route_table_nodes``; the agents', stop lines' and signs' projections onto the route and the
route's curvature table, ``request_nodes``) is emitted once per request in the outer graph, and the ``Loop``
body reads it as outer-scope values (the per-step ones gathered at the loop counter), as it reads the
encoder's caches; the body keeps only what follows the AV."""

from __future__ import annotations

import math

import numpy as np
from onnx import TensorProto

from core.scene import DT_S
from core.sim.driver import MAX_BRAKE_MPS2
from core.sim.world import STOP_SIGN_WAIT_S
from export.graph_builder import Builder
from training.lead import (
    _FAR,
    ALIGNED_COS,
    CORRIDOR_M,
    CURVE_LAT_ACCEL_MPS2,
    CURVE_PREVIEW_M,
    GAP_SCALE_M,
    IDM_ACCEL_MPS2,
    IDM_DECEL_MPS2,
    IDM_DESIRED_SPEED_MPS,
    IDM_HEADWAY_S,
    IDM_MIN_GAP_M,
    LIGHT_RED_DECEL_MPS2,
    LIGHT_YELLOW_DECEL_MPS2,
    RANGE_M,
    SIGN_CLEAR_GAP_M,
    SIGN_CLEAR_MPS,
    SPEED_SCALE_MPS,
    STILL_MPS,
    STOP_LINE_CORRIDOR_M,
)
from training.route_frame import PRIOR_MAX_CURVATURE, PRIOR_MAX_GAIN, ROUTE_FRAME_FEATURES, ROUTE_OFFSET_SCALE_M


def route_frame_nodes(b: Builder, pose: str, curvature: bool = True, st: dict[str, str] | None = None,
                      tables: dict[str, str] | None = None) -> str:
    """``training.route_frame.route_frame_features`` for pose (S, 1, 3) against the route points (``tables``
    of ``route_table_nodes``; None: the outer-scope model inputs ``route`` (P, 4) and ``route_mask`` (P,)):
    (S, 3). ``st``: ``route_state_nodes`` of the same geometry, if the caller has them."""
    st = st or route_state_nodes(b, pose, curvature, tables=tables)
    feats = b.op("Concat", [b.op("Tanh", [b.op("Mul", [st["offset"], b.const(1.0 / ROUTE_OFFSET_SCALE_M)])]),
                            st["sin_err"], b.op("Sub", [st["cos_err"], b.const(1.0)])], axis=2)     # (S, 1, 3)
    return b.op("Mul", [b.op("Reshape", [feats, b.shape(-1, ROUTE_FRAME_FEATURES)]), st["valid"]])


def lane_prior_nodes(b: Builder, motion: str, gain: float, st: dict[str, str], rate: float = 0.0) -> str:
    """``training.route_frame.lane_prior_action`` for the previous action ``motion`` (S, 3) and the route state
    ``st`` (``route_state_nodes`` with curvature) at the pose: (S, 3)."""
    col = b.shape(-1, 1)
    dx = b.op("Slice", [motion, b.const([0], "st", np.int64), b.const([1], "en", np.int64),
                        b.const([1], "ax", np.int64)])                                      # (S, 1)
    ds = b.op("Max", [dx, b.const(0.0)])
    if rate:                                                 # the gain rate / speed within [gain, max]
        g = b.op("Clip", [b.op("Div", [b.const(rate * DT_S), b.op("Max", [ds, b.const(1e-6)])]), b.const(gain),
                          b.const(PRIOR_MAX_GAIN)])
        g2, g_2 = b.op("Mul", [g, g]), b.op("Mul", [g, b.const(2.0)])
    else:
        g2, g_2 = b.const(gain * gain), b.const(2.0 * gain)
    turn = b.op("Sub", [b.op("Reshape", [st["kappa"], col]),
                        b.op("Add", [b.op("Mul", [b.op("Reshape", [st["offset"], col]), g2]),
                                     b.op("Mul", [b.op("Reshape", [st["sin_err"], col]), g_2])])])
    dh = b.op("Mul", [ds, b.op("Clip", [turn, b.const(-PRIOR_MAX_CURVATURE), b.const(PRIOR_MAX_CURVATURE)])])
    prior = b.op("Concat", [dx, b.op("Mul", [b.op("Mul", [ds, dh]), b.const(0.5)]), dh], axis=1)   # (S, 3)
    valid = st["valid"]                                                                      # (1,)
    return b.op("Add", [b.op("Mul", [prior, valid]), b.op("Mul", [motion, b.op("Sub", [b.const(1.0), valid])])])


def route_table_nodes(b: Builder, route: str = "route", route_mask: str = "route_mask") -> dict[str, str]:
    """What ``route_state_nodes`` needs of the route points alone (request-static: emitted once, outside the
    rollout's ``Loop``): xy, dirs (P, 2), penalty (P,) (1e12 on masked points), valid (1,) and the index of
    the last valid point ``last`` () int64."""
    ax1 = b.const([1], "ax", np.int64)
    maskf = b.op("Cast", [route_mask], to=TensorProto.FLOAT)
    last = b.op("Max", [b.op("Sub", [b.op("Cast", [b.op("ReduceSum", [maskf], keepdims=0)], to=TensorProto.INT64),
                                     b.const(1, "one", np.int64)]), b.const(0, "zero", np.int64)])
    return {"xy": b.op("Slice", [route, b.const([0], "st", np.int64), b.const([2], "en", np.int64), ax1]),
            "dirs": b.op("Slice", [route, b.const([2], "st", np.int64), b.const([4], "en", np.int64), ax1]),
            "penalty": b.op("Mul", [b.op("Sub", [b.const(1.0), maskf]), b.const(1e12)]),
            "valid": b.op("ReduceMax", [maskf, b.const([0], "ax", np.int64)], keepdims=1),
            "last": last}


def route_state_nodes(b: Builder, pose: str, curvature: bool = True, cos_sin: bool = False,
                      tables: dict[str, str] | None = None, many: bool = False) -> dict[str, str]:
    """``training.route_frame.route_state`` for pose (S, 1, 3) against the route points' ``tables``
    (``route_table_nodes``; None: built here from the outer-scope model inputs ``route`` (P, 4) and
    ``route_mask`` (P,)): offset, sin_err, cos_err (S, 1, 1), kappa and along (S, 1, 1; with ``curvature``
    only) and valid (1,). Per-row tables (``export.batched_export``: each of the S rows its own scene's
    route): xy, dirs (S, P, 2), penalty (S, P), valid (S, 1), last (S,), with ``xy_flat``, ``dirs_flat``
    (S P, 2) and ``row_offset`` (S,) = P * row. ``cos_sin``: pose is (S, 1, 4) [x, y, cos h, sin h] (agents,
    stop lines: ONNX has no atan2). ``many`` (one scene's tables, many poses: the request's agents): the
    nearest point by ``export.yield_nodes.nearest_route_point``, the same index at a fraction of the cost."""
    tab = tables or route_table_nodes(b)
    ax1, ax2 = b.const([1], "ax", np.int64), b.const([2], "ax", np.int64)
    xy, dirs, penalty = tab["xy"], tab["dirs"], tab["penalty"]
    pxy = b.op("Slice", [pose, b.const([0], "st", np.int64), b.const([2], "en", np.int64), ax2])     # (S, 1, 2)
    if many:
        from export.yield_nodes import nearest_route_point

        assert "row_offset" not in tab, "many: one scene's tables"
        qx, qy = (b.op("Slice", [pose, b.const([i], "st", np.int64), b.const([i + 1], "en", np.int64), ax2])
                  for i in (0, 1))
        k = nearest_route_point(b, qx, qy, tab)
    else:
        diff = b.op("Sub", [xy, pxy])                                              # (S, P, 2)
        d2 = b.op("Add", [b.op("ReduceSum", [b.op("Mul", [diff, diff]), ax2], keepdims=0), penalty])  # (S, P)
        k = b.op("ArgMin", [d2], axis=1, keepdims=0)                               # (S,)

    def at(t: str, idx: str) -> str:
        if "row_offset" in tab:         # per-row tables (R, P, 2): row r's point idx[r] of the flat (R P, 2)
            t, idx = tab["xy_flat" if t == xy else "dirs_flat"], b.op("Add", [idx, tab["row_offset"]])
        return b.op("Unsqueeze", [b.op("Gather", [t, idx], axis=0), ax1])           # (S, 1, 2)

    def xy_of(t: str) -> tuple[str, str]:
        x, y = b.op("Split", [t, b.const([1, 1], "split", np.int64)], "xy", n_out=2, axis=2)
        return x, y

    def cross(u: str, v: str) -> str:
        (ux, uy), (vx, vy) = xy_of(u), xy_of(v)
        return b.op("Sub", [b.op("Mul", [ux, vy]), b.op("Mul", [uy, vx])])

    def dot(u: str, v: str) -> str:
        return b.op("ReduceSum", [b.op("Mul", [u, v]), ax2], keepdims=1)            # (S, 1, 1)

    def norm(u: str) -> str:
        return b.op("Sqrt", [dot(u, u)])

    p, e = at(xy, k), at(dirs, k)
    w = b.op("Sub", [pxy, p])
    offset = cross(e, w)
    if curvature:
        one = b.const(1, "one", np.int64)
        last = tab["last"]
        centre = b.op("Where", [b.op("GreaterOrEqual", [last, b.const(2, "two", np.int64)]),
                                b.op("Max", [b.op("Min", [k, b.op("Sub", [last, one])]), one]), k])
        p = at(xy, centre)
        w = b.op("Sub", [pxy, p])
        a = at(xy, b.op("Max", [b.op("Sub", [centre, one]), b.const(0, "zero", np.int64)]))
        c3 = at(xy, b.op("Min", [b.op("Add", [centre, one]), last]))

        def chord(p0: str, p1: str) -> tuple[str, str]:
            d, r = b.op("Sub", [p1, p0]), b.op("Sub", [pxy, p0])
            n2 = dot(d, d)
            t = b.op("Clip", [b.op("Div", [dot(r, d), b.op("Max", [n2, b.const(1e-9)])]), b.const(0.0), b.const(1.0)])
            dist = b.op("Add", [norm(b.op("Sub", [r, b.op("Mul", [t, d])])),
                                b.op("Mul", [b.op("Cast", [b.op("Less", [n2, b.const(1e-6)])], to=TensorProto.FLOAT),
                                             b.const(1e9)])])
            return dist, b.op("Div", [cross(d, r), b.op("Sqrt", [b.op("Max", [n2, b.const(1e-9)])])])

        (d1, v1), (d2_, v2) = chord(a, p), chord(p, c3)
        offset = b.op("Where", [b.op("LessOrEqual", [d1, d2_]), v1, v2])
        chord_ac = b.op("Sub", [c3, a])
        span = norm(chord_ac)
        e = b.op("Where", [b.op("Greater", [span, b.const(1e-3)]),
                           b.op("Div", [chord_ac, b.op("Max", [span, b.const(1e-3)])]), e])
        index = b.op("Reshape", [b.op("Cast", [centre], to=TensorProto.FLOAT), b.shape(-1, 1, 1)])
        along = b.op("Add", [b.op("Mul", [b.op("Mul", [index, span]), b.const(0.5)]), dot(e, w)])
        ab, bc = b.op("Sub", [p, a]), b.op("Sub", [c3, p])
        kappa = b.op("Div", [b.op("Mul", [b.const(2.0), cross(ab, bc)]),
                             b.op("Max", [b.op("Mul", [b.op("Mul", [norm(ab), norm(bc)]), span]), b.const(1e-6)])])
        th = b.op("Mul", [kappa, dot(e, w)])
        ca, sa = b.op("Cos", [th]), b.op("Sin", [th])
        ex0, ey0 = xy_of(e)
        e = b.op("Concat", [b.op("Sub", [b.op("Mul", [ex0, ca]), b.op("Mul", [ey0, sa])]),
                            b.op("Add", [b.op("Mul", [ex0, sa]), b.op("Mul", [ey0, ca])])], axis=2)
    ex, ey = xy_of(e)
    if cos_sin:
        c, sn = (b.op("Slice", [pose, b.const([i], "st", np.int64), b.const([i + 1], "en", np.int64), ax2])
                 for i in (2, 3))
    else:
        heading = b.op("Slice", [pose, b.const([2], "st", np.int64), b.const([3], "en", np.int64), ax2])  # (S,1,1)
        c, sn = b.op("Cos", [heading]), b.op("Sin", [heading])
    out = {"offset": offset, "sin_err": b.op("Sub", [b.op("Mul", [sn, ex]), b.op("Mul", [c, ey])]),
           "cos_err": b.op("Add", [b.op("Mul", [c, ex]), b.op("Mul", [sn, ey])]),
           "valid": tab["valid"]}                                                  # (1,)
    if curvature:
        out["kappa"], out["along"] = kappa, along
    return out


def _row(b: Builder, t: str) -> str:                                          # (M, 1, 1) -> (1, M)
    return b.op("Reshape", [t, b.shape(1, -1)])


def _aligned_near(b: Builder, st: dict[str, str], corridor: float, mask: str) -> str:
    """mask (1, M) and the points of ``st`` (M, 1, 1) within ``corridor`` of the route, facing along it."""
    out = mask
    for cond in (b.op("Less", [b.op("Abs", [_row(b, st["offset"])]), b.const(corridor)]),
                 b.op("Greater", [_row(b, st["cos_err"]), b.const(ALIGNED_COS)]),
                 b.op("Greater", [st["valid"], b.const(0.5)])):
        out = b.op("And", [out, cond])
    return out


def request_nodes(b: Builder, tables: dict[str, str], roll_agents: str | None, roll_mask: str | None,
                  red: str | None, signs: bool = False, curve: bool = False, chord: str | None = None,
                  yellow: str | None = None
                  ) -> tuple[dict[str, str], dict[str, str]]:
    """Everything the lead features, the sign and the curve priors need that does not depend on the AV's
    pose, motion or state, emitted once per request (outside the rollout's ``Loop``; ``tables`` from
    ``route_table_nodes``): the agents' and stop lines' projections onto the route, which of them are in
    the corridor and aligned with it, the route's arc lengths and curvature. roll_agents (T + 1, N, 7),
    roll_mask (T + 1, N) and red (T + 1, L) bool: the agents and red-or-yellow lights at each rollout step
    (None: no lead features); yellow (T + 1, L) bool: the yellow ones (the dilemma-zone rule's policies).
    Returns (static names, per-step names): a per-step value is (T + 1, 1, M), the ``Loop`` body gathers
    its row at the loop counter and passes it to ``lead_nodes`` (1, M) under the same key as the static
    ones (``step_context``). ``chord``: ``route_chord_nodes``, if the caller has it (the curve prior reads
    it)."""
    ax1 = b.const([1], "ax", np.int64)

    def cols(t: str, lo: int, hi: int, axis: str) -> str:
        return b.op("Slice", [t, b.const([lo], "st", np.int64), b.const([hi], "en", np.int64), axis])

    static = {"av_len": b.op("Slice", ["size", b.const([0, 0], "st", np.int64), b.const([1, 1], "en", np.int64),
                                       b.const([0, 1], "ax", np.int64)])}                  # (1, 1)
    static["av_half"] = b.op("Mul", [static["av_len"], b.const(0.5)])
    per_step: dict[str, str] = {}
    if roll_agents is not None:
        assert roll_mask is not None and red is not None
        ax2 = b.const([2], "ax", np.int64)
        # the agents of every step on the route at once: (T + 1) N poses [x, y, cos, sin]
        per_step_shape = b.op("Concat", [b.const([-1, 1], "shape", np.int64),
                                         b.op("Slice", [b.op("Shape", [roll_mask]), b.const([1], "st", np.int64),
                                                        b.const([2], "en", np.int64)])], axis=0)  # [-1, 1, N]
        flat = b.op("Reshape", [roll_agents, b.shape(-1, 1, 7)])                                # (M, 1, 7)
        on = route_state_nodes(b, cols(flat, 0, 4, ax2), True, cos_sin=True, tables=tables, many=True)

        def steps(t: str) -> str:                                                              # -> (T + 1, 1, N)
            return b.op("Reshape", [t, per_step_shape])

        mask = steps(roll_mask)
        for cond in (b.op("Less", [b.op("Abs", [steps(on["offset"])]), b.const(CORRIDOR_M)]),
                     b.op("Greater", [steps(on["cos_err"]), b.const(ALIGNED_COS)]),
                     b.op("Greater", [on["valid"], b.const(0.5)])):
            mask = b.op("And", [mask, cond])
        per_step["agent_ok"] = mask
        per_step["agent_along"] = steps(on["along"])
        per_step["agent_half"] = b.op("Mul", [b.op("Add", [steps(cols(flat, 5, 6, ax2)), static["av_len"]]),
                                               b.const(0.5)])
        per_step["agent_speed"] = b.op("Mul", [steps(cols(flat, 4, 5, ax2)), steps(on["cos_err"])])
        # the stop lines on the route (static) and which of them are red at each step
        l_pose = b.op("Unsqueeze", [cols("lights", 0, 4, ax1), ax1])                           # (L, 1, 4)
        ls = route_state_nodes(b, l_pose, True, cos_sin=True, tables=tables)
        static["light_along"] = _row(b, ls["along"])                                            # (1, L)
        light_ok = _aligned_near(b, ls, STOP_LINE_CORRIDOR_M, _row(b, "lights_mask"))
        per_step["red_ok"] = b.op("And", [b.op("Unsqueeze", [red, ax1]), light_ok])            # (T + 1, 1, L)
        if yellow is not None:
            per_step["yellow_ok"] = b.op("Unsqueeze", [yellow, ax1])
    if signs:
        gs = route_state_nodes(b, b.op("Unsqueeze", ["signs", ax1]), True, cos_sin=True, tables=tables)
        static["sign_along"] = _row(b, gs["along"])                                             # (1, G)
        static["sign_ok"] = _aligned_near(b, gs, STOP_LINE_CORRIDOR_M, _row(b, "signs_mask"))
    if curve:
        static.update(_curve_tables(b, chord))
    return static, per_step


def lead_nodes(b: Builder, av: dict[str, str], motion: str, ctx: dict[str, str]) -> tuple[str, dict[str, str]]:
    """``training.lead.lead_features`` (S, 6) for the AV's route state ``av`` (``route_state_nodes`` with
    curvature) and previous action ``motion`` (S, 3); ``ctx``: ``request_nodes``'s values, the per-step ones
    at this step. Also returns ``training.lead.lead_state`` and the AV's speed and length as (S, 1) / (1, 1)
    names (has, gap, speed, has_red, line, has_stop, stop_line, av_speed, av_len) for ``idm_prior_nodes``."""
    ax1 = b.const([1], "ax", np.int64)
    av_along = b.op("Reshape", [av["along"], b.shape(-1, 1)])                  # (S, 1)
    av_speed = b.op("Mul", [b.op("Slice", [motion, b.const([0], "st", np.int64), b.const([1], "en", np.int64),
                                           ax1]), b.const(1.0 / DT_S)])        # (S, 1)

    def nearest(cand: str, dist: str) -> tuple[str, str, str]:
        """min over the candidates (S, M) of dist: (has (S, 1) float, value (S, 1), index (S, 1))."""
        masked = b.op("Where", [cand, dist, b.const(_FAR)])
        return (b.op("ReduceMax", [b.op("Cast", [cand], to=TensorProto.FLOAT), ax1], keepdims=1),
                b.op("ReduceMin", [masked, ax1], keepdims=1), b.op("ArgMin", [masked], axis=1, keepdims=1))

    def gap_feature(has: str, g: str) -> str:
        scaled = b.op("Tanh", [b.op("Mul", [b.op("Max", [g, b.const(0.0)]), b.const(1.0 / GAP_SCALE_M)])])
        return b.op("Where", [b.op("Greater", [has, b.const(0.5)]), scaled, b.const(1.0)])

    def both(*conds: str) -> str:
        out = conds[0]
        for c in conds[1:]:
            out = b.op("And", [out, c])
        return out

    # the lead: this step's agents (1, N) on the route
    ahead = b.op("Sub", [ctx["agent_along"], av_along])                        # (S, N)
    gap = b.op("Sub", [ahead, ctx["agent_half"]])
    cand = both(ctx["agent_ok"], b.op("Greater", [ahead, b.const(0.0)]), b.op("Less", [gap, b.const(RANGE_M)]))
    has, g, idx = nearest(cand, gap)
    lead_v = b.op("GatherElements", [b.op("Expand", [ctx["agent_speed"], b.op("Shape", [gap])]), idx],
                  axis=1)                                                      # (S, 1)
    inv = b.const(1.0 / SPEED_SCALE_MPS)
    feats = [has, gap_feature(has, g), b.op("Mul", [b.op("Mul", [has, lead_v]), inv]),
             b.op("Mul", [b.op("Mul", [has, b.op("Sub", [lead_v, av_speed])]), inv])]

    # the next red light's stop line on the route
    to_line = b.op("Sub", [ctx["light_along"], av_along])                      # (S, L)
    stop = both(ctx["red_ok"], b.op("Greater", [to_line, b.const(-1.0)]), b.op("Less", [to_line, b.const(RANGE_M)]))
    has_red, gl, _ = nearest(stop, to_line)
    feats += [has_red, gap_feature(has_red, gl)]
    has_stop, sl = has_red, gl
    if "yellow_ok" in ctx:            # the lines it stops at: the dilemma-zone rule of ``training.lead.lead_state``
        bumper = b.op("Sub", [b.op("Sub", [to_line, ctx["av_half"]]), b.const(0.5)])     # (S, L)
        v = b.op("Max", [av_speed, b.const(0.0)])
        need = b.op("Div", [b.op("Mul", [v, v]), b.op("Mul", [b.op("Max", [bumper, b.const(0.1)]), b.const(2.0)])])
        ahead = b.op("Greater", [bumper, b.const(0.0)])
        on_yellow = both(ahead, b.op("Not", [b.op("Greater", [need, b.const(LIGHT_YELLOW_DECEL_MPS2)])]))
        on_red = b.op("Or", [both(ahead, b.op("Not", [b.op("Greater", [need, b.const(LIGHT_RED_DECEL_MPS2)])])),
                             both(b.op("Greater", [bumper, b.const(-0.5)]), b.op("Less", [av_speed, b.const(1.0)]))])
        rule = b.op("Or", [both(ctx["yellow_ok"], on_yellow), both(b.op("Not", [ctx["yellow_ok"]]), on_red)])
        has_stop, sl, _ = nearest(both(stop, rule), to_line)          # (onnxruntime has no bool Where)
    raw = {"has": has, "gap": g, "speed": b.op("Mul", [has, lead_v]), "has_red": has_red, "line": gl,
           "has_stop": has_stop, "stop_line": sl,
           "av_speed": av_speed, "av_len": ctx["av_len"], "av_half": ctx["av_half"]}
    return b.op("Concat", feats, axis=1), raw                                  # (S, 6)


def idm_prior_nodes(b: Builder, motion: str, prior: str, lead: dict[str, str], st: dict[str, str],
                    sign_gap: str | None = None, v0: str | None = None, conflict_gap: str | None = None) -> str:
    """``PolicyConfig.idm_prior``: the lane prior ``prior`` (S, 3) with its dx from
    ``training.lead.idm_prior_accel`` on the raw lead state of ``lead_nodes`` (where the route is valid);
    ``sign_gap`` (S, 1) from ``sign_nodes`` (sign-prior policies), ``v0`` (S, 1) from ``curve_speed_nodes``
    (curve-prior policies), ``conflict_gap`` (S, 1) from ``export.yield_nodes`` (yield-prior policies)."""
    v = lead["av_speed"]
    vr = (b.op("Mul", [v, b.const(1.0 / IDM_DESIRED_SPEED_MPS)]) if v0 is None else b.op("Div", [v, v0]))

    def idm(gap: str, dv: str) -> str:
        s_star = b.op("Add", [b.const(IDM_MIN_GAP_M), b.op("Max", [b.op("Add", [
            b.op("Mul", [v, b.const(IDM_HEADWAY_S)]),
            b.op("Mul", [b.op("Mul", [v, dv]), b.const(1.0 / (2.0 * math.sqrt(IDM_ACCEL_MPS2 * IDM_DECEL_MPS2)))])]),
            b.const(0.0)])])
        ratio = b.op("Div", [s_star, b.op("Max", [gap, b.const(0.1)])])
        vr2 = b.op("Mul", [vr, vr])
        free = b.op("Sub", [b.const(1.0), b.op("Mul", [vr2, vr2])])
        return b.op("Mul", [b.op("Sub", [free, b.op("Mul", [ratio, ratio])]), b.const(IDM_ACCEL_MPS2)])

    line_gap = b.op("Where", [b.op("Greater", [lead["has_stop"], b.const(0.5)]),
                              b.op("Add", [b.op("Sub", [lead["stop_line"], lead["av_half"]]),
                                           b.const(IDM_MIN_GAP_M - 0.5)]), b.const(_FAR)])
    a = b.op("Min", [idm(lead["gap"], b.op("Sub", [v, lead["speed"]])), idm(line_gap, v)])
    if sign_gap is not None:
        a = b.op("Min", [a, idm(b.op("Add", [b.op("Max", [sign_gap, b.const(0.0)]), b.const(IDM_MIN_GAP_M)]), v)])
    if conflict_gap is not None:
        a = b.op("Min", [a, idm(conflict_gap, v)])
    a = b.op("Clip", [a, b.const(-MAX_BRAKE_MPS2), b.const(IDM_ACCEL_MPS2)])
    dx = b.op("Slice", [motion, b.const([0], "st", np.int64), b.const([1], "en", np.int64),
                        b.const([1], "ax", np.int64)])                                      # (S, 1)
    new_dx = b.op("Max", [b.op("Add", [dx, b.op("Mul", [a, b.const(DT_S * DT_S)])]), b.const(0.0)])
    valid = st["valid"]
    new_dx = b.op("Add", [b.op("Mul", [new_dx, valid]), b.op("Mul", [dx, b.op("Sub", [b.const(1.0), valid])])])
    rest = b.op("Slice", [prior, b.const([1], "st", np.int64), b.const([3], "en", np.int64),
                          b.const([1], "ax", np.int64)])
    return b.op("Concat", [new_dx, rest], axis=1)


def sign_nodes(b: Builder, av: dict[str, str], lead: dict[str, str], state: str, ctx: dict[str, str]
               ) -> tuple[str, str]:
    """``training.lead.sign_lines`` + one step of ``sign_scan`` for the AV's route state ``av`` (with
    curvature), its speed and length from ``lead_nodes``'s raw state, and the sign state (S, 2) [still
    seconds, route arc of the last sign cleared]; the lines' arc on the route and which of them count,
    ``ctx["sign_along"]``, ``ctx["sign_ok"]`` (1, G), come from ``request_nodes``. Returns (the bumper gap
    (S, 1) to the line to stop at, ``_FAR`` without one; the new sign state (S, 2))."""
    ax1 = b.const([1], "ax", np.int64)

    def col(t: str, i: int) -> str:
        return b.op("Slice", [t, b.const([i], "st", np.int64), b.const([i + 1], "en", np.int64), ax1])

    v, wait, cleared = lead["av_speed"], col(state, 0), col(state, 1)          # (S, 1)
    along = ctx["sign_along"]                                                  # (1, G)
    front = b.op("Add", [b.op("Reshape", [av["along"], b.shape(-1, 1)]),
                         b.op("Add", [lead["av_half"], b.const(0.5)])])
    gap = b.op("Sub", [along, front])                                          # (S, G)
    on = ctx["sign_ok"]
    for cond in (b.op("Greater", [gap, b.const(-1.0)]), b.op("Less", [gap, b.const(RANGE_M)])):
        on = b.op("And", [on, cond])
    wait = b.op("Where", [b.op("Less", [v, b.const(STILL_MPS)]), b.op("Add", [wait, b.const(DT_S)]), b.const(0.0)])

    def open_past(c: str) -> str:
        return b.op("And", [on, b.op("Greater", [along, b.op("Add", [c, b.const(0.1)])])])

    first = open_past(cleared)
    masked = b.op("Where", [first, gap, b.const(_FAR)])
    g = b.op("ReduceMin", [masked, ax1], keepdims=1)
    idx = b.op("ArgMin", [masked], axis=1, keepdims=1)
    has = b.op("Greater", [b.op("ReduceMax", [b.op("Cast", [first], to=TensorProto.FLOAT), ax1], keepdims=1),
                           b.const(0.5)])
    clear = has
    for cond in (b.op("Less", [g, b.const(SIGN_CLEAR_GAP_M)]), b.op("Less", [v, b.const(SIGN_CLEAR_MPS)]),
                 b.op("GreaterOrEqual", [wait, b.const(STOP_SIGN_WAIT_S)])):
        clear = b.op("And", [clear, cond])
    at = b.op("GatherElements", [b.op("Expand", [along, b.op("Shape", [gap])]), idx], axis=1)      # (S, 1)
    cleared = b.op("Where", [clear, at, cleared])
    gap_to_stop = b.op("ReduceMin", [b.op("Where", [open_past(cleared), gap, b.const(_FAR)]), ax1], keepdims=1)
    return gap_to_stop, b.op("Concat", [wait, cleared], axis=1)


def route_chord_nodes(b: Builder) -> str:
    """The lengths of the chords between consecutive route points (P - 1,), masked or not, from the
    outer-scope input ``route`` (P, 4): ``_curve_tables`` and ``export.yield_nodes`` (the route's end) both
    read them."""
    ax0, ax1 = b.const([0], "ax", np.int64), b.const([1], "ax", np.int64)

    def rows(t: str, lo: int, hi: int, axis: str = ax0) -> str:
        return b.op("Slice", [t, b.const([lo], "st", np.int64), b.const([hi], "en", np.int64), axis])

    xy = rows("route", 0, 2, ax1)                                                          # (P, 2)
    diff = b.op("Sub", [rows(xy, 1, 1 << 30), rows(xy, 0, -1)])
    return b.op("Sqrt", [b.op("ReduceSum", [b.op("Mul", [diff, diff]), ax1], keepdims=0)])


def _curve_tables(b: Builder, chord: str | None = None) -> dict[str, str]:
    """The route's part of ``training.lead.curve_speed`` (request-static), from the outer-scope inputs
    ``route`` (P, 4) and ``route_mask``: the arc length of the inner points ``curve_s`` (1, P - 2), their
    a_lat / curvature ``curve_v2`` (1, P - 2) and mask ``curve_mask`` (1, P - 2). ``chord``:
    ``route_chord_nodes``, if the caller has it."""
    ax0, ax1 = b.const([0], "ax", np.int64), b.const([1], "ax", np.int64)

    def rows(t: str, lo: int, hi: int, axis: str = ax0) -> str:
        return b.op("Slice", [t, b.const([lo], "st", np.int64), b.const([hi], "en", np.int64), axis])

    dirs = rows("route", 2, 4, ax1)                                                        # (P, 2)
    big = 1 << 30
    chord = chord or route_chord_nodes(b)                                                  # (P - 1,)
    s = b.op("Concat", [b.const([0.0]), b.op("CumSum", [chord, b.const(0, "ax", np.int64)])], axis=0)  # (P,)
    dot = b.op("ReduceSum", [b.op("Mul", [rows(dirs, 0, -2), rows(dirs, 2, big)]), ax1], keepdims=0)
    turn = b.op("Acos", [b.op("Clip", [dot, b.const(-1.0), b.const(1.0)])])
    kappa = b.op("Div", [turn, b.op("Max", [b.op("Sub", [rows(s, 2, big), rows(s, 0, -2)]), b.const(1e-3)])])
    mask = b.op("And", [rows("route_mask", 2, big), rows("route_mask", 0, -2)])
    return {"curve_s": b.op("Reshape", [rows(s, 1, -1), b.shape(1, -1)]),
            "curve_v2": b.op("Reshape", [b.op("Div", [b.const(CURVE_LAT_ACCEL_MPS2),
                                                      b.op("Max", [kappa, b.const(1e-4)])]), b.shape(1, -1)]),
            "curve_mask": b.op("Reshape", [mask, b.shape(1, -1)])}


def curve_speed_nodes(b: Builder, av: dict[str, str], lead: dict[str, str], ctx: dict[str, str]) -> str:
    """``training.lead.curve_speed`` (S, 1) for the AV's route state ``av`` (with curvature) and its length
    from ``lead_nodes``'s raw state, against the route's curvature table in ``ctx`` (``request_nodes`` with
    ``curve``)."""
    ax1 = b.const([1], "ax", np.int64)
    ahead = b.op("Sub", [ctx["curve_s"], b.op("Reshape", [av["along"], b.shape(-1, 1)])])      # (S, P - 2)
    d = b.op("Max", [b.op("Sub", [ahead, lead["av_half"]]), b.const(0.0)])
    v2 = b.op("Add", [ctx["curve_v2"], b.op("Mul", [d, b.const(2.0 * IDM_DECEL_MPS2)])])
    cand = b.op("And", [ctx["curve_mask"], b.op("And", [b.op("Greater", [ahead, b.const(-2.0)]),
                                                        b.op("Less", [ahead, b.const(CURVE_PREVIEW_M)])])])
    top = IDM_DESIRED_SPEED_MPS ** 2
    v = b.op("ReduceMin", [b.op("Where", [cand, v2, b.const(top)]), ax1], keepdims=1)          # (S, 1)
    k_here = b.op("Mul", [b.op("Abs", [b.op("Reshape", [av["kappa"], b.shape(-1, 1)])]), av["valid"]])
    here = b.op("Div", [b.const(CURVE_LAT_ACCEL_MPS2), b.op("Max", [k_here, b.const(1e-4)])])
    return b.op("Sqrt", [b.op("Min", [b.op("Min", [v, here]), b.const(top)])])
