"""The policy's closed-loop step written directly as ONNX nodes, with the per-step constants folded into
the weights: the same function as ``Policy.step`` + ``GaussianMixture.sample`` + ``log_prob`` +
``delta_step`` (tests/test_export.py checks it against torch), in ~150 nodes instead of the ~340 the
exporter traces (bench/export.py: the per-node cost, not arithmetic, dominates 90 steps of 32 samples).

What is folded (all exact up to float rounding):
* ego features: ``motion / dt / speed_scale`` into the first dense layer; the AV's size term into its bias
  (once per request, outside the loop);
* queries: 1 / sqrt(dh) and the geometry keys W_k G (``geometry_kv``) into one query projection that yields,
  per head, [q, 1, q W_k G]; the frame matrix M acts on the last part through a block-diagonal
  diag(I, M) matmul, giving [q, 1, coef] against keys stored as [W_k h, mask bias, psi];
* attention output: diag(I, M^T) gives [out, phi_mean] and W_o [I; W_v G] (``geometry_kv`` values) maps it
  to the residual in one matmul;
* M itself: bilinear in r = [1, cos h, sin h] and q = [1, x, y], so M = ((r x q) x (r x q)) @ W with one
  constant W (81, 90) built from ``training.encoder._frame_bases``;
* GMM head: action_scale into the mean columns (residual actions: + the previous action); sampling takes
  the hard Gumbel-max choice (the forward value of torch's straight-through estimator).
"""

from __future__ import annotations

import math

import numpy as np
from onnx import TensorProto

from core.scene import DT_S
from export.graph_builder import Builder, _np
from export.prior_nodes import (
    curve_speed_nodes,
    idm_prior_nodes,
    lane_prior_nodes,
    lead_nodes,
    route_frame_nodes,
    route_state_nodes,
    sign_nodes,
)
from export.yield_nodes import yield_nodes
from training.encoder import STATIC_GROUPS, _frame_bases
from training.gmm import ACTION_DIM
from training.lead import INPUT_GAIN as LEAD_INPUT_GAIN
from training.lead import LEAD_FEATURES
from training.model import Policy
from training.route_frame import ROUTE_FRAME_FEATURES

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def frame_weight(num_dirs: int = 2) -> np.ndarray:
    """W (81, nf * np) with M(pose).flatten() = (u x u).flatten() @ W, u = r x q, r = [1, cos h, sin h],
    q = [1, px, py] (scaled position): rotate = sum_a rb_a C_a, translate = sum_b tb_b A_b with rb, tb the
    degree-2 monomials of r and q, so M = rotate @ translate = sum_ab rb_a tb_b C_a @ A_b."""
    a, c = (t.double().numpy() for t in _frame_bases(num_dirs))
    pair = {(0, 0): 0, (0, 1): 1, (0, 2): 2, (1, 1): 3, (1, 2): 4, (2, 2): 5}   # monomial index of v_i v_k
    nf, npsi = a.shape[1], a.shape[2]
    w = np.zeros((3, 3, 3, 3, nf * npsi))                                    # u_(i,j) u_(k,l) = r_i q_j r_k q_l
    for (i, k), ai in pair.items():
        for (j, l), bj in pair.items():
            w[i, j, k, l] = (c[ai] @ a[bj]).ravel()
    return w.reshape(81, nf * npsi)


