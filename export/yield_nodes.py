"""The yield part of the longitudinal prior (``training.lead.yield_gap``) as ONNX nodes: what does not follow the
AV (the agents' constant-velocity paths projected onto the route, which path points come close enough to it)
once per request before the rollout's ``Loop`` (``yield_request_nodes``), the AV's side in the ``Loop`` body
(``yield_nodes``); tests/test_yield_prior.py checks it against torch through a real rollout."""

from __future__ import annotations

import numpy as np
from onnx import TensorProto

from core.sim.world import CONFLICT_HORIZON_S, CONFLICT_MARGIN_M, WINDOW_M, YIELD_BUFFER_M
from export.graph_builder import Builder
from export.prior_nodes import route_state_nodes
from training.lead import _FAR, YIELD_MIN_REACH_M, YIELD_POINTS, YIELD_TIE_S


def _sl(b: Builder, t: str, lo: int, hi: int, axis: int) -> str:
    return b.op("Slice", [t, b.const([lo], "st", np.int64), b.const([hi], "en", np.int64),
                          b.const([axis], "ax", np.int64)])


def yield_request_nodes(b: Builder, tables: dict[str, str], roll_agents: str, roll_mask: str, agent_ok: str
                        ) -> dict[str, str]:
    """Per-step values (T + 1, 1, M) for ``yield_nodes`` from the agents at each rollout step, roll_agents
    (T + 1, N, 7) and roll_mask (T + 1, N), and ``agent_ok`` (T + 1, 1, N): the agents in the AV's lane heading
    along the route (``prior_nodes.request_nodes``: car following, no conflict). M = N K for the path points
    (their route arc ``yield_along``; ``yield_ok``, bool as the batched graph types a value by its key: within
    half the widths + 0.4 m of the route before its end, of an agent that may claim a conflict;
    ``yield_dist``: the distance along the agent's path), M = N for the agents (``yield_vj``: speed floored at 1 m/s; ``yield_half``: half the width + the buffer)."""
    n_pts = YIELD_POINTS
    v_j, len_j, wid_j = (_sl(b, roll_agents, i, i + 1, 2) for i in (4, 5, 6))                # (T + 1, N, 1)
    reach = b.op("Min", [b.op("Add", [b.op("Max", [b.op("Mul", [b.op("Max", [v_j, b.const(0.0)]),
                                                                 b.const(CONFLICT_HORIZON_S)]),
                                                   b.const(YIELD_MIN_REACH_M)]), len_j]), b.const(WINDOW_M)])
    dist = b.op("Mul", [reach, b.const(np.linspace(0.0, 1.0, n_pts).reshape(1, 1, -1))])       # (T + 1, N, K)
    c, s = _sl(b, roll_agents, 2, 3, 2), _sl(b, roll_agents, 3, 4, 2)
    px = b.op("Add", [_sl(b, roll_agents, 0, 1, 2), b.op("Mul", [dist, c])])
    py = b.op("Add", [_sl(b, roll_agents, 1, 2, 2), b.op("Mul", [dist, s])])
    shape = b.op("Shape", [px])
    ax3 = b.const([3], "ax", np.int64)
    pts = b.op("Concat", [b.op("Unsqueeze", [t, ax3]) for t in
                          (px, py, b.op("Expand", [c, shape]), b.op("Expand", [s, shape]))], axis=3)  # (T+1, N, K, 4)
    on = route_state_nodes(b, b.op("Reshape", [pts, b.shape(-1, 1, 4)]), True, cos_sin=True, tables=tables)
    flat = b.shape(0, 1, -1)

    def per_step(t: str, like: str = px) -> str:                            # (T + 1) N K values -> (T + 1, 1, N K)
        return b.op("Reshape", [b.op("Reshape", [t, b.op("Shape", [like])]), flat])

    xy = _sl(b, "route", 0, 2, 1)
    diff = b.op("Sub", [_sl(b, xy, 1, 1 << 30, 0), _sl(b, xy, 0, -1, 0)])
    pair = b.op("Cast", [b.op("And", [_sl(b, "route_mask", 1, 1 << 30, 0), _sl(b, "route_mask", 0, -1, 0)])],
                to=TensorProto.FLOAT)
    chord = b.op("Sqrt", [b.op("ReduceSum", [b.op("Mul", [diff, diff]), b.const([1], "ax", np.int64)], keepdims=0)])
    route_end = b.op("ReduceSum", [b.op("Mul", [chord, pair]), b.const([0], "ax", np.int64)], keepdims=1)  # (1,)
    av_wid = b.op("Slice", ["size", b.const([0, 1], "st", np.int64), b.const([1, 2], "en", np.int64),
                            b.const([0, 1], "ax", np.int64)])                                  # (1, 1)
    thr = b.op("Add", [b.op("Mul", [b.op("Add", [av_wid, wid_j]), b.const(0.5)]), b.const(CONFLICT_MARGIN_M)])
    who = b.op("And", [b.op("Unsqueeze", [roll_mask, b.const([2], "ax", np.int64)]),
                       b.op("Not", [b.op("Transpose", [agent_ok], perm=[0, 2, 1])])])       # (T + 1, N, 1)
    along = per_step(on["along"])
    close = b.op("And", [b.op("Less", [b.op("Abs", [b.op("Reshape", [on["offset"], shape])]), thr]), who])
    close = b.op("And", [b.op("Reshape", [close, flat]),
                         b.op("And", [b.op("Greater", [on["valid"], b.const(0.5)]),
                                      b.op("Less", [along, route_end])])])
    per_agent = b.shape(0, 1, -1)
    return {"yield_along": along, "yield_ok": close, "yield_dist": b.op("Reshape", [dist, flat]),
            "yield_vj": b.op("Reshape", [b.op("Max", [v_j, b.const(1.0)]), per_agent]),
            "yield_half": b.op("Reshape", [b.op("Add", [b.op("Mul", [wid_j, b.const(0.5)]),
                                                        b.const(YIELD_BUFFER_M)]), per_agent])}


