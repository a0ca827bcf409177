r"""Optimisation of R2-Dreamer: LaProp, adaptive gradient clipping and the warm-up (paper §3).

One LaProp optimiser with one learning rate trains every module (encoder, RSSM, heads,
projector, actor and critic) from one summed loss. Gradients are clipped per tensor by AGC
before the step, and the learning rate warms up linearly over the first updates. This file
depends on torch alone. (fast/laprop.py is the same step with multi-tensor ops and its counters
on the device, for the update that never waits on the host.)
"""

from __future__ import annotations

import torch


class LaProp(torch.optim.Optimizer):
    r"""LaProp (Ziyin et al., 2020) as in the official code (paper §3).

    Per tensor, with gradient g, step t and learning rate η_t:

        v_t = β₂ v_{t−1} + (1 − β₂) g²
        n_t = g / (√(v_t / (1 − β₂ᵗ)) + ε)           normalise first …
        m_t = β₁ m_{t−1} + (1 − β₁) η_t n_t           … then momentum, with η inside it
        L_t = β₁ L_{t−1} + (1 − β₁) η_t,  L_0 = 0     (momentum bias correction, lr-weighted)
        θ  ← θ − (η_t / L_t) m_t

    With a constant η this is θ ← θ − η m̄_t / (1 − β₁ᵗ), m̄ the momentum of the normalised
    gradients; unlike Adam the normalisation happens before the momentum. No weight decay.
    State per tensor: ``step`` t (an int), ``lr_sum`` L_t (a float), ``exp_avg`` m_t and
    ``exp_avg_sq`` v_t. η_t is the group's ``lr`` at the step (``warmup_lr`` sets it). (t and L_t
    may also be 0-dim tensors, as fast/laprop.py keeps them, one pair shared by many tensors:
    this step then computes the same numbers, replacing them rather than adding in place.)
    """

    def __init__(self, params, lr: float = 4e-5, betas=(0.9, 0.999), eps: float = 1e-20):
        if lr < 0 or eps < 0 or not all(0.0 <= b < 1.0 for b in betas):
            raise ValueError(f"invalid LaProp settings lr={lr} betas={betas} eps={eps}")
        super().__init__(params, dict(lr=lr, betas=tuple(betas), eps=eps))

    @torch.no_grad()
    def step(self, closure=None):
        """One LaProp step of every tensor with a gradient (the class docstring's equations)."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            (beta1, beta2), lr, eps = group["betas"], group["lr"], group["eps"]
            for param in group["params"]:
                if param.grad is None:
                    continue
                grad, state = param.grad, self.state[param]
                if not state:  # t = 0, L_0 = 0, m_0 = v_0 = 0
                    state.update(step=0, lr_sum=0.0, exp_avg=torch.zeros_like(param),
                                 exp_avg_sq=torch.zeros_like(param))
                t = state["step"] = state["step"] + 1  # a new value: t may be a tensor shared by others
                exp_avg, exp_avg_sq = state["exp_avg"], state["exp_avg_sq"]
                exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)  # v_t
                normed = grad / ((exp_avg_sq / (1 - beta2 ** t)).sqrt() + eps)  # n_t
                exp_avg.mul_(beta1).add_(normed, alpha=(1 - beta1) * lr)  # m_t
                state["lr_sum"] = beta1 * state["lr_sum"] + (1 - beta1) * lr  # L_t
                param.add_(exp_avg, alpha=-lr / state["lr_sum"])  # θ ← θ − (η_t / L_t) m_t
        return loss


def warmup_lr(update: int, lr: float = 4e-5, warmup: int = 1000) -> float:
    r"""η_k = lr · min(1, (k + 1) / warmup), k = completed updates (the official schedule). No decay after."""
    return lr * min(1.0, (update + 1) / warmup)


@torch.no_grad()
def clip_grad_agc_(params, clip: float = 0.3, pmin: float = 1e-3) -> torch.Tensor:
    r"""Adaptive gradient clipping per tensor, in place (Brock et al., 2021; paper §3).

        g ← g / max(1, ‖g‖ / (clip · max(‖θ‖, pmin)))

    with ‖·‖ the Frobenius norm of the whole tensor (a weight matrix or a bias vector).

    Args:
        params: iterable of parameters; those without a gradient are skipped.
    Returns:
        (P,) tensor of the gradient norms before clipping, one per tensor with a gradient (the
        caller can log the clipped fraction and check them for NaN/Inf without another pass).
    """
    params = [p for p in params if p.grad is not None]
    if not params:
        return torch.zeros(0)
    grads = [p.grad for p in params]
    grad_norms = torch.stack(torch._foreach_norm(grads))
    param_norms = torch.stack(torch._foreach_norm(params)).clamp_min(pmin)
    ratio = (grad_norms / (clip * param_norms)).clamp_min(1.0)  # max(1, ‖g‖ / (clip·‖θ‖))
    torch._foreach_div_(grads, list(ratio.unbind()))
    return grad_norms
