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
import torch
from onnx import NodeProto, TensorProto, helper, numpy_helper

from core.scene import DT_S
from core.sim.driver import MAX_BRAKE_MPS2
from training.encoder import STATIC_GROUPS, _frame_bases
from training.gmm import ACTION_DIM
from training.lead import (
    _FAR,
    ALIGNED_COS,
    CORRIDOR_M,
    GAP_SCALE_M,
    IDM_ACCEL_MPS2,
    IDM_DECEL_MPS2,
    IDM_DESIRED_SPEED_MPS,
    IDM_HEADWAY_S,
    IDM_MIN_GAP_M,
    LEAD_FEATURES,
    RANGE_M,
    SPEED_SCALE_MPS,
    STOP_LINE_CORRIDOR_M,
)
from training.lead import INPUT_GAIN as LEAD_INPUT_GAIN
from training.model import Policy
from training.route_frame import PRIOR_MAX_CURVATURE, ROUTE_FRAME_FEATURES, ROUTE_OFFSET_SCALE_M

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class Builder:
    """Collects nodes and constant initializers with unique names."""

    def __init__(self, prefix: str):
        self.prefix, self._n = prefix, 0
        self.nodes: list[NodeProto] = []
        self.inits: list[TensorProto] = []

    def name(self, hint: str) -> str:
        self._n += 1
        return f"{self.prefix}{hint}_{self._n}"

    def const(self, value, hint: str = "c", dtype=np.float32) -> str:
        name = self.name(hint)
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def op(self, op_type: str, inputs: list[str], hint: str | None = None, n_out: int = 1, **attrs):
        outs = [self.name(hint or op_type.lower()) for _ in range(n_out)]
        self.nodes.append(helper.make_node(op_type, inputs, outs, name=self.name(op_type), **attrs))
        return outs[0] if n_out == 1 else outs

    def shape(self, *dims: int) -> str:
        return self.const(np.array(dims, dtype=np.int64), "shape", np.int64)

    def linear(self, x: str, w: np.ndarray, b: np.ndarray | None, hint: str) -> str:
        y = self.op("MatMul", [x, self.const(w, hint + "_w")], hint)
        return y if b is None else self.op("Add", [y, self.const(b, hint + "_b")], hint)

    def gemm(self, x: str, w: np.ndarray, c: np.ndarray | str, hint: str) -> str:
        """x (M, K) @ w (K, N) + c: one node (c a constant bias or a tensor name)."""
        c_name = c if isinstance(c, str) else self.const(c, hint + "_b")
        return self.op("Gemm", [x, self.const(w, hint + "_w"), c_name], hint)

    def layer_norm(self, x: str, ln: torch.nn.LayerNorm, hint: str) -> str:
        return self.op("LayerNormalization", [x, self.const(_np(ln.weight), hint + "_g"),
                                              self.const(_np(ln.bias), hint + "_b")], hint, axis=-1,
                       epsilon=float(ln.eps))


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().double().cpu().numpy()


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
               normal: str, caches: dict[int, tuple[str, str]], context: tuple[str, str, str] | None = None
               ) -> dict[str, str]:
    """Emit one step. pose (S, 1, 3), motion (S, 3); state (S, Hd); ego_bias (1, hidden) from ``ego_bias_nodes``;
    gumbel (S, K, 1); normal (S, 1, 3); caches[block] = (keys^T (H, c, 1 + n) with key columns [W_k h, bias,
    psi], values (H, 1 + n, dh + P + 1)), both from ``cache_nodes``; context: this step's agents, their mask and
    red lights (``lead_nodes``; lead-feature policies only). Returns names of new_pose, action
    (S, 1, 3), new_motion (S, 3), new_state (S, Hd), log_prob (S, 1), logits (S, K, 1), means, log_scales
    (S, K, 3)."""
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
    route_st = route_state_nodes(b, pose, True) if needs_state else None
    if enc.route_frame:                                                          # + the route-frame features
        shared = route_st if enc.cfg.route_frame_curvature else None
        rf = route_frame_nodes(b, pose, enc.cfg.route_frame_curvature, shared)
        pre1 = b.op("Add", [pre1, b.linear(rf, w1[:, 5:5 + ROUTE_FRAME_FEATURES].T, None, "ego_rf")])
    lead_raw: dict[str, str] = {}
    if enc.lead:                                                                 # + the lead features
        assert route_st is not None and context is not None
        lead, lead_raw = lead_nodes(b, route_st, motion, context)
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
        qt = b.op("Transpose", [qe], perm=[1, 0, 2])                                           # (H, S*L, c)
        attn = b.op("Softmax", [b.op("MatMul", [qt, keys_t])], axis=-1)                       # (H, S*L, 1+n)
        out = b.op("Transpose", [b.op("MatMul", [attn, values])], perm=[1, 0, 2])             # (S*L, H, dh+P+1)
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
        base = (lane_prior_nodes(b, motion, policy.cfg.lane_prior_gain, route_st)
                if policy.cfg.lane_prior_gain and route_st is not None else motion)
        if policy.cfg.idm_prior:
            assert route_st is not None and enc.lead
            base = idm_prior_nodes(b, motion, base, lead_raw, route_st)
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
    return {"new_pose": new_pose, "action": action, "new_motion": new_motion, "new_state": new_state,
            "log_prob": log_prob, "logits": logits, "means": means, "log_scales": log_scales}


