"""The yield part of the longitudinal prior (``training.lead.yield_gap``) as ONNX nodes: what does not follow the
AV (the agents' constant-velocity paths projected onto the route, which path points come close enough to it)
once per request before the rollout's ``Loop`` (``yield_request_nodes``), the AV's side in the ``Loop`` body
(``yield_nodes``); tests/test_yield_prior.py checks it against torch through a real rollout."""

from __future__ import annotations

import numpy as np
from onnx import TensorProto, numpy_helper

from core.scene import DT_S
from core.sim.world import CONFLICT_HORIZON_S, CONFLICT_MARGIN_M, WINDOW_M, YIELD_BUFFER_M
from export.graph_builder import Builder
from training.lead import _FAR, YIELD_MAX_CURVATURE, YIELD_MIN_REACH_M, YIELD_POINTS, YIELD_TIE_S

# the route arc of a path point that may not claim a conflict: minus the AV's arc it stays beyond any reach
_NONE = 1e30
assert WINDOW_M < _FAR          # yield_nodes: a conflict's path distance (<= WINDOW_M) tells it has one


def _sl(b: Builder, t: str, lo: int, hi: int, axis: int) -> str:
    return b.op("Slice", [t, b.const([lo], "st", np.int64), b.const([hi], "en", np.int64),
                          b.const([axis], "ax", np.int64)])


def route_point_tables(b: Builder, tables: dict[str, str]) -> str:
    """What ``route_arc_offset_nodes`` reads of the route, per route point k as the nearest point (P, F):
    everything of ``training.route_frame.route_state`` (curvature) and its ``_polygon_offset`` that depends on
    k alone (the triple's centre c, its chords a -> p and p -> c3, their squared lengths clamped, their lengths,
    the degenerate-chord penalty, the circle's tangent and c * span / 2), computed once per request on P
    points instead of on every path point: the same float operations on the same operands as
    ``prior_nodes.route_state_nodes``, so the same values. Columns: ``_COLUMNS``."""
    ax1 = b.const([1], "ax", np.int64)
    one, zero = b.const(1, "one", np.int64), b.const(0, "zero", np.int64)
    xy, last = tables["xy"], tables["last"]
    n_pts = b.op("Squeeze", [_sl(b, b.op("Shape", [xy]), 0, 1, 0)])
    k = b.op("Range", [zero, n_pts, one])                                                 # (P,)
    centre = b.op("Where", [b.op("GreaterOrEqual", [last, b.const(2, "two", np.int64)]),
                            b.op("Max", [b.op("Min", [k, b.op("Sub", [last, one])]), one]), k])
    p = b.op("Gather", [xy, centre], axis=0)                                              # (P, 2)
    a = b.op("Gather", [xy, b.op("Max", [b.op("Sub", [centre, one]), zero])], axis=0)
    c3 = b.op("Gather", [xy, b.op("Min", [b.op("Add", [centre, one]), last])], axis=0)

    def dot(u: str, v: str) -> str:
        return b.op("ReduceSum", [b.op("Mul", [u, v]), ax1], keepdims=1)                 # (P, 1)

    cols = {"a": a, "p": p}
    for name, (p0, p1) in (("1", (a, p)), ("2", (p, c3))):
        d = b.op("Sub", [p1, p0])
        n2 = dot(d, d)
        den = b.op("Max", [n2, b.const(1e-9)])
        cols.update({"d" + name: d, "den" + name: den, "sq" + name: b.op("Sqrt", [den]),
                     "big" + name: b.op("Mul", [b.op("Cast", [b.op("Less", [n2, b.const(1e-6)])],
                                                     to=TensorProto.FLOAT), b.const(1e9)])})
    chord_ac = b.op("Sub", [c3, a])
    span = b.op("Sqrt", [dot(chord_ac, chord_ac)])
    cols["e"] = b.op("Where", [b.op("Greater", [span, b.const(1e-3)]),
                               b.op("Div", [chord_ac, b.op("Max", [span, b.const(1e-3)])]),
                               b.op("Gather", [tables["dirs"], k], axis=0)])
    index = b.op("Unsqueeze", [b.op("Cast", [centre], to=TensorProto.FLOAT), ax1])       # (P, 1)
    cols["base"] = b.op("Mul", [b.op("Mul", [index, span]), b.const(0.5)])
    return b.op("Concat", [cols[c] for c in _BLOCKS], axis=1)                             # (P, F)


