"""The rollout of B scenes at once (cross-request micro-batching): one onnxruntime call for B requests of S
samples each, the same function per scene as ``export.onnx_export.fused_loop_model``'s.

Inputs: every input of the one-scene model with a leading B (``ego`` (B, H, 7), ..., ``agents_future``
(B, T, N, 7), ``gumbel`` (B, S, T, K), ``normal`` (B, S, T, 3)); outputs: the one-scene model's with a
leading B (``poses`` (B, S, T + 1, 3), ...). One S and one T for the whole batch (the service batches
requests of equal samples and horizon).

The graph:

1. *per scene* (an ONNX ``Loop`` over the B scenes): the one-scene prepare graph (the same traced nodes and
   weights) and ``onnx_export.scene_nodes`` (the caches reordered, the ego bias, the route's tables and the
   lead features' request values), scanned out as (B, ...);
2. those values laid out per *row* (R = B x S rows, scene-major): the attention caches stay per scene (the
   step's attention reshapes its queries to (B, H, S, c) and multiplies them with each scene's keys), the
   small ones (ego bias, route tables, agents' and stop lines' projections) are repeated per row, so the
   rest of the step is the one-scene step with R rows;
3. one ``Loop`` over the T steps of ``fused_step.step_nodes`` on all R rows (``batch`` set), so a batch
   pays the ~300 node runs per step once instead of once per request.

Rows never mix (every op of the step is per row, or per scene in the attention), so a scene's samples are
its one-scene rollout's up to float rounding; tests/test_batching.py holds them equal.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper

from export.graph_builder import Builder
from export.onnx_export import (
    MODEL_OUTPUTS,
    NOISE_INPUTS,
    SceneValues,
    block_names,
    loop_nodes,
    noise_per_step,
    scene_nodes,
    step_loop_body,
)
from training.encoder import STATIC_GROUPS
from training.model import Policy

SCENE = "scene/"


def batched_io(model: onnx.ModelProto) -> tuple[list, list]:
    """The one-scene model's declared inputs and outputs with a leading ``B``."""
    def with_b(vi: onnx.ValueInfoProto) -> onnx.ValueInfoProto:
        t = vi.type.tensor_type
        dims = [d.dim_param or d.dim_value for d in t.shape.dim]
        return helper.make_tensor_value_info(vi.name, t.elem_type, ["B", *dims])

    return [with_b(v) for v in model.graph.input], [with_b(v) for v in model.graph.output]


