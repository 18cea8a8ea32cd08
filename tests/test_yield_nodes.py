"""``export.yield_nodes.route_arc_offset_nodes``, the yield prior's projection of the agents' path points onto
the route: the values of ``export.prior_nodes.route_state_nodes`` (bit for bit: the same float operations,
the route-static ones done per route point) and of torch's ``training.route_frame.route_state``, on a bend,
a route with masked points, one of two points and one of one point; and ``route_state_nodes(many=True)``
(the same nearest-point search) all of ``route_state_nodes``'s values."""

from __future__ import annotations

import math

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper

from export.graph_builder import Builder
from export.onnx_export import OPSET
from export.prior_nodes import route_state_nodes, route_table_nodes
from export.yield_nodes import route_arc_offset_nodes
from training.route_frame import route_state

pytestmark = pytest.mark.usefixtures("torch_single_thread")


def _bend(n: int = 40, step: float = 2.0, radius: float = 12.0) -> np.ndarray:
    """n route points every ``step`` m: straight along x, then a left arc of ``radius``, then straight again."""
    pts, heading, pos = [], 0.0, np.zeros(2)
    for i in range(n):
        pts.append([pos[0], pos[1], math.cos(heading), math.sin(heading)])
        if 8 <= i < 8 + int(math.pi / 2 * radius / step):
            heading += step / radius
        pos = pos + step * np.array([math.cos(heading), math.sin(heading)])
    return np.asarray(pts, np.float32)


def _both(route: np.ndarray, mask: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, ...]:
    """(offset, along) of ``route_arc_offset_nodes`` and of ``route_state_nodes`` for the points q (M, 4)
    [x, y, cos, sin]."""
    b = Builder("t/")
    tables = route_table_nodes(b)
    qx, qy = (b.op("Slice", ["q", b.const([i], "st", np.int64), b.const([i + 1], "en", np.int64),
                             b.const([1], "ax", np.int64)]) for i in (0, 1))
    new_off, new_along = route_arc_offset_nodes(b, qx, qy, tables)
    old = route_state_nodes(b, b.op("Unsqueeze", ["q", b.const([1], "ax", np.int64)]), True, cos_sin=True,
                            tables=tables)
    many = route_state_nodes(b, b.op("Unsqueeze", ["q", b.const([1], "ax", np.int64)]), True, cos_sin=True,
                             tables=tables, many=True)
    outs = {"new_off": new_off, "new_along": new_along, "old_off": old["offset"], "old_along": old["along"],
            **{f"many_{k}": many[k] for k in ("offset", "along", "sin_err", "cos_err", "kappa")},
            **{f"old_{k}": old[k] for k in ("sin_err", "cos_err", "kappa")}}
    nodes = b.nodes + [helper.make_node("Reshape", [v, b.const([-1], "shape", np.int64)], [k]) for k, v in outs.items()]
    graph = helper.make_graph(nodes, "t", [helper.make_tensor_value_info("route", TensorProto.FLOAT, [None, 4]),
                                           helper.make_tensor_value_info("route_mask", TensorProto.BOOL, [None]),
                                           helper.make_tensor_value_info("q", TensorProto.FLOAT, [None, 4])],
                              [helper.make_tensor_value_info(k, TensorProto.FLOAT, [None]) for k in outs],
                              initializer=b.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    onnx.checker.check_model(model, full_check=True)
    import onnxruntime as ort

    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    res = dict(zip(outs, session.run(list(outs), {"route": route, "route_mask": mask, "q": q}), strict=True))
    for k in ("sin_err", "cos_err", "kappa"):           # route_state_nodes(many=True): the same values
        np.testing.assert_array_equal(res[f"many_{k}"], res[f"old_{k}"])
    np.testing.assert_array_equal(res["many_offset"], res["old_off"])
    np.testing.assert_array_equal(res["many_along"], res["old_along"])
    return res["new_off"], res["new_along"], res["old_off"], res["old_along"]


def _points(route: np.ndarray, count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = route[:, :2].min(0) - 15.0, route[:, :2].max(0) + 15.0
    xy = rng.uniform(lo, hi, size=(count, 2))
    h = rng.uniform(-math.pi, math.pi, size=count)
    return np.concatenate([xy, np.cos(h)[:, None], np.sin(h)[:, None]], 1).astype(np.float32)


@pytest.mark.parametrize("case", ["bend", "masked tail", "two points", "one point"])
def test_projection_equals_route_state_nodes_and_torch(case):
    route = _bend()
    mask = np.ones(len(route), bool)
    if case == "masked tail":
        mask[27:] = False
    elif case == "two points":
        mask[2:] = False
    elif case == "one point":
        mask[1:] = False
    q = _points(route[mask], 3000, seed=len(case))
    on = route[mask][:40, :2]
    q[:len(on), :2] = on                                         # on the route points themselves
    new_off, new_along, old_off, old_along = _both(route, mask, q)
    np.testing.assert_array_equal(new_off, old_off)
    np.testing.assert_array_equal(new_along, old_along)
    t = torch.as_tensor
    heading = torch.atan2(t(q[:, 3]), t(q[:, 2]))
    pose = torch.cat([t(q[:, :2]), heading[:, None]], -1).view(1, 1, -1, 3)
    st = route_state(pose, t(route[:, :2]).view(1, 1, 1, -1, 2), t(route[:, 2:]).view(1, 1, 1, -1, 2),
                     t(mask).view(1, 1, 1, -1))
    # torch: within 5 m of the route (a conflict's reach is half the widths + 0.4 m); farther out, where both
    # chords end at the centre point, their distances tie up to rounding and either side's line may win
    near = st.offset.view(-1).abs().numpy() < 5.0
    assert near.sum() > 300
    np.testing.assert_allclose(new_off[near], st.offset.view(-1).numpy()[near], atol=1e-4, rtol=0)
    np.testing.assert_allclose(new_along[near], st.along.view(-1).numpy()[near], atol=1e-4, rtol=0)