_BLOCKS = ("a", "p", "d1", "den1", "sq1", "big1", "d2", "den2", "sq2", "big2", "e", "base")
_COLUMNS = ("ax", "ay", "px", "py", "d1x", "d1y", "den1", "sq1", "big1", "d2x", "d2y", "den2", "sq2", "big2",
            "ex", "ey", "base")


def nearest_route_point(b: Builder, qx: str, qy: str, tables: dict[str, str]) -> str:
    """The index (M,) int64 of the route point nearest each point (qx, qy) (M, 1) or (1, M) (masked points
    never, unless all are): ``training.route_frame.route_state``'s argmin of the same squared distances."""
    xy = tables["xy"]
    rx, ry = (b.op("Slice", [xy, b.const([i], "st", np.int64), b.const([i + 1], "en", np.int64),
                             b.const([1], "ax", np.int64)]) for i in (0, 1))                # (P, 1)
    row = b.shape(1, -1)
    dx, dy = b.op("Sub", [rx, b.op("Reshape", [qx, row])]), b.op("Sub", [ry, b.op("Reshape", [qy, row])])
    d2 = b.op("Add", [b.op("Add", [b.op("Mul", [dx, dx]), b.op("Mul", [dy, dy])]),
                      b.op("Reshape", [tables["penalty"], b.shape(-1, 1)])])               # (P, M)
    return b.op("ArgMin", [d2], axis=0, keepdims=0)


def route_arc_offset_nodes(b: Builder, qx: str, qy: str, tables: dict[str, str]) -> tuple[str, str]:
    """``training.route_frame.route_state``'s offset and along (curvature geometry), nothing else, for the
    points (qx, qy) (M, 1) against the route's ``tables`` (``prior_nodes.route_table_nodes``, one scene):
    (offset, along) (M, 1), the values ``prior_nodes.route_state_nodes`` gives.

    The nearest route point: squared distances in x and y apart, laid out (P, M) (P = 40 route points, M the
    points: a (1, M) row broadcast against a (P, 1) column is onnxruntime's fast case; the (M, 1, 2) - (P, 2)
    Sub and the ReduceSum over its axis of 2 cost 7x as much), the same sums as torch's, so the same argmin;
    then one Gather of the route's per-point table (``route_point_tables``) and the two chords' offsets."""
    k = nearest_route_point(b, qx, qy, tables)                                           # (M,)
    at = b.op("Gather", [route_point_tables(b, tables), k], axis=0)                      # (M, F)
    c = dict(zip(_COLUMNS, b.op("Split", [at, b.const([1] * len(_COLUMNS), "split", np.int64)], "col",
                                n_out=len(_COLUMNS), axis=1), strict=True))             # (M, 1) each

    def chord(i: str, rx_: str, ry_: str) -> tuple[str, str]:
        """``_polygon_offset``'s chord: (distance to the chord, signed distance to its line)."""
        ux, uy = c["d" + i + "x"], c["d" + i + "y"]
        t = b.op("Clip", [b.op("Div", [b.op("Add", [b.op("Mul", [rx_, ux]), b.op("Mul", [ry_, uy])]), c["den" + i]]),
                          b.const(0.0), b.const(1.0)])
        fx, fy = b.op("Sub", [rx_, b.op("Mul", [t, ux])]), b.op("Sub", [ry_, b.op("Mul", [t, uy])])
        dist = b.op("Add", [b.op("Sqrt", [b.op("Add", [b.op("Mul", [fx, fx]), b.op("Mul", [fy, fy])])]),
                            c["big" + i]])
        return dist, b.op("Div", [b.op("Sub", [b.op("Mul", [ux, ry_]), b.op("Mul", [uy, rx_])]), c["sq" + i]])

    wx, wy = b.op("Sub", [qx, c["px"]]), b.op("Sub", [qy, c["py"]])
    (d1, v1), (d2_, v2) = chord("1", b.op("Sub", [qx, c["ax"]]), b.op("Sub", [qy, c["ay"]])), chord("2", wx, wy)
    offset = b.op("Where", [b.op("LessOrEqual", [d1, d2_]), v1, v2])
    along = b.op("Add", [c["base"], b.op("Add", [b.op("Mul", [c["ex"], wx]), b.op("Mul", [c["ey"], wy])])])
    return offset, along