def route_frame_nodes(b: Builder, pose: str, curvature: bool = True, st: dict[str, str] | None = None) -> str:
    """``training.route_frame.route_frame_features`` for pose (S, 1, 3) against the outer-scope model inputs
    ``route`` (P, 4) and ``route_mask`` (P,): (S, 3). ``st``: ``route_state_nodes`` of the same geometry, if
    the caller has them."""
    st = st or route_state_nodes(b, pose, curvature)
    feats = b.op("Concat", [b.op("Tanh", [b.op("Mul", [st["offset"], b.const(1.0 / ROUTE_OFFSET_SCALE_M)])]),
                            st["sin_err"], b.op("Sub", [st["cos_err"], b.const(1.0)])], axis=2)     # (S, 1, 3)
    return b.op("Reshape", [b.op("Mul", [feats, st["valid"]]), b.shape(-1, ROUTE_FRAME_FEATURES)])


def lane_prior_nodes(b: Builder, motion: str, gain: float, st: dict[str, str]) -> str:
    """``training.route_frame.lane_prior_action`` for the previous action ``motion`` (S, 3) and the route state
    ``st`` (``route_state_nodes`` with curvature) at the pose: (S, 3)."""
    col = b.shape(-1, 1)
    dx = b.op("Slice", [motion, b.const([0], "st", np.int64), b.const([1], "en", np.int64),
                        b.const([1], "ax", np.int64)])                                      # (S, 1)
    ds = b.op("Max", [dx, b.const(0.0)])
    turn = b.op("Sub", [b.op("Reshape", [st["kappa"], col]),
                        b.op("Add", [b.op("Mul", [b.op("Reshape", [st["offset"], col]), b.const(gain * gain)]),
                                     b.op("Mul", [b.op("Reshape", [st["sin_err"], col]), b.const(2.0 * gain)])])])
    dh = b.op("Mul", [ds, b.op("Clip", [turn, b.const(-PRIOR_MAX_CURVATURE), b.const(PRIOR_MAX_CURVATURE)])])
    prior = b.op("Concat", [dx, b.op("Mul", [b.op("Mul", [ds, dh]), b.const(0.5)]), dh], axis=1)   # (S, 3)
    valid = st["valid"]                                                                      # (1,)
    return b.op("Add", [b.op("Mul", [prior, valid]), b.op("Mul", [motion, b.op("Sub", [b.const(1.0), valid])])])


def route_state_nodes(b: Builder, pose: str, curvature: bool = True, cos_sin: bool = False) -> dict[str, str]:
    """``training.route_frame.route_state`` for pose (S, 1, 3) against the outer-scope model inputs ``route``
    (P, 4) and ``route_mask`` (P,): offset, sin_err, cos_err (S, 1, 1), kappa and along (S, 1, 1; with
    ``curvature`` only) and valid (1,). ``cos_sin``: pose is (S, 1, 4) [x, y, cos h, sin h] (agents, stop
    lines: ONNX has no atan2)."""
    ax1, ax2 = b.const([1], "ax", np.int64), b.const([2], "ax", np.int64)
    xy = b.op("Slice", ["route", b.const([0], "st", np.int64), b.const([2], "en", np.int64), ax1])   # (P, 2)
    dirs = b.op("Slice", ["route", b.const([2], "st", np.int64), b.const([4], "en", np.int64), ax1])
    maskf = b.op("Cast", ["route_mask"], to=TensorProto.FLOAT)
    penalty = b.op("Mul", [b.op("Sub", [b.const(1.0), maskf]), b.const(1e12)])   # (P,)
    pxy = b.op("Slice", [pose, b.const([0], "st", np.int64), b.const([2], "en", np.int64), ax2])     # (S, 1, 2)
    diff = b.op("Sub", [xy, pxy])                                                  # (S, P, 2)
    d2 = b.op("Add", [b.op("ReduceSum", [b.op("Mul", [diff, diff]), ax2], keepdims=0), penalty])      # (S, P)
    k = b.op("ArgMin", [d2], axis=1, keepdims=0)                                   # (S,)

    def at(t: str, idx: str) -> str:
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
        last = b.op("Max", [b.op("Sub", [b.op("Cast", [b.op("ReduceSum", [maskf], keepdims=0)], to=TensorProto.INT64),
                                         one]), b.const(0, "zero", np.int64)])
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
           "valid": b.op("ReduceMax", [maskf, b.const([0], "ax", np.int64)], keepdims=1)}  # (1,)
    if curvature:
        out["kappa"], out["along"] = kappa, along
    return out


