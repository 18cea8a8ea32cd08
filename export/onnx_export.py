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
  torch.export (~340 nodes) is kept as ``step="traced"`` (``export.loop_model``) for the cross-check test and
  the benchmark, where it is ~2x slower inside the Loop (bench/results/export.md). What the fused body needs
  of the request that does not follow the AV (the route's tables, the agents' and stop lines' projections
  onto the route, ``export.prior_nodes.request_nodes``) is computed once before the Loop.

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
import torch
from onnx import TensorProto, helper
from torch import nn

from core.features import FeatureConfig
from core.scene import CURRENT_STEP, LIGHT_YELLOW, SEGMENT_STEPS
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
    batched: onnx.ModelProto | None = None   # B scenes in one call (export.batched_export; batched=True only)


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


def export_graphs(policy: Policy, features: FeatureConfig, step: str = "fused",
                  batched: bool = False) -> ExportedGraphs:
    """The prepare graph (traced from the model's own code by torch.export) and the rollout model: prepare +
    ``Loop`` over the step. ``step="fused"`` (shipped): the step written as ONNX nodes with its constants
    folded (``export.fused_step``); ``"traced"``: the step traced by torch.export (``StepGraph``; ~2x the
    nodes, kept for bench/export.py's comparison and as a cross-check). ``batched`` (fused only): also the
    rollout of B scenes in one call (``export.batched_export``)."""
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
        model = fused_loop_model(prepare, policy, static_names, dynamic_names)
        batch = None
        if batched:
            from export.batched_export import batched_loop_model

            batch = batched_loop_model(prepare, model, policy, static_names, dynamic_names)
        return ExportedGraphs(prepare, None, model, batch)
    if batched:
        raise ValueError("the batched rollout is built on the fused step only")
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
    from export.loop_model import loop_model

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


@dataclass(frozen=True)
class SceneValues:
    """What the fused step reads of one request, computed before the ``Loop`` (names in the graph): per block
    (keys^T, values) (``fused_step.cache_nodes``; the dynamic ones (T + 1, ...)), the ego bias (1, hidden),
    the route's tables (``prior_nodes.route_table_nodes``, None: the policy reads no route) and the request
    values of the lead features and priors (``prior_nodes.request_nodes``: static (1, M), per step
    (T + 1, 1, M))."""

    caches: dict[int, tuple[str, str]]
    ego_bias: str
    tables: dict[str, str] | None
    static: dict[str, str]
    per_step: dict[str, str]


def block_names(policy: Policy, static_names: list[str], dynamic_names: list[str]) -> dict[int, tuple[str, str]]:
    """block -> the prepare graph's (keys, values) outputs."""
    enc = policy.encoder
    blocks = {}
    names = iter([*static_names, *dynamic_names])
    for i, g in enumerate(enc.block_groups):
        if g in STATIC_GROUPS:
            blocks[i] = (next(names), next(names))
    for i, g in enumerate(enc.block_groups):
        if g not in STATIC_GROUPS:
            blocks[i] = (next(names), next(names))
    return blocks