def yaw_rate_nodes(b: Builder, roll_agents: str, roll_mask: str) -> str:
    """``training.lead.agent_yaw_rates`` (T + 1, N) of the rollout steps' agents, the step before step 0 the
    packed history's second-to-last (``agents``, ``agents_mask``), as ``Policy.rollout`` reads them."""
    prev_i = b.const([-2], "i", np.int64)
    prev = b.op("Concat", [b.op("Transpose", [b.op("Gather", ["agents", prev_i], axis=1)], perm=[1, 0, 2]),
                           _sl(b, roll_agents, 0, -1, 0)], axis=0)                                  # (T + 1, N, 7)
    prev_mask = b.op("Concat", [b.op("Transpose", [b.op("Gather", ["agents_mask", prev_i], axis=1)], perm=[1, 0]),
                                _sl(b, roll_mask, 0, -1, 0)], axis=0)                               # (T + 1, N)
    c1, s1 = (b.op("Squeeze", [_sl(b, roll_agents, i, i + 1, 2), b.const([2], "ax", np.int64)]) for i in (2, 3))
    c0, s0 = (b.op("Squeeze", [_sl(b, prev, i, i + 1, 2), b.const([2], "ax", np.int64)]) for i in (2, 3))
    tan_y = b.op("Sub", [b.op("Mul", [s1, c0]), b.op("Mul", [c1, s0])])
    tan_x = b.op("Add", [b.op("Mul", [c1, c0]), b.op("Mul", [s1, s0])])
    turn = b.op("Div", [b.op("Atan", [b.op("Div", [tan_y, b.op("Max", [tan_x, b.const(1e-6)])])]), b.const(DT_S)])
    return b.op("Where", [b.op("And", [roll_mask, prev_mask]), turn, b.const(0.0)])


def _turning_path(b: Builder, agents: str, d: str, yaw: str) -> tuple[str, str]:
    """``training.lead.agent_paths``'s arc: points (A, K) x and y at distances d (A, K) of agents (A, 7) with
    yaw rates (A, 1), the same float operations."""
    kappa = b.op("Clip", [b.op("Div", [yaw, b.op("Max", [_sl(b, agents, 4, 5, 1), b.const(1.0)])]),
                          b.const(-YIELD_MAX_CURVATURE), b.const(YIELD_MAX_CURVATURE)])
    half = b.op("Mul", [b.op("Mul", [b.const(0.5), kappa]), d])                           # (A, K)
    small = b.op("Less", [b.op("Abs", [half]), b.const(1e-4)])
    sin_h, cos_h = b.op("Sin", [half]), b.op("Cos", [half])
    sinc = b.op("Where", [small, b.const(1.0), b.op("Div", [sin_h, b.op("Where", [small, b.const(1.0), half])])])
    chord = b.op("Mul", [d, sinc])
    c, s = _sl(b, agents, 2, 3, 1), _sl(b, agents, 3, 4, 1)
    dir_x = b.op("Sub", [b.op("Mul", [c, cos_h]), b.op("Mul", [s, sin_h])])
    dir_y = b.op("Add", [b.op("Mul", [s, cos_h]), b.op("Mul", [c, sin_h])])
    return (b.op("Add", [_sl(b, agents, 0, 1, 1), b.op("Mul", [chord, dir_x])]),
            b.op("Add", [_sl(b, agents, 1, 2, 1), b.op("Mul", [chord, dir_y])]))


