"""The latent cross-attention block of ``training.encoder``'s stack, in its two forms: ``attend_naive`` on
tokens already moved into the AV's current frame, and ``attend_factored`` on keys and values cached once
per scene in the scene frame (``factored_kv``, ``geometry_kv``), the frame entering through the matrix M on
the query side. Why the two agree exactly: the ``training.encoder`` module docstring.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

_NEG = -1e9  # logit of a padding token: finite, so softmax stays NaN-free in any dtype


class CrossAttentionBlock(nn.Module):
    """Latents (..., L, D) attend to one group's tokens (residual), then a residual dense layer. A learned
    null token (key and value, no geometry) keeps attention defined when every token is padding."""

    def __init__(self, latent_dim: int, embed_dim: int, heads: int, head_dim: int):
        super().__init__()
        inner = heads * head_dim
        self.heads, self.head_dim = heads, head_dim
        self.q_norm = nn.LayerNorm(latent_dim)
        self.wq = nn.Linear(latent_dim, inner)
        self.wk = nn.Linear(embed_dim, inner)
        self.wv = nn.Linear(embed_dim, inner)
        self.null_k = nn.Parameter(torch.randn(heads, 1, head_dim) * 0.02)
        self.null_v = nn.Parameter(torch.zeros(heads, 1, head_dim))
        self.wo = nn.Linear(inner, latent_dim)
        self.ff_norm = nn.LayerNorm(latent_dim)
        self.ff = nn.Linear(latent_dim, latent_dim)

    def split_tokens(self, t: torch.Tensor) -> torch.Tensor:
        """(..., n, H*dh) -> (..., H, n, dh)"""
        return t.unflatten(-1, (self.heads, self.head_dim)).transpose(-2, -3)

    def token_kv(self, content: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pose-free keys and values (..., H, n, dh) of token contents (..., n, E)."""
        return self.split_tokens(self.wk(content)), self.split_tokens(self.wv(content))

    def factored_kv(self, content: torch.Tensor, psi: torch.Tensor, mask: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The cached form of a group for this block: content (B, 1, T', n, E), psi (B, 1, T' or 1, n, P),
        mask (B, 1, T' or 1, n) -> keys (B, 1, T', H, 1 + n, dh + P + 1) = [W_k h, psi, mask bias] and
        values (B, 1, T', H, 1 + n, dh + P) = [W_v h, psi], the null token first (psi 0, bias 0).
        With queries [Q / sqrt(dh), M-term, 1] one matmul gives every logit (content, geometry and
        padding mask) and one matmul every value and the attention-weighted psi."""
        k, v = self.token_kv(content)
        lead = k.shape[:-2]                                                        # (B, 1, T', H)
        n, p = k.shape[-2], psi.shape[-1]
        psi_h = psi.unsqueeze(-3).expand(*lead, n, p)
        bias = torch.zeros_like(mask, dtype=k.dtype).masked_fill(~mask, _NEG).unsqueeze(-2).unsqueeze(-1)
        keys = torch.cat([k, psi_h, bias.expand(*lead, n, 1)], dim=-1)
        values = torch.cat([v, psi_h], dim=-1)
        null_k = torch.cat([self.null_k, self.null_k.new_zeros(self.heads, 1, p + 1)], -1).expand(*lead, 1, -1)
        null_v = torch.cat([self.null_v, self.null_v.new_zeros(self.heads, 1, p)], -1).expand(*lead, 1, -1)
        return torch.cat([null_k, keys], dim=-2), torch.cat([null_v, values], dim=-2)

    def _queries(self, z: torch.Tensor) -> torch.Tensor:
        """Scaled queries (..., H, L, dh)."""
        return self.split_tokens(self.wq(self.q_norm(z))) * (1.0 / math.sqrt(self.head_dim))

    def _residual(self, z: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """out (..., H, L, dh) attention output -> residual attention, then the residual dense layer."""
        z = z + self.wo(out.transpose(-2, -3).flatten(-2))
        return z + F.gelu(self.ff(self.ff_norm(z)))

    def attend_naive(self, z: torch.Tensor, tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """z (B, S, T, L, D); tokens (B, S, T, n, E) already in the AV frame; mask (B, *, *, n)."""
        q = self._queries(z)
        k, v = self.token_kv(tokens)
        logits = (q @ k.transpose(-1, -2)).masked_fill(~mask[..., None, None, :], _NEG)
        null = (q * self.null_k).sum(-1, keepdim=True)                             # (..., H, L, 1)
        attn = torch.softmax(torch.cat([null, logits], dim=-1), dim=-1)
        return self._residual(z, attn[..., 1:] @ v + attn[..., :1] * self.null_v)

    def geometry_kv(self, geometry: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(W_k G, W_v G) as (H, dh, F) for the group's geometry weight G (E, F): parameters only, so the
        static cache holds them."""
        return (self.wk.weight @ geometry).view(self.heads, self.head_dim, -1), \
            (self.wv.weight @ geometry).view(self.heads, self.head_dim, -1)

    def attend_factored(self, z: torch.Tensor, keys: torch.Tensor, values: torch.Tensor, frame: torch.Tensor,
                        gk: torch.Tensor, gv: torch.Tensor) -> torch.Tensor:
        """z (B, S, T, L, D); keys, values from ``factored_kv``, shared by the S samples (T' = 1 or T);
        frame M (B, S, T, F, P); gk, gv from ``geometry_kv``.

        The samples (and, for T' = 1, the steps) are folded into the query rows so that the shared keys
        and values are multiplied in place, never copied per sample."""
        q = self._queries(z)                                                        # (B, S, T, H, L, dh)
        b, s, t, h, l, dh = q.shape
        tk = keys.shape[2]

        def fold(x: torch.Tensor) -> torch.Tensor:                                 # -> (B, T', H, rows, c)
            if tk == 1:
                return x.permute(0, 3, 1, 2, 4, 5).reshape(b, 1, h, s * t * l, x.shape[-1])
            return x.permute(0, 2, 3, 1, 4, 5).reshape(b, t, h, s * l, x.shape[-1])

        def unfold(x: torch.Tensor) -> torch.Tensor:                               # -> (B, S, T, H, L, c)
            if tk == 1:
                return x.reshape(b, h, s, t, l, x.shape[-1]).permute(0, 2, 3, 1, 4, 5)
            return x.reshape(b, t, h, s, l, x.shape[-1]).permute(0, 3, 1, 2, 4, 5)

        m = frame.unsqueeze(-3)                                                     # (B, S, T, 1, F, P)
        coef = torch.einsum("...hld,hdf->...hlf", q, gk) @ m                        # (B, S, T, H, L, P)
        q_ext = torch.cat([q, coef, torch.ones_like(q[..., :1])], dim=-1)
        attn = torch.softmax(fold(q_ext) @ keys[:, 0].transpose(-1, -2), dim=-1)   # (B, T', H, rows, 1 + n)
        out = unfold(attn @ values[:, 0])                                           # (B, S, T, H, L, dh + P)
        phi_mean = out[..., dh:] @ m.transpose(-1, -2)                              # (B, S, T, H, L, F)
        return self._residual(z, out[..., :dh] + torch.einsum("...hlf,hdf->...hld", phi_mean, gv))