def lead_nodes(b: Builder, av: dict[str, str], motion: str, context: tuple[str, str, str]
               ) -> tuple[str, dict[str, str]]:
    """``training.lead.lead_features`` (S, 6) for the AV's route state ``av`` (``route_state_nodes`` with
    curvature) and previous action ``motion`` (S, 3); context = this step's agents (N, 7), their mask (N,)
    and red-or-yellow (L,) (bool); the stop lines are the outer-scope input ``lights`` (L, 8) and
    ``lights_mask``, the AV's size the outer-scope ``size`` (1, 2). Also returns ``training.lead.lead_state``
    and the AV's speed and length as (S, 1) / (1, 1) names (has, gap, speed, has_red, line, av_speed,
    av_len) for ``idm_prior_nodes``."""
    agents, agents_mask, red = context
    ax1 = b.const([1], "ax", np.int64)

    def cols(t: str, lo: int, hi: int) -> str:
        return b.op("Slice", [t, b.const([lo], "st", np.int64), b.const([hi], "en", np.int64), ax1])

    def row(t: str) -> str:                                                    # (M, 1, 1) -> (1, M)
        return b.op("Reshape", [t, b.shape(1, -1)])

    av_along = b.op("Reshape", [av["along"], b.shape(-1, 1)])                  # (S, 1)
    av_speed = b.op("Mul", [cols(motion, 0, 1), b.const(1.0 / DT_S)])          # (S, 1)
    av_len = b.op("Slice", ["size", b.const([0, 0], "st", np.int64), b.const([1, 1], "en", np.int64),
                            b.const([0, 1], "ax", np.int64)])                  # (1, 1)

    def nearest(cand: str, dist: str) -> tuple[str, str, str]:
        """min over the candidates (S, M) of dist: (has (S, 1) float, value (S, 1), index (S, 1))."""
        masked = b.op("Where", [cand, dist, b.const(_FAR)])
        return (b.op("ReduceMax", [b.op("Cast", [cand], to=TensorProto.FLOAT), ax1], keepdims=1),
                b.op("ReduceMin", [masked, ax1], keepdims=1), b.op("ArgMin", [masked], axis=1, keepdims=1))

    def gap_feature(has: str, g: str) -> str:
        scaled = b.op("Tanh", [b.op("Mul", [b.op("Max", [g, b.const(0.0)]), b.const(1.0 / GAP_SCALE_M)])])
        return b.op("Where", [b.op("Greater", [has, b.const(0.5)]), scaled, b.const(1.0)])

    def aligned_near(st: dict[str, str], corridor: float) -> str:
        return b.op("And", [b.op("Less", [b.op("Abs", [row(st["offset"])]), b.const(corridor)]),
                            b.op("And", [b.op("Greater", [row(st["cos_err"]), b.const(ALIGNED_COS)]),
                                         b.op("Greater", [st["valid"], b.const(0.5)])])])

    def both(*conds: str) -> str:
        out = conds[0]
        for c in conds[1:]:
            out = b.op("And", [out, c])
        return out

    # the lead: agents as (N, 1, 4) [x, y, cos, sin] on the route
    ag_pose = b.op("Unsqueeze", [b.op("Concat", [cols(agents, 0, 2), cols(agents, 2, 4)], axis=1), ax1])
    on = route_state_nodes(b, ag_pose, True, cos_sin=True)
    ahead = b.op("Sub", [row(on["along"]), av_along])                          # (S, N)
    half = b.op("Mul", [b.op("Add", [row(cols(agents, 5, 6)), av_len]), b.const(0.5)])
    gap = b.op("Sub", [ahead, half])
    cand = both(row(agents_mask), aligned_near(on, CORRIDOR_M), b.op("Greater", [ahead, b.const(0.0)]),
                b.op("Less", [gap, b.const(RANGE_M)]))
    has, g, idx = nearest(cand, gap)
    speeds = b.op("Mul", [row(cols(agents, 4, 5)), row(on["cos_err"])])        # (1, N)
    shape = b.op("Shape", [gap])
    lead_v = b.op("GatherElements", [b.op("Expand", [speeds, shape]), idx], axis=1)          # (S, 1)
    inv = b.const(1.0 / SPEED_SCALE_MPS)
    feats = [has, gap_feature(has, g), b.op("Mul", [b.op("Mul", [has, lead_v]), inv]),
             b.op("Mul", [b.op("Mul", [has, b.op("Sub", [lead_v, av_speed])]), inv])]

    # the next red light's stop line on the route
    l_pose = b.op("Unsqueeze", [b.op("Slice", ["lights", b.const([0], "st", np.int64), b.const([4], "en", np.int64),
                                               ax1]), ax1])                    # (L, 1, 4)
    ls = route_state_nodes(b, l_pose, True, cos_sin=True)
    to_line = b.op("Sub", [row(ls["along"]), av_along])                        # (S, L)
    stop = both(row(red), row("lights_mask"), aligned_near(ls, STOP_LINE_CORRIDOR_M),
                b.op("Greater", [to_line, b.const(-1.0)]), b.op("Less", [to_line, b.const(RANGE_M)]))
    has_red, gl, _ = nearest(stop, to_line)
    feats += [has_red, gap_feature(has_red, gl)]
    raw = {"has": has, "gap": g, "speed": b.op("Mul", [has, lead_v]), "has_red": has_red, "line": gl,
           "av_speed": av_speed, "av_len": av_len}
    return b.op("Concat", feats, axis=1), raw                                  # (S, 6)