def yield_nodes(b: Builder, av: dict[str, str], lead: dict[str, str], ctx: dict[str, str]) -> str:
    """The bumper gap (S, 1) to the conflict the AV yields at (``_FAR``: none) for its route state ``av`` (with
    curvature), its speed and half length from ``lead_nodes``'s raw state, and this step's values of
    ``yield_request_nodes`` in ``ctx`` ((X, M), X = 1 or one row per sample)."""
    ax2 = b.const([2], "ax", np.int64)
    by_agent = b.shape(0, -1, YIELD_POINTS)                                                # (X, N K) -> (X, N, K)
    v_av = lead["av_speed"]                                                                # (S, 1)
    d_i = b.op("Sub", [ctx["yield_along"], b.op("Reshape", [av["along"], b.shape(-1, 1)])])  # (S, N K)
    reach_av = b.op("Add", [b.op("Max", [b.op("Mul", [b.op("Max", [v_av, b.const(0.0)]), b.const(CONFLICT_HORIZON_S)]),
                                         b.const(YIELD_MIN_REACH_M)]), lead["av_len"]])   # (S, 1)
    conflict = b.op("And", [ctx["yield_ok"], b.op("And", [b.op("Greater", [d_i, b.const(0.0)]),
                                                             b.op("Less", [d_i, reach_av])])])
    conflict, d_i = b.op("Reshape", [conflict, by_agent]), b.op("Reshape", [d_i, by_agent])   # (S, N, K)
    first_i = b.op("ReduceMin", [b.op("Where", [conflict, d_i, b.const(_FAR)]), ax2], keepdims=0)   # (S, N)
    first_j = b.op("ReduceMin", [b.op("Where", [conflict, b.op("Reshape", [ctx["yield_dist"], by_agent]),
                                                b.const(_FAR)]), ax2], keepdims=0)
    has = b.op("Greater", [b.op("ReduceMax", [b.op("Cast", [conflict], to=TensorProto.FLOAT), ax2], keepdims=0),
                           b.const(0.5)])
    t_i = b.op("Div", [first_i, b.op("Max", [v_av, b.const(1.0)])])
    t_j = b.op("Div", [first_j, ctx["yield_vj"]])
    yields = b.op("And", [has, b.op("Greater", [t_i, b.op("Add", [t_j, b.const(YIELD_TIE_S)])])])
    gap = b.op("Max", [b.op("Sub", [b.op("Sub", [first_i, lead["av_half"]]), ctx["yield_half"]]), b.const(0.0)])
    return b.op("ReduceMin", [b.op("Where", [yields, gap, b.const(_FAR)]), b.const([1], "ax", np.int64)],
                keepdims=1)                                                                # (S, 1)