def yield_request_nodes(b: Builder, tables: dict[str, str], roll_agents: str, roll_mask: str, agent_ok: str,
                        chord: str | None = None, compact: bool = False, yaw_rate: str | None = None
                        ) -> dict[str, str]:
    """Per-step values (T + 1, 1, M) for ``yield_nodes`` from the agents at each rollout step, roll_agents
    (T + 1, N, 7) and roll_mask (T + 1, N), and ``agent_ok`` (T + 1, 1, N): the agents in the AV's lane heading
    along the route (``prior_nodes.request_nodes``: car following, no conflict). M = N K for the path points
    (``yield_along``: their route arc where they may claim a conflict, within half the widths + 0.4 m of the
    route before its end, of an agent that is neither padding nor car following, ``_NONE`` where not;
    ``yield_dist``: the distance along the agent's path), M = N for the agents (``yield_vj``: speed floored at
    1 m/s; ``yield_half``: half the width + the buffer). ``chord``: the route's chord lengths (P - 1,)
    (``prior_nodes.route_chord_nodes``), if the caller has them.

    ``compact`` (the one-scene graph; the batched one stacks every scene's values, so they keep N): at each
    step the agents with a point that may claim a conflict first and only as many agents as the most of
    them at any step (at least one; M = N' K, N'), so the ``Loop`` body reads 3 agents, not 16 (the bench
    snapshots: 3 to 7 of 16 packed agents are real, at most 3 at a step come near the route). The others
    have no conflict, and an agent without one adds ``_FAR`` to ``yield_nodes``'s min: the same gap.

    ``yaw_rate`` (T + 1, N) (``yaw_rate_nodes``): the paths bend at it (``PolicyConfig.yield_turning``)."""
    n_pts = YIELD_POINTS
    v_j, len_j, wid_j = (_sl(b, roll_agents, i, i + 1, 2) for i in (4, 5, 6))                # (T + 1, N, 1)
    reach = b.op("Min", [b.op("Add", [b.op("Max", [b.op("Mul", [b.op("Max", [v_j, b.const(0.0)]),
                                                                 b.const(CONFLICT_HORIZON_S)]),
                                                   b.const(YIELD_MIN_REACH_M)]), len_j]), b.const(WINDOW_M)])
    dist = b.op("Mul", [reach, b.const(np.linspace(0.0, 1.0, n_pts).reshape(1, 1, -1))])       # (T + 1, N, K)
    shape = b.op("Shape", [dist])
    who = b.op("And", [b.op("Unsqueeze", [roll_mask, b.const([2], "ax", np.int64)]),
                       b.op("Not", [b.op("Transpose", [agent_ok], perm=[0, 2, 1])])])       # (T + 1, N, 1)
    # only the agents that may claim a conflict (not padding, not car following) are projected: A of the
    # (T + 1) N (the bench snapshots: 3 to 7 of 16 packed agents are real)
    rows = b.op("Reshape", [b.op("NonZero", [b.op("Reshape", [who, b.shape(-1)])]), b.shape(-1)])      # (A,)
    agents = b.op("Gather", [b.op("Reshape", [roll_agents, b.shape(-1, 7)]), rows], axis=0)          # (A, 7)
    flat_dist = b.op("Reshape", [dist, b.shape(-1, n_pts)])                                          # ((T + 1) N, K)
    d = b.op("Gather", [flat_dist, rows], axis=0)                                                    # (A, K)
    if yaw_rate is None:
        px = b.op("Add", [_sl(b, agents, 0, 1, 1), b.op("Mul", [d, _sl(b, agents, 2, 3, 1)])])
        py = b.op("Add", [_sl(b, agents, 1, 2, 1), b.op("Mul", [d, _sl(b, agents, 3, 4, 1)])])
    else:
        px, py = _turning_path(b, agents, d, b.op("Gather", [b.op("Reshape", [yaw_rate, b.shape(-1, 1)]), rows],
                                                     axis=0))                                # (A, K) each
    col = b.shape(-1, 1)
    offset, along = route_arc_offset_nodes(b, b.op("Reshape", [px, col]), b.op("Reshape", [py, col]), tables)
    flat = b.shape(0, 1, -1)                                                # (T + 1, N, K) -> (T + 1, 1, N K)
    if chord is None:
        from export.prior_nodes import route_chord_nodes
        chord = route_chord_nodes(b)
    pair = b.op("Cast", [b.op("And", [_sl(b, "route_mask", 1, 1 << 30, 0), _sl(b, "route_mask", 0, -1, 0)])],
                to=TensorProto.FLOAT)
    route_end = b.op("ReduceSum", [b.op("Mul", [chord, pair]), b.const([0], "ax", np.int64)], keepdims=1)  # (1,)
    av_wid = b.op("Slice", ["size", b.const([0, 1], "st", np.int64), b.const([1, 2], "en", np.int64),
                            b.const([0, 1], "ax", np.int64)])                                  # (1, 1)
    thr = b.op("Add", [b.op("Mul", [b.op("Add", [av_wid, _sl(b, agents, 6, 7, 1)]), b.const(0.5)]),
                       b.const(CONFLICT_MARGIN_M)])                                              # (A, 1)
    by_agent = b.op("Shape", [d])
    along = b.op("Reshape", [along, by_agent])                                                  # (A, K)
    close = b.op("And", [b.op("Less", [b.op("Abs", [b.op("Reshape", [offset, by_agent])]), thr]),
                         b.op("And", [b.op("Greater", [tables["valid"], b.const(0.5)]),
                                      b.op("Less", [along, route_end])])])
    none = b.op("ConstantOfShape", [b.op("Shape", [flat_dist])],
                value=numpy_helper.from_array(np.array([_NONE], np.float32)))
    along = b.op("Reshape", [b.op("ScatterND", [none, b.op("Unsqueeze", [rows, b.const([1], "ax", np.int64)]),
                                                b.op("Where", [close, along, b.const(_NONE)])]),
                             shape])                                                            # (T + 1, N, K)
    v_j, half_j = b.op("Max", [v_j, b.const(1.0)]), b.op("Add", [b.op("Mul", [wid_j, b.const(0.5)]),
                                                                  b.const(YIELD_BUFFER_M)])   # (T + 1, N, 1)
    if compact:
        ax1, ax2 = b.const([1], "ax", np.int64), b.const([2], "ax", np.int64)
        near = b.op("Cast", [b.op("Less", [b.op("ReduceMin", [along, ax2], keepdims=0), b.const(_NONE)])],
                    to=TensorProto.FLOAT)                                                      # (T + 1, N)
        most = b.op("ReduceMax", [b.op("ReduceSum", [near, ax1], keepdims=0)], keepdims=1)          # (1,)
        keep = b.op("Max", [b.op("Cast", [most], to=TensorProto.INT64), b.const([1], "one", np.int64)])
        _, order = b.op("TopK", [near, keep], n_out=2, axis=1, largest=1, sorted=1)      # (T + 1, N')
        order = b.op("Unsqueeze", [order, ax2])                                          # (T + 1, N', 1)
        by_point = b.op("Expand", [order, b.op("Concat", [b.op("Slice", [b.op("Shape", [order]),
                                                                         b.const([0], "st", np.int64),
                                                                         b.const([2], "en", np.int64)]),
                                                          b.const([n_pts], "k", np.int64)], axis=0)])
        along, dist = (b.op("GatherElements", [t, by_point], axis=1) for t in (along, dist))   # (T + 1, N', K)
        v_j, half_j = (b.op("GatherElements", [t, order], axis=1) for t in (v_j, half_j))     # (T + 1, N', 1)
    per_agent = b.shape(0, 1, -1)
    return {"yield_along": b.op("Reshape", [along, flat]), "yield_dist": b.op("Reshape", [dist, flat]),
            "yield_vj": b.op("Reshape", [v_j, per_agent]), "yield_half": b.op("Reshape", [half_j, per_agent])}