def idm_prior_nodes(b: Builder, motion: str, prior: str, lead: dict[str, str], st: dict[str, str]) -> str:
    """``PolicyConfig.idm_prior``: the lane prior ``prior`` (S, 3) with its dx from
    ``training.lead.idm_prior_accel`` on the raw lead state of ``lead_nodes`` (where the route is valid)."""
    v = lead["av_speed"]

    def idm(gap: str, dv: str) -> str:
        s_star = b.op("Add", [b.const(IDM_MIN_GAP_M), b.op("Max", [b.op("Add", [
            b.op("Mul", [v, b.const(IDM_HEADWAY_S)]),
            b.op("Mul", [b.op("Mul", [v, dv]), b.const(1.0 / (2.0 * math.sqrt(IDM_ACCEL_MPS2 * IDM_DECEL_MPS2)))])]),
            b.const(0.0)])])
        ratio = b.op("Div", [s_star, b.op("Max", [gap, b.const(0.1)])])
        vr = b.op("Mul", [v, b.const(1.0 / IDM_DESIRED_SPEED_MPS)])
        vr2 = b.op("Mul", [vr, vr])
        free = b.op("Sub", [b.const(1.0), b.op("Mul", [vr2, vr2])])
        return b.op("Mul", [b.op("Sub", [free, b.op("Mul", [ratio, ratio])]), b.const(IDM_ACCEL_MPS2)])

    line_gap = b.op("Where", [b.op("Greater", [lead["has_red"], b.const(0.5)]),
                              b.op("Add", [b.op("Sub", [lead["line"], b.op("Mul", [lead["av_len"], b.const(0.5)])]),
                                           b.const(IDM_MIN_GAP_M - 0.5)]), b.const(_FAR)])
    a = b.op("Min", [idm(lead["gap"], b.op("Sub", [v, lead["speed"]])), idm(line_gap, v)])
    a = b.op("Clip", [a, b.const(-MAX_BRAKE_MPS2), b.const(IDM_ACCEL_MPS2)])
    dx = b.op("Slice", [motion, b.const([0], "st", np.int64), b.const([1], "en", np.int64),
                        b.const([1], "ax", np.int64)])                                      # (S, 1)
    new_dx = b.op("Max", [b.op("Add", [dx, b.op("Mul", [a, b.const(DT_S * DT_S)])]), b.const(0.0)])
    valid = st["valid"]
    new_dx = b.op("Add", [b.op("Mul", [new_dx, valid]), b.op("Mul", [dx, b.op("Sub", [b.const(1.0), valid])])])
    rest = b.op("Slice", [prior, b.const([1], "st", np.int64), b.const([3], "en", np.int64),
                          b.const([1], "ax", np.int64)])
    return b.op("Concat", [new_dx, rest], axis=1)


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
