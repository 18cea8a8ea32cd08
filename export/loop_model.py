"""The rollout model with the step traced by torch.export (``export_graphs(step="traced")``): prepare +
``Loop`` over the traced step graph, its names prefixed for the body. Not shipped (the fused step of
``export.onnx_export.fused_loop_model`` is ~2x faster); kept as the cross-check in tests/test_export.py
and for bench/export.py's comparison."""

from __future__ import annotations

import onnx
import onnx.numpy_helper
from onnx import TensorProto, helper

from export.onnx_export import NOISE_INPUTS, _model_io


def loop_model(prepare: onnx.ModelProto, step: onnx.ModelProto, static_names: list[str],
               dynamic_names: list[str]) -> onnx.ModelProto:
    """prepare + ``Loop`` over the step graph, as one model with ``MODEL_INPUTS`` -> ``MODEL_OUTPUTS``.

    The loop body is the step graph with every name prefixed (ONNX forbids shadowing outer names); its
    static caches and weights are outer-scope values; per iteration it gathers the dynamic caches and the
    noise at the loop counter. Carried: pose, motion, GRU state; scanned: pose, action, log_prob, GMM."""
    pg, sg = prepare.graph, step.graph
    pre = "step/"
    ren = {}
    outer_static = set(static_names)
    for vi in sg.input:
        ren[vi.name] = vi.name if vi.name in outer_static else pre + vi.name
    for init in sg.initializer:
        ren[init.name] = pre + init.name
    for node in sg.node:
        for o in node.output:
            ren[o] = pre + o

    def r(name: str) -> str:
        return ren.get(name, name) if name else name

    body_nodes = []
    # per-iteration inputs: gather at the loop counter
    for n in dynamic_names:
        body_nodes.append(helper.make_node("Gather", [n, "iter"], [r(n)], axis=0))
    for n in NOISE_INPUTS:
        body_nodes.append(helper.make_node("Gather", [f"{n}_tsk", "iter"], [r(n)], axis=0))
    body_nodes.append(helper.make_node("Identity", ["size"], [r("size")]))
    for node in sg.node:
        new = onnx.NodeProto()
        new.CopyFrom(node)
        _rename_node(new, ren, pre)
        body_nodes.append(new)
    body_nodes += [
        helper.make_node("Identity", ["cond_in"], ["cond_out"]),
        helper.make_node("Identity", [r("new_pose")], ["pose_next"]),
        helper.make_node("Identity", [r("action")], ["motion_next"]),
        helper.make_node("Identity", [r("new_state")], ["state_next"]),
        helper.make_node("Identity", [r("new_pose")], ["scan_pose"]),
        helper.make_node("Identity", [r("action")], ["scan_action"]),
        helper.make_node("Identity", [r("log_prob")], ["scan_log_prob"]),
        helper.make_node("Identity", [r("logits")], ["scan_logits"]),
        helper.make_node("Identity", [r("means")], ["scan_means"]),
        helper.make_node("Identity", [r("log_scales")], ["scan_log_scales"]),
    ]
    f32 = TensorProto.FLOAT
    body_inputs = [helper.make_tensor_value_info("iter", TensorProto.INT64, []),
                   helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
                   helper.make_tensor_value_info(r("pose"), f32, None),
                   helper.make_tensor_value_info(r("motion"), f32, None),
                   helper.make_tensor_value_info(r("state"), f32, None)]
    body_outputs = [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
                    helper.make_tensor_value_info("pose_next", f32, None),
                    helper.make_tensor_value_info("motion_next", f32, None),
                    helper.make_tensor_value_info("state_next", f32, None)]
    body_outputs += [helper.make_tensor_value_info(n, f32, None) for n in
                     ("scan_pose", "scan_action", "scan_log_prob", "scan_logits", "scan_means", "scan_log_scales")]
    # the body's weights live in the outer graph (referenced from the body by name); a weight the prepare
    # graph already holds (the same encoder layers) is stored once
    by_content = {_tensor_key(t): t.name for t in pg.initializer}
    outer_inits, alias = [], {}
    for src in sg.initializer:
        same = by_content.get(_tensor_key(src))
        if same is not None:
            alias[r(src.name)] = same
            continue
        dst = onnx.TensorProto()
        dst.CopyFrom(src)
        dst.name = r(src.name)
        outer_inits.append(dst)
    for node in body_nodes:
        _rename_uses(node, alias)
    body = helper.make_graph(body_nodes, "rollout_step", body_inputs, body_outputs)

    main_nodes = list(pg.node)
    shape = helper.make_node("Shape", ["normal"], ["normal_shape"])
    main_nodes += [
        shape,
        helper.make_node("Gather", ["normal_shape", "idx0"], ["num_samples_1d"], axis=0),
        helper.make_node("Gather", ["normal_shape", "idx1"], ["horizon_1d"], axis=0),
        helper.make_node("Squeeze", ["horizon_1d"], ["horizon"]),
        helper.make_node("Transpose", ["gumbel"], ["gumbel_tsk"], perm=[1, 0, 2]),
        helper.make_node("Transpose", ["normal"], ["normal_tsk"], perm=[1, 0, 2]),
        helper.make_node("Concat", ["num_samples_1d", "idx3"], ["s3"], axis=0),
        helper.make_node("Expand", ["pose0", "s3"], ["pose_init"]),
        helper.make_node("Expand", ["motion0", "s3"], ["motion_init"]),
        helper.make_node("Shape", ["state0"], ["state_shape"]),
        helper.make_node("Slice", ["state_shape", "idx1", "idx2"], ["hd_1d"]),
        helper.make_node("Concat", ["num_samples_1d", "hd_1d"], ["s_hd"], axis=0),
        helper.make_node("Expand", ["state0", "s_hd"], ["state_init"]),
        helper.make_node("Constant", [], ["cond_true"], value=helper.make_tensor("c", TensorProto.BOOL, [], [True])),
        helper.make_node("Loop", ["horizon", "cond_true", "pose_init", "motion_init", "state_init"],
                         ["pose_last", "motion_last", "state_last", "poses_tsk", "actions_tsk", "log_probs_ts",
                          "logits_tsk", "means_tsk", "log_scales_tsk"], body=body),
        helper.make_node("Unsqueeze", ["pose_init", "idx0"], ["pose_init_1"]),
        helper.make_node("Concat", ["pose_init_1", "poses_tsk"], ["poses_all"], axis=0),
        helper.make_node("Transpose", ["poses_all"], ["poses"], perm=[1, 0, 2]),
        helper.make_node("Transpose", ["actions_tsk"], ["actions"], perm=[1, 0, 2]),
        helper.make_node("Transpose", ["log_probs_ts"], ["log_probs"], perm=[1, 0]),
        helper.make_node("Transpose", ["logits_tsk"], ["logits"], perm=[1, 0, 2]),
        helper.make_node("Transpose", ["means_tsk"], ["means"], perm=[1, 0, 2, 3]),
        helper.make_node("Transpose", ["log_scales_tsk"], ["log_scales"], perm=[1, 0, 2, 3]),
    ]
    consts = [helper.make_tensor(f"idx{i}", TensorProto.INT64, [1], [i]) for i in range(4)]
    inputs, outputs = _model_io(prepare, _dim(sg, "logits", 1))
    graph = helper.make_graph(main_nodes, "policy_rollout", inputs, outputs,
                              initializer=[*pg.initializer, *outer_inits, *consts])
    model = helper.make_model(graph, opset_imports=list(prepare.opset_import), producer_name="mgail-planner-export")
    model.ir_version = prepare.ir_version
    return model