def yield_nodes(b: Builder, av: dict[str, str], lead: dict[str, str], ctx: dict[str, str]) -> str:
    """The bumper gap (S, 1) to the conflict the AV yields at (``_FAR``: none) for its route state ``av`` (with
    curvature), its speed and half length from ``lead_nodes``'s raw state, and this step's values of
    ``yield_request_nodes`` in ``ctx`` ((X, M), X = 1 or one row per sample).

    A point that may not claim a conflict reads ``_NONE`` as its route arc, so d_i is beyond any reach there;
    ``has`` is first_j < ``_FAR``: a conflict's path distance is at most ``WINDOW_M``."""
    ax2 = b.const([2], "ax", np.int64)
    by_agent = b.shape(0, -1, YIELD_POINTS)                                                # (X, N K) -> (X, N, K)
    v_av = lead["av_speed"]                                                                # (S, 1)
    d_i = b.op("Sub", [ctx["yield_along"], b.op("Reshape", [av["along"], b.shape(-1, 1)])])  # (S, N K)
    reach_av = b.op("Add", [b.op("Max", [b.op("Mul", [b.op("Max", [v_av, b.const(0.0)]), b.const(CONFLICT_HORIZON_S)]),
                                         b.const(YIELD_MIN_REACH_M)]), lead["av_len"]])   # (S, 1)
    conflict = b.op("And", [b.op("Greater", [d_i, b.const(0.0)]), b.op("Less", [d_i, reach_av])])
    conflict, d_i = b.op("Reshape", [conflict, by_agent]), b.op("Reshape", [d_i, by_agent])   # (S, N, K)
    first_i = b.op("ReduceMin", [b.op("Where", [conflict, d_i, b.const(_FAR)]), ax2], keepdims=0)   # (S, N)
    first_j = b.op("ReduceMin", [b.op("Where", [conflict, b.op("Reshape", [ctx["yield_dist"], by_agent]),
                                                b.const(_FAR)]), ax2], keepdims=0)
    has = b.op("Less", [first_j, b.const(_FAR)])
    t_i = b.op("Div", [first_i, b.op("Max", [v_av, b.const(1.0)])])
    t_j = b.op("Div", [first_j, ctx["yield_vj"]])
    yields = b.op("And", [has, b.op("Greater", [t_i, b.op("Add", [t_j, b.const(YIELD_TIE_S)])])])
    gap = b.op("Max", [b.op("Sub", [b.op("Sub", [first_i, lead["av_half"]]), ctx["yield_half"]]), b.const(0.0)])
    return b.op("ReduceMin", [b.op("Where", [yields, gap, b.const(_FAR)]), b.const([1], "ax", np.int64)],
                keepdims=1)                                                                # (S, 1)