def step_nodes(b: Builder, policy: Policy, pose: str, motion: str, state: str, ego_bias: str, gumbel: str,
               normal: str, caches: dict[int, tuple[str, str]], ctx: dict[str, str] | None = None,
               tables: dict[str, str] | None = None, batch: str | None = None) -> dict[str, str]:
    """Emit one step. pose (S, 1, 3), motion (S, 3); state (S, Hd); ego_bias (1, hidden) from ``ego_bias_nodes``;
    gumbel (S, K, 1); normal (S, 1, 3); caches[block] = (keys^T (H, c, 1 + n) with key columns [W_k h, bias,
    psi], values (H, 1 + n, dh + P + 1)), both from ``cache_nodes``; tables: the route points' tables
    (``prior_nodes.route_table_nodes``, outer scope; None: built in the step); ctx: the request-static values
    of the lead features and the sign and curve priors (``prior_nodes.request_nodes``, outer scope), the
    per-step ones at this step (lead-feature policies only). ``batch`` (cross-request batching,
    ``export.batched_export``): the name of B (1,) int64; the S rows are then B scenes x S' samples
    (scene-major), the caches per scene (B, H, c, 1 + n) / (B, H, 1 + n, dh + P + 1), and ego_bias, ctx and
    tables per row. Returns names of new_pose, action
    (S, 1, 3), new_motion (S, 3), new_state (S, Hd), log_prob (S, 1), logits (S, K, 1), means, log_scales
    (S, K, 3). Sign-prior policies carry the sign state after the GRU's in ``state`` (S, Hd + 2); its
    lines are the outer-scope inputs ``signs`` and ``signs_mask``."""
    enc, cfg = policy.encoder, policy.encoder.cfg
    if cfg.ego_motion != "full":
        raise ValueError("only the policy's encoder (ego_motion='full') is exported")
    nh, dh, nl, d = cfg.heads, cfg.head_dim, cfg.num_latents, cfg.latent_dim
    scale = 1.0 / math.sqrt(dh)

    # -- ego: pose-free AV state -> latents z (S*L, D); activations stay 2-D so every dense layer is one Gemm
    w1 = _np(enc.ego.dense1.weight)
    kin = np.array([1 / (DT_S * cfg.speed_scale_mps), 1 / (DT_S * cfg.speed_scale_mps), 1 / DT_S])
    pre1 = b.gemm(motion, kin[:, None] * w1[:, :3].T, ego_bias, "ego1")
    # the route state (curvature geometry) once for the lane prior, the route-frame and the lead features
    needs_state = policy.cfg.lane_prior_gain or enc.lead or (enc.route_frame and enc.cfg.route_frame_curvature)
    route_st = route_state_nodes(b, pose, True, tables=tables) if needs_state else None
    if enc.route_frame:                                                          # + the route-frame features
        shared = route_st if enc.cfg.route_frame_curvature else None
        rf = route_frame_nodes(b, pose, enc.cfg.route_frame_curvature, shared, tables)
        pre1 = b.op("Add", [pre1, b.linear(rf, w1[:, 5:5 + ROUTE_FRAME_FEATURES].T, None, "ego_rf")])
    lead_raw: dict[str, str] = {}
    if enc.lead:                                                                 # + the lead features
        assert route_st is not None and ctx is not None
        lead, lead_raw = lead_nodes(b, route_st, motion, ctx)
        c0 = 5 + ROUTE_FRAME_FEATURES
        pre1 = b.op("Add", [pre1, b.linear(lead, LEAD_INPUT_GAIN * w1[:, c0:c0 + LEAD_FEATURES].T, None, "ego_lead")])
    h1 = b.op("Relu", [pre1])
    e = b.layer_norm(b.gemm(h1, _np(enc.ego.dense2.weight).T, _np(enc.ego.dense2.bias), "ego2"), enc.ego.norm,
                     "ego_ln")
    latents = _np(enc.latents)                                                   # (L, D)
    wl, bl = _np(enc.ego_to_latent.weight).T, _np(enc.ego_to_latent.bias)
    if nl == 1:
        z = b.gemm(e, wl, bl + latents[0], "latent")                            # (S, D)
    else:
        e3 = b.op("Unsqueeze", [b.gemm(e, wl, bl, "latent"), b.const([1], "ax", np.int64)])      # (S, 1, D)
        z = b.op("Reshape", [b.op("Add", [e3, b.const(latents)]), b.shape(-1, d)])               # (S*L, D)

    # -- frame matrix M (S, 9, 10) and its block-diagonal extensions per direction count
    sc = cfg.pos_scale_m
    q = b.linear(pose, np.array([[0, 1 / sc, 0], [0, 0, 1 / sc], [0, 0, 0]]), np.array([1.0, 0, 0]), "q")  # [1, x, y]
    r = b.op("Cos", [b.linear(pose, np.array([[0, 0, 0], [0, 0, 0], [0, 1, 1]]), np.array([0, 0, -math.pi / 2]),
                              "ang")])                                           # [1, cos h, sin h]
    u = b.op("Reshape", [b.op("Mul", [b.op("Transpose", [r], perm=[0, 2, 1]), q]), b.shape(0, 1, 9)])
    uu = b.op("Reshape", [b.op("Mul", [b.op("Transpose", [u], perm=[0, 2, 1]), u]), b.shape(0, 1, 81)])
    m_full = b.op("Reshape", [b.op("MatMul", [uu, b.const(frame_weight(2))]), b.shape(0, 9, 10)], "frame")
    ext: dict[int, tuple[str, str]] = {}
    for nd in sorted({enc.groups[g].num_dirs for g in enc.block_groups}):
        nf = 5 + 2 * nd
        m = m_full if nd == 2 else b.op("Slice", [m_full, b.const([0, 0], "st", np.int64),
                                                  b.const([nf, nf + 1], "en", np.int64),
                                                  b.const([1, 2], "ax", np.int64)])
        eye_q = np.zeros((dh + 1 + nf, dh + 2 + nf))
        eye_q[: dh + 1, : dh + 1] = np.eye(dh + 1)
        mq = b.op("Add", [b.op("Pad", [m, b.const([0, dh + 1, dh + 1, 0, 0, 0], "pad", np.int64)]), b.const(eye_q)])
        eye_o = np.zeros((dh + nf + 2, dh + nf + 1))                             # diag(I_dh, M^T, 1)
        eye_o[:dh, :dh] = np.eye(dh)
        eye_o[-1, -1] = 1.0
        mt = b.op("Transpose", [m], perm=[0, 2, 1])
        mo = b.op("Add", [b.op("Pad", [mt, b.const([0, dh, dh, 0, 1, 1], "pad", np.int64)]), b.const(eye_o)])
        ext[nd] = (mq, mo)

    # -- cross-attention blocks
    for i, g in enumerate(enc.block_groups):
        blk, grp = enc.blocks[i], enc.groups[g]
        nf = 5 + 2 * grp.num_dirs
        geom = _np(grp.geometry.weight)                                          # (E, F)
        gk = (_np(blk.wk.weight) @ geom).reshape(nh, dh, nf)
        gv = (_np(blk.wv.weight) @ geom).reshape(nh, dh, nf)
        wq, bq = _np(blk.wq.weight).T * scale, _np(blk.wq.bias) * scale       # (D, H*dh)
        wqf, bqf = [], []
        for h in range(nh):
            wh, bh = wq[:, h * dh:(h + 1) * dh], bq[h * dh:(h + 1) * dh]
            wqf += [wh, np.zeros((d, 1)), wh @ gk[h]]
            bqf += [bh, np.ones(1), bh @ gk[h]]
        wo = _np(blk.wo.weight)                                                  # (D, H*dh)
        # per head [W_o,h^T; (W_o,h W_v G_h)^T; b_o / H]: the last row meets the values' constant-1 column
        # (sum of attention weights = 1), so the Gemm adds the bias and the residual z in one node
        bo = _np(blk.wo.bias)
        wof = np.concatenate([np.concatenate([wo[:, h * dh:(h + 1) * dh].T, (wo[:, h * dh:(h + 1) * dh] @ gv[h]).T,
                                              bo[None] / nh]) for h in range(nh)])  # (H*(dh+F+1), D)
        mq, mo = ext[grp.num_dirs]
        keys_t, values = caches[i]
        c = dh + 2 + nf
        qf = b.gemm(b.layer_norm(z, blk.q_norm, f"qn{i}"), np.concatenate(wqf, 1), np.concatenate(bqf), f"q{i}")
        qe = b.op("MatMul", [b.op("Reshape", [qf, b.shape(-1, nl * nh, dh + 1 + nf)]), mq])     # (S, L*H, c)
        if nl > 1:
            qe = b.op("Reshape", [qe, b.shape(-1, nh, c)])                                     # (S*L, H, c)
        if batch is None:
            qt = b.op("Transpose", [qe], perm=[1, 0, 2])                                       # (H, S*L, c)
            attn = b.op("Softmax", [b.op("MatMul", [qt, keys_t])], axis=-1)                   # (H, S*L, 1+n)
            out = b.op("Transpose", [b.op("MatMul", [attn, values])], perm=[1, 0, 2])         # (S*L, H, dh+P+1)
        else:                                                  # per scene: (B, H, S'*L, c) against its keys
            per_scene = b.op("Concat", [batch, b.const([-1, nh, c], "shape", np.int64)], axis=0)
            qt = b.op("Transpose", [b.op("Reshape", [qe, per_scene])], perm=[0, 2, 1, 3])
            attn = b.op("Softmax", [b.op("MatMul", [qt, keys_t])], axis=-1)                   # (B, H, S'*L, 1+n)
            out = b.op("Reshape", [b.op("Transpose", [b.op("MatMul", [attn, values])], perm=[0, 2, 1, 3]),
                                   b.shape(-1, nh, dh + nf + 2)])                             # (S*L, H, dh+P+1)
        if nl > 1:
            out = b.op("Reshape", [out, b.shape(-1, nl * nh, dh + nf + 2)])                    # (S, L*H, dh+P+1)
        oe = b.op("MatMul", [out, mo])                                                         # (S, L*H, dh+F+1)
        z = b.gemm(b.op("Reshape", [oe, b.shape(-1, nh * (dh + nf + 1))]), wof, z, f"o{i}")    # z + W_o(...) + b_o
        f = b.gemm(b.layer_norm(z, blk.ff_norm, f"fn{i}"), _np(blk.ff.weight).T, _np(blk.ff.bias), f"ff{i}")
        gelu = b.op("Mul", [b.op("Mul", [f, b.op("Add", [b.op("Erf", [b.op("Div", [f, b.const(math.sqrt(2.0))])]),
                                                         b.const(1.0)])]), b.const(0.5)])
        z = b.op("Add", [z, gelu])

    # -- GRU, written out (bench: ~1.5x faster than onnxruntime's GRU kernel for one step of 32 rows)
    # torch: r, z = sigmoid(W_i x + b_i + W_h h + b_h); n = tanh(W_in x + b_in + r (W_hn h + b_hn));
    # h' = (1 - z) n + z h = n + z (h - n)
    hd = policy.cfg.gru_hidden
    gru = policy.gru
    sign_state = None
    if policy.cfg.sign_prior:             # the state is [GRU (Hd), sign prior (2)]
        sign_state = b.op("Slice", [state, b.const([hd], "st", np.int64), b.const([hd + 2], "en", np.int64),
                                    b.const([1], "ax", np.int64)])
        state = b.op("Slice", [state, b.const([0], "st", np.int64), b.const([hd], "en", np.int64),
                               b.const([1], "ax", np.int64)])
    bi, bhh = _np(gru.bias_ih_l0), _np(gru.bias_hh_l0)
    x = z if nl == 1 else b.op("Reshape", [z, b.shape(-1, nl * d)])             # (S, L*D)
    gi = b.gemm(x, _np(gru.weight_ih_l0).T, np.r_[bi[:2 * hd] + bhh[:2 * hd], bi[2 * hd:]], "gru_i")
    gh = b.gemm(state, _np(gru.weight_hh_l0).T, np.r_[np.zeros(2 * hd), bhh[2 * hd:]], "gru_h")
    split = b.const([2 * hd, hd], "split", np.int64)
    gi_rz, gi_n = b.op("Split", [gi, split], "gi", n_out=2, axis=1)
    gh_rz, gh_n = b.op("Split", [gh, split], "gh", n_out=2, axis=1)
    rz = b.op("Sigmoid", [b.op("Add", [gi_rz, gh_rz])])
    r_gate, z_gate = b.op("Split", [rz, b.const([hd, hd], "split", np.int64)], "rz", n_out=2, axis=1)
    n = b.op("Tanh", [b.op("Add", [gi_n, b.op("Mul", [r_gate, gh_n])])])
    new_state = b.op("Add", [n, b.op("Mul", [z_gate, b.op("Sub", [state, n])])])  # (S, Hd)

    # -- GMM head, sample, log-prob, delta dynamics
    k = policy.cfg.num_components
    wh, bh = _np(policy.head.weight).T.copy(), _np(policy.head.bias).copy()   # columns: component-major (K, 7)
    act_scale = _np(policy.action_scale)
    for j in range(ACTION_DIM):
        wh[:, 1 + j::1 + 2 * ACTION_DIM] *= act_scale[j]
        bh[1 + j::1 + 2 * ACTION_DIM] *= act_scale[j]
    raw = b.op("Reshape", [b.gemm(new_state, wh, bh, "head"), b.shape(-1, k, 1 + 2 * ACTION_DIM)])
    logits, means, ls_raw = b.op("Split", [raw, b.const([1, ACTION_DIM, ACTION_DIM], "split", np.int64)], "gmm",
                                 n_out=3, axis=2)
    if policy.cfg.residual_actions:                           # means += previous action or the lane prior
        base = (lane_prior_nodes(b, motion, policy.cfg.lane_prior_gain, route_st, policy.cfg.lane_prior_rate)
                if policy.cfg.lane_prior_gain and route_st is not None else motion)
        if policy.cfg.idm_prior:
            assert route_st is not None and enc.lead
            sign_gap = None
            if sign_state is not None:
                sign_gap, sign_state = sign_nodes(b, route_st, lead_raw, sign_state, ctx)
            v0 = curve_speed_nodes(b, route_st, lead_raw, ctx) if policy.cfg.curve_prior else None
            conflict = None
            if policy.cfg.yield_prior:
                with b.scope("yield"):
                    conflict = yield_nodes(b, route_st, lead_raw, ctx)
            base = idm_prior_nodes(b, motion, base, lead_raw, route_st, sign_gap, v0, conflict)
        means = b.op("Add", [means, b.op("Reshape", [base, b.shape(-1, 1, ACTION_DIM)])])
    lo, hi = _np(policy.log_scale_min), _np(policy.log_scale_max)
    log_scales = b.op("Add", [b.op("Mul", [b.op("Sigmoid", [ls_raw]), b.const(hi - lo)]), b.const(lo)])
    scores = b.op("Add", [logits, gumbel])                                       # (S, K, 1)
    axis1 = b.const([1], "ax", np.int64)
    chosen = b.op("Cast", [b.op("Equal", [scores, b.op("ReduceMax", [scores, axis1], keepdims=1)])],
                  to=TensorProto.FLOAT)
    sd = b.op("Exp", [log_scales])
    per = b.op("Add", [means, b.op("Mul", [sd, normal])])                        # (S, K, 3)
    action = b.op("ReduceSum", [b.op("Mul", [per, chosen]), axis1], keepdims=1)                       # (S, 1, 3)
    zs = b.op("Div", [b.op("Sub", [action, means]), sd])
    comp = b.op("ReduceSum", [b.op("Sub", [b.op("Mul", [b.op("Mul", [zs, zs]), b.const(-0.5)]), log_scales]),
                              b.const([2], "ax", np.int64)], keepdims=1)       # (S, K, 1)
    mix = b.op("Add", [b.op("LogSoftmax", [logits], axis=1), comp])
    log_prob = b.op("Add", [b.op("ReduceLogSumExp", [mix, axis1], keepdims=0),
                            b.const(-ACTION_DIM * _LOG_SQRT_2PI)])                # (S, 1)
    rot = np.zeros((3, 9))                                                       # pose' = pose + a @ R(h)
    rot[1, 0] = rot[2, 1] = rot[1, 4] = rot[0, 8] = 1.0                          # R[0,0] = R[1,1] = c, R[0,1] = s
    rot[2, 3] = -1.0                                                             # R[1,0] = -s, R[2,2] = 1
    rmat = b.op("Reshape", [b.op("MatMul", [r, b.const(rot)]), b.shape(-1, 3, 3)])
    new_pose = b.op("Add", [pose, b.op("MatMul", [action, rmat])])
    new_motion = b.op("Reshape", [action, b.shape(-1, ACTION_DIM)])
    if sign_state is not None:
        new_state = b.op("Concat", [new_state, sign_state], axis=1)
    return {"new_pose": new_pose, "action": action, "new_motion": new_motion, "new_state": new_state,
            "log_prob": log_prob, "logits": logits, "means": means, "log_scales": log_scales}


