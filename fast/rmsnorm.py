r"""RMSNorm with its forward and backward written out: the fast form of ``networks.RMSNorm``.

The plain form (networks.py) calls ``F.rms_norm`` on a float32 copy of the input and casts the
result back. This form computes the same function with the big tensors touched a few times
each: the statistics are accumulated in float32, the per-element tensors stay in the input's
dtype (bfloat16 under autocast: no float32 copy of an activation is made), and only x and the
row statistics are saved for the backward pass. Autograd of the composite ``F.rms_norm`` on a
CPU makes about twice the passes over memory.
"""

from __future__ import annotations

import torch


class RMSNormFunction(torch.autograd.Function):
    r"""y = x · r · g with r = 1/√(mean(x²) + ε) over the last dimension, and its gradient

        ∂L/∂g = Σ_rows ∂L/∂y ⊙ n,   n = x · r
        ∂L/∂x = r · (d − n · mean(d ⊙ n)),   d = ∂L/∂y ⊙ g

    r and mean(d ⊙ n) are accumulated in float32 (float64 for float64 input); the products are
    formed in x's dtype. Shapes: x (..., W), weight (W,) → (..., W) in x's dtype.
    """

    @staticmethod
    def forward(ctx, x, weight, eps):
        width, acc = x.shape[-1], torch.promote_types(x.dtype, torch.float32)
        sum_sq = torch.linalg.vector_norm(x, 2, dim=-1, keepdim=True, dtype=acc).square_()
        rstd = torch.rsqrt(sum_sq.div_(width).add_(eps))  # (..., 1) r, in float32 or float64
        ctx.save_for_backward(x, weight, rstd)
        return (x * rstd.to(x.dtype)).mul_(weight.to(x.dtype))

    @staticmethod
    def backward(ctx, grad):
        x, weight, rstd = ctx.saved_tensors
        width, dtype = x.shape[-1], x.dtype
        acc = rstd.dtype
        normed = x * rstd.to(dtype)  # n
        grad_weight = None
        if ctx.needs_input_grad[1]:
            grad_weight = (grad * normed).reshape(-1, width).sum(0, dtype=acc).to(weight.dtype)
        d = grad * weight.to(dtype)
        proj = (d * normed).sum(-1, keepdim=True, dtype=acc).div_(width)  # mean(d ⊙ n)
        grad_x = d.sub_(normed.mul_(proj.to(dtype))).mul_(rstd.to(dtype))
        return grad_x, grad_weight, None


def forward(self, x: torch.Tensor) -> torch.Tensor:
    """``networks.RMSNorm.forward``, fast form: y = x / √(mean(x²) + ε) · g in x's dtype."""
    return RMSNormFunction.apply(x, self.weight, self.eps)