def _rename_node(node: onnx.NodeProto, ren: dict[str, str], prefix: str) -> None:
    """Rename a node's inputs/outputs in place (and, recursively, the names its subgraphs define)."""
    inputs = [ren.get(i, i) if i else i for i in node.input]
    del node.input[:]
    node.input.extend(inputs)
    for attr in node.attribute:
        if attr.type == onnx.AttributeProto.GRAPH:
            _rename_graph(attr.g, dict(ren), prefix)
    outputs = [ren.get(o, o) if o else o for o in node.output]
    del node.output[:]
    node.output.extend(outputs)
    node.name = prefix + node.name if node.name else ""


def _rename_graph(graph: onnx.GraphProto, ren: dict[str, str], prefix: str) -> None:
    for vi in graph.input:
        ren[vi.name] = prefix + vi.name
        vi.name = ren[vi.name]
    for init in graph.initializer:
        ren[init.name] = prefix + init.name
        init.name = ren[init.name]
    for node in graph.node:
        for o in node.output:
            if o:
                ren[o] = prefix + o
        _rename_node(node, ren, prefix)
    for vi in graph.output:
        vi.name = ren.get(vi.name, vi.name)
    for vi in graph.value_info:
        vi.name = ren.get(vi.name, vi.name)


def _tensor_key(t: onnx.TensorProto) -> tuple:
    return (t.data_type, tuple(t.dims), onnx.numpy_helper.to_array(t).tobytes())


def _rename_uses(node: onnx.NodeProto, alias: dict[str, str]) -> None:
    """Point a node's inputs (and its subgraphs' outer-scope uses) at ``alias`` targets."""
    if not alias:
        return
    inputs = [alias.get(i, i) for i in node.input]
    del node.input[:]
    node.input.extend(inputs)
    for attr in node.attribute:
        if attr.type == onnx.AttributeProto.GRAPH:
            for sub in attr.g.node:
                _rename_uses(sub, alias)


def _dim(graph: onnx.GraphProto, output: str, axis: int) -> int:
    for vi in graph.output:
        if vi.name == output:
            return vi.type.tensor_type.shape.dim[axis].dim_value
    raise KeyError(output)
