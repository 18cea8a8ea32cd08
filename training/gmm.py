"""Gaussian mixture over delta actions a = (dx_m, dy_m, dheading_rad) in the AV's *current* frame.

Covariance form: diagonal, one log-scale per component and dimension. Why diagonal:
* the action is already expressed in the AV's own frame, where the three dimensions are close to
  decorrelated for a vehicle (forward progress, small lateral drift, small yaw); the correlations that
  remain (turning: dy and dheading grow together) are what the K = 8 components model;
* sampling is ``mean + scale * noise`` and the log-density is elementwise: both export to ONNX as a few
  elementwise ops (a full covariance needs a Cholesky factor, a triangular solve and 3 more outputs per
  component);
* the scales' range is bounded per dimension by the head that predicts them (``squash_log_scales``):
  a scripted expert is nearly deterministic, so an unbounded likelihood would drive the scales to zero
  and the log-density to +inf; the floor keeps it finite (dx, dy >= 1 mm, dheading >= 1e-4 rad by
  default) and the ceiling keeps sampled actions physical.

Component choice: ``sample`` draws the component with the Gumbel-max trick from *explicit* Gumbel noise
(so a sample is a pure function of the parameters and the noise, which is what the exported policy takes
as an input), and makes it differentiable with the straight-through Gumbel-softmax estimator: the forward
pass uses the hard one-hot choice (an exact sample from the mixture), the backward pass the gradient of
``softmax((logits + g) / tau)``. The Gaussian part is reparameterised: ``mean_k + scale_k * eps``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

ACTION_DIM = 3
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass(frozen=True)
class GaussianMixture:
    """logits: (..., K) unnormalised mixture weights; means, log_scales: (..., K, 3)."""

    logits: torch.Tensor
    means: torch.Tensor
    log_scales: torch.Tensor

    @property
    def num_components(self) -> int:
        return int(self.logits.shape[-1])

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        """log pi(action) for action (..., 3) -> (...), computed with a log-sum-exp over components."""
        z = (action.unsqueeze(-2) - self.means) * torch.exp(-self.log_scales)          # (..., K, 3)
        comp = (-0.5 * z.square() - self.log_scales - _LOG_SQRT_2PI).sum(-1)            # (..., K)
        return torch.logsumexp(F.log_softmax(self.logits, dim=-1) + comp, dim=-1)

    def component_weights(self, gumbel: torch.Tensor, tau: float = 1.0, straight_through: bool = True
                          ) -> torch.Tensor:
        """(..., K) one-hot of argmax(logits + gumbel); with ``straight_through`` its gradient is that of
        softmax((logits + gumbel) / tau); without, the choice carries no gradient (exact, piecewise
        constant: what a finite-difference check sees)."""
        scores = self.logits + gumbel
        hard = F.one_hot(scores.argmax(-1), self.num_components).to(self.logits.dtype)
        if not straight_through:
            return hard
        soft = torch.softmax(scores / tau, dim=-1)
        return hard - soft.detach() + soft

    def sample(self, gumbel: torch.Tensor, normal: torch.Tensor, tau: float = 1.0,
               straight_through: bool = True) -> torch.Tensor:
        """A reparameterised sample (..., 3) from Gumbel noise (..., K) and standard normal noise (..., 3).

        The forward value is exactly ``means[k] + exp(log_scales[k]) * normal`` with
        ``k = argmax(logits + gumbel)``: a draw from the mixture when gumbel ~ Gumbel(0, 1) i.i.d. and
        normal ~ N(0, I). Gradients reach the means and scales of the chosen component and, through the
        straight-through weights, the logits.
        """
        w = self.component_weights(gumbel, tau, straight_through)                        # (..., K)
        per_component = self.means + torch.exp(self.log_scales) * normal.unsqueeze(-2)    # (..., K, 3)
        return (w.unsqueeze(-1) * per_component).sum(-2)

    def mode_of_best_component(self) -> torch.Tensor:
        """(..., 3) mean of the most likely component (a deterministic action)."""
        k = self.logits.argmax(-1, keepdim=True)
        return torch.gather(self.means, -2, k.unsqueeze(-1).expand(*k.shape, ACTION_DIM)).squeeze(-2)


def gumbel_from_uniform(u: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """Gumbel(0, 1) noise from uniform (0, 1) noise: -log(-log u)."""
    u = u.clamp(eps, 1.0 - eps)
    return -torch.log(-torch.log(u))


def draw_noise(shape: tuple[int, ...], num_components: int, generator: torch.Generator | None = None,
               dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """(gumbel (*shape, K), normal (*shape, 3)) for ``GaussianMixture.sample``."""
    u = torch.rand((*shape, num_components), generator=generator, dtype=dtype)
    return gumbel_from_uniform(u), torch.randn((*shape, ACTION_DIM), generator=generator, dtype=dtype)


def squash_log_scales(raw: torch.Tensor, log_min: torch.Tensor, log_max: torch.Tensor) -> torch.Tensor:
    """Map unbounded head outputs (..., 3) into [log_min, log_max] per dimension with a sigmoid: a clamp
    that never has a zero gradient (a hard clamp would freeze a scale once it hits a bound)."""
    return log_min + (log_max - log_min) * torch.sigmoid(raw)