def ego_bias_nodes(b: Builder, policy: Policy, size: str) -> str:
    """(1, hidden): the first ego dense layer's bias plus its size term, once per request."""
    enc = policy.encoder
    w1 = _np(enc.ego.dense1.weight)
    return b.linear(size, w1[:, 3:5].T / enc.cfg.size_scale_m, _np(enc.ego.dense1.bias), "ego_bias")


def cache_nodes(b: Builder, policy: Policy, name_of: dict[int, tuple[str, str]]) -> dict[int, tuple[str, str]]:
    """Keys reordered to [W_k h, bias, psi] and transposed to (..., H, c, 1 + n), values with a constant-1
    column appended (..., H, 1 + n, dh + P + 1), once per request; name_of[block] = the prepare graph's
    (keys, values) outputs."""
    enc, cfg = policy.encoder, policy.encoder.cfg
    dh = cfg.head_dim
    out = {}
    for i, g in enumerate(enc.block_groups):
        keys, values = name_of[i]
        p = 6 + 2 * enc.groups[g].num_dirs
        perm = np.r_[np.arange(dh), dh + p, dh + np.arange(p)]
        axis = 2 if g in STATIC_GROUPS else 3
        reordered = b.op("Gather", [keys, b.const(perm, "perm", np.int64)], axis=axis)
        pads = np.zeros(2 * (axis + 1), np.int64)
        pads[-1] = 1                                                             # a constant-1 value column
        values1 = b.op("Pad", [values, b.const(pads, "pad", np.int64), b.const(1.0)], mode="constant")
        out[i] = (b.op("Transpose", [reordered], perm=[0, 2, 1] if axis == 2 else [0, 1, 3, 2]), values1)
    return out
