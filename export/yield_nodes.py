"""The yield part of the longitudinal prior (``training.lead.yield_gap``) as ONNX nodes for the rollout's
``Loop`` body; tests/test_yield_prior.py checks it against torch through a real rollout."""

from __future__ import annotations

import numpy as np
from onnx import TensorProto

from core.sim.world import CONFLICT_HORIZON_S, CONFLICT_MARGIN_M, WINDOW_M, YIELD_BUFFER_M
from export.graph_builder import Builder
from export.prior_nodes import route_state_nodes
from training.lead import _FAR, ALIGNED_COS, CORRIDOR_M, YIELD_MIN_REACH_M, YIELD_POINTS, YIELD_TIE_S


def yield_nodes(b: Builder, av: dict[str, str], lead: dict[str, str], context: tuple[str, str, str]) -> str:
    """The bumper gap (S, 1) to the conflict the AV yields at (``_FAR``: none) for its route state ``av``
    (with curvature), its speed and length from ``lead_nodes``'s raw state (with the agents' own route
    state), this step's agents (N, 7) and mask (N,); the AV's size is the outer-scope ``size``
    (1, 2), the route the outer-scope ``route`` (P, 4) and ``route_mask``."""
    agents, agents_mask, _ = context
    ax0, ax1, ax2 = (b.const([a], "ax", np.int64) for a in (0, 1, 2))

    def sl(t: str, lo: int, hi: int, axis: str = ax1) -> str:
        return b.op("Slice", [t, b.const([lo], "st", np.int64), b.const([hi], "en", np.int64), axis])

    def both(*conds: str) -> str:
        out = conds[0]
        for c in conds[1:]:
            out = b.op("And", [out, c])
        return out

    n_k = b.shape(1, -1, YIELD_POINTS)
    v_j, len_j, wid_j = sl(agents, 4, 5), sl(agents, 5, 6), sl(agents, 6, 7)                 # (N, 1)
    following = both(b.op("Less", [b.op("Abs", [lead["agents_offset"]]), b.const(CORRIDOR_M)]),
                     b.op("Greater", [lead["agents_cos_err"], b.const(ALIGNED_COS)]),
                     b.op("Greater", [lead["agents_valid"], b.const(0.5)]))               # (N, 1, 1)
    reach = b.op("Min", [b.op("Add", [b.op("Max", [b.op("Mul", [b.op("Max", [v_j, b.const(0.0)]),
                                                                 b.const(CONFLICT_HORIZON_S)]),
                                                   b.const(YIELD_MIN_REACH_M)]), len_j]), b.const(WINDOW_M)])
    dist = b.op("Mul", [reach, b.const(np.linspace(0.0, 1.0, YIELD_POINTS).reshape(1, -1))])  # (N, K)
    cs = sl(agents, 2, 4)                                                                    # (N, 2)
    px = b.op("Add", [sl(agents, 0, 1), b.op("Mul", [dist, sl(cs, 0, 1)])])
    py = b.op("Add", [sl(agents, 1, 2), b.op("Mul", [dist, sl(cs, 1, 2)])])
    shape = b.op("Shape", [px])
    pts = b.op("Concat", [b.op("Unsqueeze", [t, ax2]) for t in
                          (px, py, b.op("Expand", [sl(cs, 0, 1), shape]), b.op("Expand", [sl(cs, 1, 2), shape]))],
               axis=2)                                                                       # (N, K, 4)
    on_p = route_state_nodes(b, b.op("Reshape", [pts, b.shape(-1, 1, 4)]), True, cos_sin=True)  # (N*K, 1, 1)
    along, offset = b.op("Reshape", [on_p["along"], n_k]), b.op("Reshape", [on_p["offset"], n_k])  # (1, N, K)

    big = 1 << 30
    xy = sl("route", 0, 2)
    diff = b.op("Sub", [sl(xy, 1, big, ax0), sl(xy, 0, -1, ax0)])
    pair = b.op("Cast", [b.op("And", [sl("route_mask", 1, big, ax0), sl("route_mask", 0, -1, ax0)])],
                to=TensorProto.FLOAT)
    route_end = b.op("ReduceSum", [b.op("Mul", [b.op("Sqrt", [b.op("ReduceSum", [b.op("Mul", [diff, diff]), ax1],
                                                                   keepdims=0)]), pair]), ax0], keepdims=1)  # (1,)

    v_av, av_len = lead["av_speed"], lead["av_len"]                                          # (S, 1), (1, 1)
    av_wid = b.op("Slice", ["size", b.const([0, 1], "st", np.int64), b.const([1, 2], "en", np.int64),
                            b.const([0, 1], "ax", np.int64)])                              # (1, 1)
    d_i = b.op("Sub", [along, b.op("Reshape", [av["along"], b.shape(-1, 1, 1)])])            # (S, N, K)
    reach_av = b.op("Add", [b.op("Max", [b.op("Mul", [b.op("Max", [v_av, b.const(0.0)]), b.const(CONFLICT_HORIZON_S)]),
                                         b.const(YIELD_MIN_REACH_M)]), av_len])             # (S, 1)
    thr = b.op("Add", [b.op("Mul", [b.op("Add", [av_wid, wid_j]), b.const(0.5)]), b.const(CONFLICT_MARGIN_M)])
    who = both(b.op("Reshape", [agents_mask, b.shape(1, -1, 1)]),
               b.op("Not", [b.op("Reshape", [following, b.shape(1, -1, 1)])]))             # (1, N, 1)
    conflict = both(b.op("Less", [b.op("Abs", [offset]), b.op("Reshape", [thr, b.shape(1, -1, 1)])]),
                    b.op("Greater", [on_p["valid"], b.const(0.5)]), b.op("Less", [along, route_end]),
                    b.op("Greater", [d_i, b.const(0.0)]),
                    b.op("Less", [d_i, b.op("Reshape", [reach_av, b.shape(-1, 1, 1)])]), who)   # (S, N, K)
    first_i = b.op("ReduceMin", [b.op("Where", [conflict, d_i, b.const(_FAR)]), ax2], keepdims=0)   # (S, N)
    first_j = b.op("ReduceMin", [b.op("Where", [conflict, b.op("Unsqueeze", [dist, ax0]), b.const(_FAR)]), ax2],
                   keepdims=0)
    has = b.op("Greater", [b.op("ReduceMax", [b.op("Cast", [conflict], to=TensorProto.FLOAT), ax2], keepdims=0),
                           b.const(0.5)])
    t_i = b.op("Div", [first_i, b.op("Max", [v_av, b.const(1.0)])])
    t_j = b.op("Div", [first_j, b.op("Reshape", [b.op("Max", [v_j, b.const(1.0)]), b.shape(1, -1)])])
    yields = b.op("And", [has, b.op("Greater", [t_i, b.op("Add", [t_j, b.const(YIELD_TIE_S)])])])
    gap = b.op("Max", [b.op("Sub", [b.op("Sub", [first_i, b.op("Mul", [av_len, b.const(0.5)])]),
                                    b.op("Add", [b.op("Reshape", [b.op("Mul", [wid_j, b.const(0.5)]), b.shape(1, -1)]),
                                                 b.const(YIELD_BUFFER_M)])]), b.const(0.0)])
    return b.op("ReduceMin", [b.op("Where", [yields, gap, b.const(_FAR)]), ax1], keepdims=1)   # (S, 1)
