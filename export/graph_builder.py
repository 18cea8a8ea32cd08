"""A small ONNX graph builder: nodes and constant initializers with unique names (``export.fused_step`` and
``export.prior_nodes`` write the policy's closed-loop step with it)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np
import torch
from onnx import NodeProto, TensorProto, helper, numpy_helper


class Builder:
    """Collects nodes and constant initializers with unique names."""

    def __init__(self, prefix: str):
        self.prefix, self._n = prefix, 0
        self.nodes: list[NodeProto] = []
        self.inits: list[TensorProto] = []

    def name(self, hint: str) -> str:
        self._n += 1
        return f"{self.prefix}{hint}_{self._n}"

    @contextlib.contextmanager
    def scope(self, name: str) -> Iterator[None]:
        """Names made inside carry ``name/`` after the prefix (an onnxruntime profile groups nodes by it)."""
        outer = self.prefix
        self.prefix = f"{outer}{name}/"
        try:
            yield
        finally:
            self.prefix = outer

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
