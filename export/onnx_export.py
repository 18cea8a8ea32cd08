"""Torch -> ONNX: a trained policy as one onnxruntime graph that rolls out S samples x T steps in closed loop.

Why this form (``bench/export.py`` measures it): the model's efficient encoder already splits the work into
what is done once per scene and what is done per sample and step (``training.model``). The export keeps that
split and moves the whole closed loop into the graph:

* *prepare* (once per request): ``encode_static`` (per-block keys/values of roadgraph and route),
  ``encode_dynamic`` for the history steps (the GRU's teacher-forced warm-up, ``Policy.warm_up``) and for
  the T rollout steps (agents and light states at every step, shared by all samples);
* *step* (per step, S samples): ``Policy.step`` -> GMM -> ``GaussianMixture.sample`` with the given noise
  -> ``log_prob`` -> ``delta_step``;
* *model.onnx* = prepare followed by an ONNX ``Loop`` whose body is the step (the caches are outer-scope
  values, the per-step agent/light caches and noise are gathered by the loop counter). One ``run`` per request:
  no per-step Python, no per-step copies of the caches in and out of the session. The shipped body is the step
  written as fused ONNX nodes (``export.fused_step``, 160 nodes); the step traced from ``StepGraph`` by
  torch.export (~340 nodes) is kept as ``step="traced"`` for the cross-check test and the benchmark, where it
  is ~2x slower inside the Loop (bench/results/export.md).

Shapes: the feature sizes are fixed by the ``FeatureConfig``; the number of samples S and the horizon T are
dynamic (limits in the manifest: ``MAX_SAMPLES``, ``MAX_HORIZON_STEPS``). Batch = one scene, no batch dim.
Everything is float32; masks are bool.

Torch only here; ``export.runtime`` runs the result with numpy + onnxruntime; ``export.package`` writes a run
as a model directory (``planner export``); ``export.references`` holds the torch rollout on the same inputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
import onnx.numpy_helper
import torch
from onnx import TensorProto, helper
from torch import nn

from core.features import FeatureConfig
from core.scene import CURRENT_STEP, SEGMENT_STEPS
from training.encoder import STATIC_GROUPS, DynamicCache, GroupCache, StaticCache
from training.inputs import StaticInputs, StepInputs, av_track_from_packed, delta_step
from training.model import Policy

OPSET = 18
MAX_SAMPLES = 128
MAX_HORIZON_STEPS = SEGMENT_STEPS - CURRENT_STEP - 1      # 135 = 9 s at 15 Hz: the longest logged future

PACKED_INPUTS = ("ego", "ego_mask", "agents", "agents_mask", "roadgraph", "roadgraph_mask", "lights",
                 "lights_mask", "route", "route_mask")
STEP_INPUTS = ("agents_future", "agents_future_mask", "light_states")
SIGN_INPUTS = ("signs", "signs_mask")     # sign-prior policies only (PolicyConfig.sign_prior)
NOISE_INPUTS = ("gumbel", "normal")
MODEL_INPUTS = (*PACKED_INPUTS, *STEP_INPUTS, *NOISE_INPUTS)


def prepare_inputs(policy: Policy) -> tuple[str, ...]:
    """The prepare graph's inputs (and, with the noise after them, the rollout model's)."""
    return (*PACKED_INPUTS, *STEP_INPUTS, *(SIGN_INPUTS if policy.cfg.sign_prior else ()))


def model_inputs(policy: Policy) -> tuple[str, ...]:
    return (*prepare_inputs(policy), *NOISE_INPUTS)
MODEL_OUTPUTS = ("poses", "actions", "log_probs", "logits", "means", "log_scales")


def _cache_names(policy: Policy) -> tuple[list[str], list[str]]:
    """Names of the per-block key/value caches: static (roadgraph, route) and dynamic (lights, agents)."""
    static: list[str] = []
    dynamic: list[str] = []
    for i, g in enumerate(policy.encoder.block_groups):
        (static if g in STATIC_GROUPS else dynamic).extend([f"{g}{i}_keys", f"{g}{i}_values"])
    return static, dynamic


class PrepareGraph(nn.Module):
    """Packed features of one scene (+ agents and light states over the T rollout steps) -> the caches, the
    warmed-up GRU state and the AV's current pose, motion and size.

    Rollout step k sees agents at current + k (k = 0: ``agents[:, -1]``; k >= 1: ``agents_future[k - 1]``)
    and ``light_states[k]``; history steps see the packed agents and the packed (current) light states.
    Outputs: state (1, Hd), pose (1, 3), motion (1, 3), size (1, 2), then per static block keys/values
    (H, 1 + n, c) and per dynamic block keys/values (T + 1, H, 1 + n, c)."""

    def __init__(self, policy: Policy, history: int):
        super().__init__()
        self.policy, self.history = policy, history

    def forward(self, ego, ego_mask, agents, agents_mask, roadgraph, roadgraph_mask, lights, lights_mask, route,
                route_mask, agents_future, agents_future_mask, light_states, signs=None, signs_mask=None):
        policy, h = self.policy, self.history
        static = StaticInputs(roadgraph[None], roadgraph_mask[None], route[None], route_mask[None], lights[None],
                              lights_mask[None], None if signs is None else signs[None],
                              None if signs_mask is None else signs_mask[None])
        cache = policy.encode_static(static)
        track = av_track_from_packed(ego[None], ego_mask[None])
        hist_lights = lights[:, 4:8].unsqueeze(0).expand(h - 1, -1, -1)
        hist = StepInputs(agents.transpose(0, 1)[None, : h - 1], agents_mask.transpose(0, 1)[None, : h - 1],
                          hist_lights[None])
        state = policy.warm_up(cache, policy.encode_dynamic(cache, hist), track.steps(0, h - 1))[:, 0]
        # T + 1 steps (the last one unused: it avoids a symbolic T - 1 that torch.export would guard on)
        roll_agents = torch.cat([agents[:, -1][None], agents_future], dim=0)
        roll_mask = torch.cat([agents_mask[:, -1][None], agents_future_mask], dim=0)
        roll_lights = torch.cat([light_states, light_states[-1:]], dim=0)
        dynamic = policy.encode_dynamic(cache, StepInputs(roll_agents[None], roll_mask[None], roll_lights[None]))
        outs = [state, track.pose[:, -1], track.motion[:, -1], track.size]
        for i, g in enumerate(policy.encoder.block_groups):
            if g in STATIC_GROUPS:
                k, v = cache.groups[g].kv[i]
                outs += [k[0, 0, 0], v[0, 0, 0]]                                  # (H, 1 + n, c)
        for i, g in enumerate(policy.encoder.block_groups):
            if g not in STATIC_GROUPS:
                k, v = dynamic.groups[g].kv[i]
                outs += [k[0, 0], v[0, 0]]                                        # (T, H, 1 + n, c)
        return tuple(outs)


class StepGraph(nn.Module):
    """One closed-loop step for S samples: caches (static ones whole, dynamic ones at this step), pose,
    motion (S, 3), GRU state (S, Hd), size (1, 2), noise gumbel (S, K), normal (S, 3) -> new pose, new GRU
    state, action (S, 3), log_prob (S,), and the GMM (logits (S, K), means, log_scales (S, K, 3)).
    Exactly ``Policy.step`` + ``GaussianMixture.sample`` + ``log_prob`` + ``delta_step`` of ``Policy.rollout``."""

    def __init__(self, policy: Policy):
        super().__init__()
        self.policy = policy

    def forward(self, pose, motion, state, size, gumbel, normal, *caches):
        policy = self.policy
        enc = policy.encoder
        if enc.route_frame or policy.cfg.sign_prior:
            raise ValueError("the traced step takes no route points or signs: export route-frame policies with the "
                             "fused step (the default)")
        it = iter(caches)
        static_groups: dict[str, GroupCache] = {}
        dynamic_groups: dict[str, GroupCache] = {}
        for i, g in enumerate(enc.block_groups):                                 # same order as PrepareGraph
            if g in STATIC_GROUPS:
                k, v = next(it), next(it)
                static_groups.setdefault(g, GroupCache(mask=None)).kv[i] = (k[None, None, None], v[None, None, None])
        for i, g in enumerate(enc.block_groups):
            if g not in STATIC_GROUPS:
                k, v = next(it), next(it)
                dynamic_groups.setdefault(g, GroupCache(mask=None)).kv[i] = (k[None, None, None], v[None, None, None])
        geometry_kv = {i: enc.blocks[i].geometry_kv(enc.groups[g].geometry.weight)
                       for i, g in enumerate(enc.block_groups)}
        cache = StaticCache(static_groups, None, None, None, None, False, geometry_kv)
        gmm, new_state = policy.step(cache, DynamicCache(dynamic_groups, 1), pose[None], motion[None], size,
                                     state[None])
        action = gmm.sample(gumbel[None], normal[None])
        log_prob = gmm.log_prob(action)
        new_pose = delta_step(pose[None], action)
        return (new_pose[0], new_state[0], action[0], log_prob[0], gmm.logits[0], gmm.means[0],
                gmm.log_scales[0])


STEP_IN = ("pose", "motion", "state", "size", "gumbel", "normal")
STEP_OUT = ("new_pose", "new_state", "action", "log_prob", "logits", "means", "log_scales")


@dataclass(frozen=True)
class ExportedGraphs:
    prepare: onnx.ModelProto
    step: onnx.ModelProto | None    # the traced step graph (step="traced" only)
    model: onnx.ModelProto          # prepare + Loop(step): the whole rollout


def _to_onnx(module: nn.Module, args: tuple, input_names: list[str], output_names: list[str],
             dynamic_shapes: dict) -> onnx.ModelProto:
    """``torch.export`` + the dynamo ONNX exporter: symbolic S and T, and after its optimizer a graph with
    about half the nodes of the TorchScript exporter's (whose shape arithmetic also trips onnxruntime's
    constant folding inside a ``Loop`` body)."""
    with torch.no_grad():
        program = torch.export.export(module.eval(), args, dynamic_shapes=dynamic_shapes)
        onnx_program = torch.onnx.export(program, args, input_names=input_names, output_names=output_names,
                                         opset_version=OPSET, dynamo=True, optimize=True, verbose=False)
    if onnx_program is None:
        raise RuntimeError("torch.onnx.export returned no program")
    return onnx_program.model_proto


def example_inputs(policy: Policy, features: FeatureConfig, num_samples: int = 23, horizon: int = 14,
                   seed: int = 0) -> dict[str, torch.Tensor]:
    """Random (but well-formed) model inputs: the export's trace example and the tests' random inputs."""
    g = torch.Generator().manual_seed(seed)
    f = features
    h, n, r, l, p, k = f.history, f.max_agents, f.roadgraph_points, f.max_lights, f.route_points, \
        policy.cfg.num_components

    def states(*shape):
        x = torch.randn(*shape, 7, generator=g)
        x[..., :2] *= 20.0
        head = torch.rand(shape, generator=g) * 6.283
        x[..., 2], x[..., 3] = torch.cos(head), torch.sin(head)
        x[..., 4] = torch.rand(shape, generator=g) * 12.0
        x[..., 5], x[..., 6] = 4.5, 2.0
        return x

    def mask(*shape, p_true=0.8):
        return torch.rand(shape, generator=g) < p_true

    def one_hot(*shape):
        return torch.nn.functional.one_hot(torch.randint(0, 4, shape, generator=g), 4).float()

    ego = states(h)
    ego[:, 0] = torch.linspace(-8.0, 0.0, h)
    ego[:, 1] = 0.0
    ego[:, 2], ego[:, 3] = 1.0, 0.0
    ego_mask = torch.ones(h, dtype=torch.bool)
    ego_mask[:2] = False
    ego[~ego_mask] = 0.0
    rg = torch.randn(r, 7, generator=g) * 30.0
    rg[:, 2:4] = torch.nn.functional.normalize(torch.randn(r, 2, generator=g), dim=-1)
    rg[:, 4:7] = torch.nn.functional.one_hot(torch.randint(0, 3, (r,), generator=g), 3).float()
    lights = torch.cat([torch.randn(l, 2, generator=g) * 30.0,
                        torch.nn.functional.normalize(torch.randn(l, 2, generator=g), dim=-1), one_hot(l)], -1)
    route = torch.cat([torch.stack([torch.arange(p) * 4.0, torch.zeros(p)], -1),
                       torch.tensor([[1.0, 0.0]]).expand(p, 2)], -1)
    u = torch.rand(num_samples, horizon, k, generator=g).clamp(1e-9, 1 - 1e-9)
    x = {
        "ego": ego, "ego_mask": ego_mask, "agents": states(n, h), "agents_mask": mask(n, h), "roadgraph": rg,
        "roadgraph_mask": mask(r), "lights": lights, "lights_mask": mask(l), "route": route,
        "route_mask": torch.arange(p) < p - 3, "agents_future": states(horizon, n),
        "agents_future_mask": mask(horizon, n), "light_states": one_hot(horizon, l),
        "gumbel": -torch.log(-torch.log(u)), "normal": torch.randn(num_samples, horizon, 3, generator=g),
    }
    if policy.cfg.sign_prior:     # sign lines on the route (y = 0) facing along it, 40 and 70 m ahead, the rest random
        x["signs"] = torch.cat([torch.tensor([[40.0, 0.0, 1.0, 0.0], [70.0, 0.3, 1.0, 0.0]]),
                                torch.cat([torch.randn(f.max_signs, 2, generator=g) * 30.0,
                                           torch.nn.functional.normalize(torch.randn(f.max_signs, 2, generator=g),
                                                                         dim=-1)], -1)])[: f.max_signs]
        x["signs_mask"] = mask(f.max_signs)
    return x


def export_graphs(policy: Policy, features: FeatureConfig, step: str = "fused") -> ExportedGraphs:
    """The prepare graph (traced from the model's own code by torch.export) and the rollout model: prepare +
    ``Loop`` over the step. ``step="fused"`` (shipped): the step written as ONNX nodes with its constants
    folded (``export.fused_step``); ``"traced"``: the step traced by torch.export (``StepGraph``; ~2x the
    nodes, kept for bench/export.py's comparison and as a cross-check)."""
    policy = policy.eval().float()
    x = example_inputs(policy, features)
    static_names, dynamic_names = _cache_names(policy)
    prepare_out = ["state0", "pose0", "motion0", "size", *static_names, *dynamic_names]
    prep_module = PrepareGraph(policy, features.history)
    names = prepare_inputs(policy)
    if policy.cfg.sign_prior and not features.max_signs:
        raise ValueError("a sign-prior policy needs features with max_signs > 0")
    prep_args = tuple(x[n] for n in names)
    t_dim = torch.export.Dim("T", min=1, max=MAX_HORIZON_STEPS)
    prep_shapes = {n: ({0: t_dim} if n in STEP_INPUTS else None) for n in names}
    prepare = _to_onnx(prep_module, prep_args, list(names), prepare_out, prep_shapes)
    if step == "fused":
        return ExportedGraphs(prepare, None, fused_loop_model(prepare, policy, static_names, dynamic_names))
    if step != "traced":
        raise ValueError(f"step must be 'fused' or 'traced', got {step!r}")
    with torch.no_grad():
        prep_vals = dict(zip(prepare_out, prep_module(*prep_args), strict=True))
    s = x["gumbel"].shape[0]
    step_caches = [prep_vals[n] for n in static_names] + [prep_vals[n][0] for n in dynamic_names]
    step_args = (prep_vals["pose0"].expand(s, 3).contiguous(), prep_vals["motion0"].expand(s, 3).contiguous(),
                 prep_vals["state0"].expand(s, -1).contiguous(), prep_vals["size"], x["gumbel"][:, 0],
                 x["normal"][:, 0], *step_caches)
    s_dim = torch.export.Dim("S", min=1, max=MAX_SAMPLES)
    step_shapes = {"pose": {0: s_dim}, "motion": {0: s_dim}, "state": {0: s_dim}, "size": None,
                   "gumbel": {0: s_dim}, "normal": {0: s_dim}, "caches": tuple(None for _ in step_caches)}
    step_model = _to_onnx(StepGraph(policy), step_args, [*STEP_IN, *static_names, *dynamic_names],
                          list(STEP_OUT), step_shapes)
    return ExportedGraphs(prepare, step_model, loop_model(prepare, step_model, static_names, dynamic_names))


def _model_io(prepare: onnx.ModelProto, k: int) -> tuple[list, list]:
    """The rollout model's declared inputs (prepare's, with T named, + the noise) and outputs."""
    f32 = TensorProto.FLOAT
    inputs = []
    for vi in prepare.graph.input:
        vi = onnx.ValueInfoProto.FromString(vi.SerializeToString())
        if vi.name in STEP_INPUTS:
            vi.type.tensor_type.shape.dim[0].dim_param = "T"
        inputs.append(vi)
    inputs += [helper.make_tensor_value_info("gumbel", f32, ["S", "T", k]),
               helper.make_tensor_value_info("normal", f32, ["S", "T", 3])]
    outputs = [helper.make_tensor_value_info("poses", f32, ["S", "T+1", 3]),
               helper.make_tensor_value_info("actions", f32, ["S", "T", 3]),
               helper.make_tensor_value_info("log_probs", f32, ["S", "T"]),
               helper.make_tensor_value_info("logits", f32, ["S", "T", k]),
               helper.make_tensor_value_info("means", f32, ["S", "T", k, 3]),
               helper.make_tensor_value_info("log_scales", f32, ["S", "T", k, 3])]
    return inputs, outputs


def fused_loop_model(prepare: onnx.ModelProto, policy: Policy, static_names: list[str],
                     dynamic_names: list[str]) -> onnx.ModelProto:
    """prepare + per-request constants (ego bias, reordered/transposed keys, noise per step) + ``Loop`` over
    ``fused_step.step_nodes``: ``MODEL_INPUTS`` -> ``MODEL_OUTPUTS``. Carried: pose (S, 1, 3), motion (S, 3), GRU
    state (S, Hd); scanned: pose, action, log_prob and the GMM."""
    from export.fused_step import Builder, cache_nodes, ego_bias_nodes, step_nodes

    enc = policy.encoder
    k = policy.cfg.num_components
    hd = policy.state_size
    outer = Builder("pre/")
    blocks = {}
    names = iter([*static_names, *dynamic_names])
    for i, g in enumerate(enc.block_groups):
        if g in STATIC_GROUPS:
            blocks[i] = (next(names), next(names))
    for i, g in enumerate(enc.block_groups):
        if g not in STATIC_GROUPS:
            blocks[i] = (next(names), next(names))
    caches = cache_nodes(outer, policy, blocks)
    ego_bias = ego_bias_nodes(outer, policy, "size")
    gumbel_t = outer.op("Unsqueeze", [outer.op("Transpose", ["gumbel"], perm=[1, 0, 2]),
                                      outer.const([3], "ax", np.int64)])                    # (T, S, K, 1)
    normal_t = outer.op("Unsqueeze", [outer.op("Transpose", ["normal"], perm=[1, 0, 2]),
                                      outer.const([2], "ax", np.int64)])                    # (T, S, 1, 3)
    shape = outer.op("Shape", ["normal"])
    n_samples = outer.op("Gather", [shape, outer.const([0], "i", np.int64)], axis=0)
    horizon = outer.op("Squeeze", [outer.op("Gather", [shape, outer.const([1], "i", np.int64)], axis=0)])
    s13 = outer.op("Concat", [n_samples, outer.const([1, 3], "i", np.int64)], axis=0)
    pose_init = outer.op("Expand", [outer.op("Unsqueeze", ["pose0", outer.const([0], "ax", np.int64)]), s13])
    motion_init = outer.op("Expand", ["motion0", outer.op("Concat", [n_samples, outer.const([3], "i", np.int64)],
                                                         axis=0)])
    state_init = outer.op("Expand", ["state0", outer.op("Concat", [n_samples, outer.const([hd], "i", np.int64)],
                                                       axis=0)])

    body = Builder("step/")
    step_caches = {}
    for i, g in enumerate(enc.block_groups):
        keys_t, values = caches[i]
        if g in STATIC_GROUPS:
            step_caches[i] = (keys_t, values)
        else:
            step_caches[i] = (body.op("Gather", [keys_t, "iter"], axis=0), body.op("Gather", [values, "iter"], axis=0))
    gumbel = body.op("Gather", [gumbel_t, "iter"], axis=0)
    normal = body.op("Gather", [normal_t, "iter"], axis=0)
    context = None
    if enc.lead:        # rollout step k sees the agents at current + k and light_states[k] (as PrepareGraph)
        last = outer.const([-1], "i", np.int64)
        roll_agents = outer.op("Concat", [outer.op("Transpose", [outer.op("Gather", ["agents", last], axis=1)],
                                                   perm=[1, 0, 2]), "agents_future"], axis=0)       # (T + 1, N, 7)
        roll_mask = outer.op("Concat", [outer.op("Transpose", [outer.op("Gather", ["agents_mask", last], axis=1)],
                                                 perm=[1, 0]), "agents_future_mask"], axis=0)      # (T + 1, N)
        states = outer.op("Concat", ["light_states", outer.op("Gather", ["light_states", last], axis=0)], axis=0)
        red = outer.op("Greater", [outer.op("ReduceSum", [outer.op("Slice", [states, outer.const([1], "st", np.int64),
                                                                              outer.const([3], "en", np.int64),
                                                                              outer.const([2], "ax", np.int64)]),
                                                          outer.const([2], "ax", np.int64)], keepdims=0),
                                   outer.const(0.5)])                                                # (T + 1, L)
        context = tuple(body.op("Gather", [t, "iter"], axis=0) for t in (roll_agents, roll_mask, red))
    out = step_nodes(body, policy, "pose_in", "motion_in", "state_in", ego_bias, gumbel, normal, step_caches,
                     context)
    # body outputs name the producing values directly; a value both carried and scanned (the pose) or a body
    # input (cond) needs one Identity
    body.nodes.append(helper.make_node("Identity", ["cond_in"], ["cond_out"]))
    body.nodes.append(helper.make_node("Identity", [out["new_pose"]], ["scan_new_pose"]))
    carried = {"cond_out": "cond_out", "pose_out": out["new_pose"], "motion_out": out["new_motion"],
               "state_out": out["new_state"]}
    scanned = {"scan_new_pose": "scan_new_pose", **{f"scan_{n}": out[n] for n in ("action", "log_prob", "logits",
                                                                                    "means", "log_scales")}}
    f32 = TensorProto.FLOAT
    body_graph = helper.make_graph(
        body.nodes, "rollout_step",
        [helper.make_tensor_value_info("iter", TensorProto.INT64, []),
         helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
         *(helper.make_tensor_value_info(n, f32, None) for n in ("pose_in", "motion_in", "state_in"))],
        [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
         *(helper.make_tensor_value_info(n, f32, None) for n in (*list(carried.values())[1:], *scanned.values()))],
        initializer=body.inits)

    post = Builder("post/")
    true = post.const(True, "true", np.bool_)
    loop_out = post.op("Loop", [horizon, true, pose_init, motion_init, state_init], "loop", n_out=9, body=body_graph)
    poses_tsl, actions_tsl, lp_ts1, logits_tsk1, means_tsk, ls_tsk = loop_out[3:]
    all_poses = post.op("Concat", [post.op("Unsqueeze", [pose_init, post.const([0], "ax", np.int64)]), poses_tsl],
                        axis=0)                                                             # (T+1, S, 1, 3)

    def to_sample_major(x: str, squeeze: int | None, out_name: str, rank: int = 4) -> None:
        perm = [1, 0, *range(2, rank)]
        t = post.op("Transpose", [x], perm=perm)
        if squeeze is None:
            post.nodes.append(helper.make_node("Identity", [t], [out_name]))
        else:
            post.nodes.append(helper.make_node("Squeeze", [t, post.const([squeeze], "ax", np.int64)], [out_name]))

    to_sample_major(all_poses, 2, "poses")
    to_sample_major(actions_tsl, 2, "actions")
    to_sample_major(lp_ts1, 2, "log_probs", rank=3)
    to_sample_major(logits_tsk1, 3, "logits")
    to_sample_major(means_tsk, None, "means")
    to_sample_major(ls_tsk, None, "log_scales")

    inputs, outputs = _model_io(prepare, k)
    graph = helper.make_graph([*prepare.graph.node, *outer.nodes, *post.nodes], "policy_rollout", inputs, outputs,
                              initializer=[*prepare.graph.initializer, *outer.inits, *post.inits])
    model = helper.make_model(graph, opset_imports=list(prepare.opset_import), producer_name="mgail-planner-export")
    model.ir_version = prepare.ir_version
    return model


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


def checked_bytes(model: onnx.ModelProto) -> bytes:
    """Serialized bytes, checked by ``onnx.checker`` (full check: shape inference too)."""
    onnx.checker.check_model(model, full_check=True)
    return model.SerializeToString()


# ----------------------------------------------------------------------------------------------------
# A trained run -> models/NAME (model.onnx + manifest.json)