def scene_nodes(b, policy: Policy, blocks: dict[int, tuple[str, str]], compact: bool = False) -> SceneValues:
    """The per-request part of the fused rollout after prepare: everything the step needs that does not
    follow the AV (once per request, outside the ``Loop``). ``compact``: a per-step value may have a size of
    its own (``yield_nodes.yield_request_nodes``; the one-scene graph: the batched one stacks the scenes')."""
    from export.fused_step import cache_nodes, ego_bias_nodes
    from export.prior_nodes import request_nodes, route_chord_nodes, route_table_nodes

    enc = policy.encoder
    caches = cache_nodes(b, policy, blocks)
    ego_bias = ego_bias_nodes(b, policy, "size")
    uses_route = bool(policy.cfg.lane_prior_gain or enc.lead or enc.route_frame)
    tables = route_table_nodes(b) if uses_route else None
    static: dict[str, str] = {}
    per_step: dict[str, str] = {}
    if enc.lead:        # rollout step k sees the agents at current + k and light_states[k] (as PrepareGraph)
        assert tables is not None
        last = b.const([-1], "i", np.int64)
        roll_agents = b.op("Concat", [b.op("Transpose", [b.op("Gather", ["agents", last], axis=1)], perm=[1, 0, 2]),
                                      "agents_future"], axis=0)                                  # (T + 1, N, 7)
        roll_mask = b.op("Concat", [b.op("Transpose", [b.op("Gather", ["agents_mask", last], axis=1)], perm=[1, 0]),
                                    "agents_future_mask"], axis=0)                               # (T + 1, N)
        states = b.op("Concat", ["light_states", b.op("Gather", ["light_states", last], axis=0)], axis=0)
        red = b.op("Greater", [b.op("ReduceSum", [b.op("Slice", [states, b.const([1], "st", np.int64),
                                                                 b.const([3], "en", np.int64),
                                                                 b.const([2], "ax", np.int64)]),
                                                  b.const([2], "ax", np.int64)], keepdims=0),
                               b.const(0.5)])                                                    # (T + 1, L)
        yellow = (b.op("Greater", [b.op("Gather", [states, b.const(LIGHT_YELLOW, "i", np.int64)], axis=2),
                                   b.const(0.5)]) if policy.cfg.light_dilemma else None)      # (T + 1, L)
        chord = route_chord_nodes(b) if policy.cfg.curve_prior or policy.cfg.yield_prior else None
        static, per_step = request_nodes(b, tables, roll_agents, roll_mask, red, signs=policy.cfg.sign_prior,
                                         curve=policy.cfg.curve_prior, chord=chord, yellow=yellow)
        if policy.cfg.yield_prior:
            from export.yield_nodes import yaw_rate_nodes, yield_request_nodes
            with b.scope("yield"):
                yaw = yaw_rate_nodes(b, roll_agents, roll_mask) if policy.cfg.yield_turning else None
                per_step.update(yield_request_nodes(b, tables, roll_agents, roll_mask, per_step["agent_ok"], chord,
                                                    compact=compact, yaw_rate=yaw))
    return SceneValues(caches, ego_bias, tables, static, per_step)


def step_loop_body(policy: Policy, sv: SceneValues, gumbel_t: str, normal_t: str,
                   batch: str | None = None) -> onnx.GraphProto:
    """The ``Loop`` body: gathers this step's dynamic caches, noise and per-step request values at the loop
    counter and runs ``fused_step.step_nodes``. Carried: pose, motion, state; scanned: pose, action,
    log_prob, logits, means, log_scales. ``batch``: see ``fused_step.step_nodes``."""
    from export.fused_step import Builder, step_nodes

    enc = policy.encoder
    body = Builder("step/")
    step_caches = {}
    for i, g in enumerate(enc.block_groups):
        keys_t, values = sv.caches[i]
        if g in STATIC_GROUPS:
            step_caches[i] = (keys_t, values)
        else:
            step_caches[i] = (body.op("Gather", [keys_t, "iter"], axis=0), body.op("Gather", [values, "iter"], axis=0))
    gumbel = body.op("Gather", [gumbel_t, "iter"], axis=0)
    normal = body.op("Gather", [normal_t, "iter"], axis=0)
    ctx = None
    if enc.lead:
        ctx = {**sv.static, **{k: body.op("Gather", [v, "iter"], axis=0) for k, v in sv.per_step.items()}}
    out = step_nodes(body, policy, "pose_in", "motion_in", "state_in", sv.ego_bias, gumbel, normal, step_caches,
                     ctx, sv.tables, batch)
    # body outputs name the producing values directly; a value both carried and scanned (the pose) or a body
    # input (cond) needs one Identity
    body.nodes.append(helper.make_node("Identity", ["cond_in"], ["cond_out"]))
    body.nodes.append(helper.make_node("Identity", [out["new_pose"]], ["scan_new_pose"]))
    carried = [out["new_pose"], out["new_motion"], out["new_state"]]
    scanned = ["scan_new_pose", *(out[n] for n in ("action", "log_prob", "logits", "means", "log_scales"))]
    f32 = TensorProto.FLOAT
    graph = helper.make_graph(
        body.nodes, "rollout_step",
        [helper.make_tensor_value_info("iter", TensorProto.INT64, []),
         helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
         *(helper.make_tensor_value_info(n, f32, None) for n in ("pose_in", "motion_in", "state_in"))],
        [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
         *(helper.make_tensor_value_info(n, f32, None) for n in (*carried, *scanned))],
        initializer=body.inits)
    return graph