def batched_loop_model(prepare: onnx.ModelProto, one_scene: onnx.ModelProto, policy: Policy,
                       static_names: list[str], dynamic_names: list[str]) -> onnx.ModelProto:
    """prepare + ``scene_nodes`` per scene in a ``Loop`` over B, then one ``Loop`` over the T steps of all
    B x S rows. ``one_scene``: the ``fused_loop_model`` of the same prepare (its I/O spec, with B)."""
    enc = policy.encoder
    pg = prepare.graph
    scene_inputs = [vi.name for vi in pg.input]

    # -- 1. per scene: the prepare nodes and the scene values, renamed into the scene loop's body
    pre = Builder(SCENE + "pre/")
    sv = scene_nodes(pre, policy, block_names(policy, static_names, dynamic_names))
    ren = {n: SCENE + n for n in scene_inputs}
    for node in pg.node:
        ren.update({o: SCENE + o for o in node.output if o})
    body_nodes = [helper.make_node("Gather", [n, "b_iter"], [SCENE + n], axis=0) for n in scene_inputs]
    for node in [*pg.node, *pre.nodes]:
        new = onnx.NodeProto()
        new.CopyFrom(node)
        _rename_inputs(new, ren)
        body_nodes.append(new)
    scene_out: dict[str, str] = {}           # key -> name inside the scene body
    for i in sorted(sv.caches):
        scene_out[f"keys{i}"], scene_out[f"values{i}"] = (ren.get(n, n) for n in sv.caches[i])
    scene_out["ego_bias"] = sv.ego_bias
    for n in ("state0", "pose0", "motion0"):
        scene_out[n] = ren[n]
    for key, name in (sv.tables or {}).items():
        scene_out[f"table_{key}"] = name
    for key, name in sv.static.items():
        scene_out[f"static_{key}"] = name
    for key, name in sv.per_step.items():
        scene_out[f"step_{key}"] = name
    # a body output must be produced in the body under its own name: one Identity each
    outs = {key: f"{SCENE}out_{key}" for key in scene_out}
    body_nodes += [helper.make_node("Identity", [scene_out[k]], [outs[k]]) for k in scene_out]
    body_nodes.append(helper.make_node("Identity", ["b_cond_in"], ["b_cond_out"]))
    scene_body = helper.make_graph(
        body_nodes, "scene", [helper.make_tensor_value_info("b_iter", TensorProto.INT64, []),
                              helper.make_tensor_value_info("b_cond_in", TensorProto.BOOL, [])],
        [helper.make_tensor_value_info("b_cond_out", TensorProto.BOOL, []),
         *(helper.make_tensor_value_info(outs[k], _elem_type(k), None) for k in scene_out)],
        initializer=pre.inits)

    b = Builder("batch/")
    shape_n = b.op("Shape", ["normal"])                                              # [B, S, T, 3]
    n_scenes = b.op("Gather", [shape_n, b.const([0], "i", np.int64)], axis=0)        # (1,)
    n_samples = b.op("Gather", [shape_n, b.const([1], "i", np.int64)], axis=0)
    horizon = b.op("Squeeze", [b.op("Gather", [shape_n, b.const([2], "i", np.int64)], axis=0)])
    stacked = b.op("Loop", [b.op("Squeeze", [n_scenes]), b.const(True, "true", np.bool_)], "scenes",
                   n_out=len(scene_out), body=scene_body)
    stacked = dict(zip(scene_out, stacked if isinstance(stacked, list) else [stacked], strict=True))

    # -- 2. per row (R = B S, scene-major)
    def rest_of(x: str, start: int) -> str:
        return b.op("Slice", [b.op("Shape", [x]), b.const([start], "st", np.int64),
                              b.const([1 << 30], "en", np.int64)])

    def rows(x: str, lead_one: bool) -> str:
        """(B, *rest) -> (R, *rest) (``lead_one``: (B, 1, *rest), one scene's value of shape (1, *rest))."""
        if not lead_one:
            x = b.op("Unsqueeze", [x, b.const([1], "ax", np.int64)])
        ones = b.op("Add", [b.op("Sub", [rest_of(x, 2), rest_of(x, 2)]), b.const(1, "i", np.int64)])
        expand = b.op("Concat", [b.const([1], "i", np.int64), n_samples, ones], axis=0)          # [1, S, 1, ...]
        return b.op("Reshape", [b.op("Expand", [x, expand]), b.op("Concat", [b.const([-1], "i", np.int64),
                                                                             rest_of(x, 2)], axis=0)])

    def step_rows(x: str) -> str:
        """(B, T + 1, 1, M) -> (T + 1, R, M)."""
        t = b.op("Transpose", [x], perm=[1, 0, 2, 3])                                # (T + 1, B, 1, M)
        expand = b.op("Concat", [b.const([1, 1], "i", np.int64), n_samples, b.const([1], "i", np.int64)], axis=0)
        return b.op("Reshape", [b.op("Expand", [t, expand]), b.op("Concat", [b.const([0, -1], "i", np.int64),
                                                                             rest_of(t, 3)], axis=0)])

    caches = {}
    for i, g in enumerate(enc.block_groups):
        keys, values = stacked[f"keys{i}"], stacked[f"values{i}"]
        if g not in STATIC_GROUPS:                        # (B, T + 1, ...) -> (T + 1, B, ...): gathered per step
            keys, values = (b.op("Transpose", [v], perm=[1, 0, 2, 3, 4]) for v in (keys, values))
        caches[i] = (keys, values)
    tables = None
    if sv.tables is not None:
        tables = {k: rows(stacked[f"table_{k}"], False) for k in ("xy", "dirs", "penalty", "valid", "last")}
        tables["valid"] = b.op("Reshape", [tables["valid"], b.shape(-1, 1)])       # (R, 1)
        for k in ("xy", "dirs"):
            tables[f"{k}_flat"] = b.op("Reshape", [tables[k], b.shape(-1, 2)])     # (R P, 2)
        num_rows = b.op("Squeeze", [b.op("Mul", [n_scenes, n_samples])])
        points = b.op("Squeeze", [b.op("Slice", [b.op("Shape", [tables["xy"]]), b.const([1], "st", np.int64),
                                                 b.const([2], "en", np.int64)])])
        tables["row_offset"] = b.op("Mul", [b.op("Range", [b.const(0, "i", np.int64), num_rows,
                                                           b.const(1, "i", np.int64)]), points])
    static = {k: rows(stacked[f"static_{k}"], True) for k in sv.static}
    per_step = {k: step_rows(stacked[f"step_{k}"]) for k in sv.per_step}
    row_values = SceneValues(caches, rows(stacked["ego_bias"], True), tables, static, per_step)
    pose_init = b.op("Unsqueeze", [rows(stacked["pose0"], True), b.const([1], "ax", np.int64)])   # (R, 1, 3)
    motion_init = rows(stacked["motion0"], True)                                                 # (R, 3)
    state_init = rows(stacked["state0"], True)                                                   # (R, Hd)
    flat_noise = {}
    for n in NOISE_INPUTS:                                                           # (B, S, T, .) -> (R, T, .)
        flat_noise[n] = b.op("Reshape", [n, b.op("Concat", [b.const([-1], "i", np.int64), rest_of(n, 2)], axis=0)])
    gumbel_t, normal_t = noise_per_step(b, flat_noise["gumbel"], flat_noise["normal"])

    # -- 3. one Loop over the steps of all rows
    body_graph = step_loop_body(policy, row_values, gumbel_t, normal_t, batch=n_scenes)
    flat_out = {n: f"batch/rows_{n}" for n in MODEL_OUTPUTS}
    loop_nodes(b, body_graph, horizon, pose_init, motion_init, state_init, flat_out)
    bs = b.op("Slice", [shape_n, b.const([0], "st", np.int64), b.const([2], "en", np.int64)])   # [B, S]
    for n in MODEL_OUTPUTS:                                                          # (R, ...) -> (B, S, ...)
        b.nodes.append(helper.make_node("Reshape", [flat_out[n], b.op("Concat", [bs, rest_of(flat_out[n], 1)],
                                                                               axis=0)], [n]))
    inputs, outputs = batched_io(one_scene)
    graph = helper.make_graph(b.nodes, "policy_rollout_batched", inputs, outputs,
                              initializer=[*pg.initializer, *b.inits])
    model = helper.make_model(graph, opset_imports=list(prepare.opset_import), producer_name="mgail-planner-export")
    model.ir_version = prepare.ir_version
    return model


def _rename_inputs(node: onnx.NodeProto, ren: dict[str, str]) -> None:
    """Rename a node's inputs and outputs (and its subgraphs' uses of outer names) in place."""
    inputs = [ren.get(i, i) for i in node.input]
    del node.input[:]
    node.input.extend(inputs)
    outputs = [ren.get(o, o) for o in node.output]
    del node.output[:]
    node.output.extend(outputs)
    for attr in node.attribute:
        if attr.type == onnx.AttributeProto.GRAPH:
            for sub in attr.g.node:
                _rename_inputs(sub, ren)


def _elem_type(key: str) -> int:
    """The dtype of a scene value by its key: masks bool, the route's last index int64, the rest float."""
    if key.endswith(("_ok", "_mask")):
        return TensorProto.BOOL
    return TensorProto.INT64 if key == "table_last" else TensorProto.FLOAT