def loop_nodes(post, body_graph: onnx.GraphProto, horizon: str, pose_init: str, motion_init: str, state_init: str,
               names: dict[str, str]) -> None:
    """The ``Loop`` and its sample-major outputs (S, T [+ 1], ...) under ``names[output]``."""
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

    to_sample_major(all_poses, 2, names["poses"])
    to_sample_major(actions_tsl, 2, names["actions"])
    to_sample_major(lp_ts1, 2, names["log_probs"], rank=3)
    to_sample_major(logits_tsk1, 3, names["logits"])
    to_sample_major(means_tsk, None, names["means"])
    to_sample_major(ls_tsk, None, names["log_scales"])


def noise_per_step(b, gumbel: str, normal: str) -> tuple[str, str]:
    """gumbel (S, T, K), normal (S, T, 3) -> (T, S, K, 1), (T, S, 1, 3): gathered by the loop counter."""
    gumbel_t = b.op("Unsqueeze", [b.op("Transpose", [gumbel], perm=[1, 0, 2]), b.const([3], "ax", np.int64)])
    normal_t = b.op("Unsqueeze", [b.op("Transpose", [normal], perm=[1, 0, 2]), b.const([2], "ax", np.int64)])
    return gumbel_t, normal_t


def fused_loop_model(prepare: onnx.ModelProto, policy: Policy, static_names: list[str],
                     dynamic_names: list[str]) -> onnx.ModelProto:
    """prepare + per-request constants (``scene_nodes``: ego bias, reordered/transposed keys, the route's and
    the lead features' request values; noise per step) + ``Loop`` over ``fused_step.step_nodes``:
    ``MODEL_INPUTS`` -> ``MODEL_OUTPUTS``. Carried: pose (S, 1, 3), motion (S, 3), GRU state (S, Hd);
    scanned: pose, action, log_prob and the GMM."""
    from export.fused_step import Builder

    k = policy.cfg.num_components
    hd = policy.state_size
    outer = Builder("pre/")
    sv = scene_nodes(outer, policy, block_names(policy, static_names, dynamic_names), compact=True)
    gumbel_t, normal_t = noise_per_step(outer, "gumbel", "normal")
    shape = outer.op("Shape", ["normal"])
    n_samples = outer.op("Gather", [shape, outer.const([0], "i", np.int64)], axis=0)
    horizon = outer.op("Squeeze", [outer.op("Gather", [shape, outer.const([1], "i", np.int64)], axis=0)])
    s13 = outer.op("Concat", [n_samples, outer.const([1, 3], "i", np.int64)], axis=0)
    pose_init = outer.op("Expand", [outer.op("Unsqueeze", ["pose0", outer.const([0], "ax", np.int64)]), s13])
    motion_init = outer.op("Expand", ["motion0", outer.op("Concat", [n_samples, outer.const([3], "i", np.int64)],
                                                         axis=0)])
    state_init = outer.op("Expand", ["state0", outer.op("Concat", [n_samples, outer.const([hd], "i", np.int64)],
                                                       axis=0)])
    body_graph = step_loop_body(policy, sv, gumbel_t, normal_t)
    post = Builder("post/")
    loop_nodes(post, body_graph, horizon, pose_init, motion_init, state_init, {n: n for n in MODEL_OUTPUTS})
    inputs, outputs = _model_io(prepare, k)
    graph = helper.make_graph([*prepare.graph.node, *outer.nodes, *post.nodes], "policy_rollout", inputs, outputs,
                              initializer=[*prepare.graph.initializer, *outer.inits, *post.inits])
    model = helper.make_model(graph, opset_imports=list(prepare.opset_import), producer_name="mgail-planner-export")
    model.ir_version = prepare.ir_version
    return model


def checked_bytes(model: onnx.ModelProto) -> bytes:
    """Serialized bytes, checked by ``onnx.checker`` (full check: shape inference too)."""
    onnx.checker.check_model(model, full_check=True)
    return model.SerializeToString()


# ----------------------------------------------------------------------------------------------------
# A trained run -> models/NAME (model.onnx + manifest.json)
