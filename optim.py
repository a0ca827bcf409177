r"""Optimisation of R2-Dreamer: LaProp, adaptive gradient clipping and the warm-up (SPEC §7).

One LaProp optimiser with one learning rate trains every module (encoder, RSSM, heads,
projector, actor and critic) from one summed loss. Gradients are clipped per tensor by AGC
before the step. This file depends on torch alone.
"""

from __future__ import annotations

import torch


class LaProp(torch.optim.Optimizer):
    r"""LaProp (Ziyin et al., 2020) as in the official code (SPEC §7.1).

    Per tensor, with gradient g, step t and learning rate η_t:

        v_t = β₂ v_{t−1} + (1 − β₂) g²
        n_t = g / (√(v_t / (1 − β₂ᵗ)) + ε)           normalise first …
        m_t = β₁ m_{t−1} + (1 − β₁) η_t n_t           … then momentum, with η inside it
        L_t = β₁ L_{t−1} + (1 − β₁) η_t,  L_0 = 0     (momentum bias correction, lr-weighted)
        θ  ← θ − (η_t / L_t) m_t

    With a constant η this is θ ← θ − η m̄_t / (1 − β₁ᵗ), m̄ the momentum of the normalised
    gradients; unlike Adam the normalisation happens before the momentum. No weight decay.
    """

    def __init__(self, params, lr: float = 4e-5, betas=(0.9, 0.999), eps: float = 1e-20):
        if lr < 0 or eps < 0 or not all(0.0 <= b < 1.0 for b in betas):
            raise ValueError(f"invalid LaProp settings lr={lr} betas={betas} eps={eps}")
        super().__init__(params, dict(lr=lr, betas=tuple(betas), eps=eps))

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            lr, eps = group["lr"], group["eps"]
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            # Tensors that share a step count share the bias corrections and L_t, so each such
            # set is updated with a few fused multi-tensor ops (normally there is one set).
            cohorts: dict[int, list] = {}
            for p in params:
                state = self.state[p]
                if not state:
                    state["step"] = 0
                    state["lr_sum"] = 0.0  # L_t
                    state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["step"] += 1
                state["lr_sum"] = beta1 * state["lr_sum"] + (1 - beta1) * lr
                cohorts.setdefault((state["step"], state["lr_sum"]), []).append(p)
            for (step, lr_sum), members in cohorts.items():
                grads = [p.grad for p in members]
                exp_avgs = [self.state[p]["exp_avg"] for p in members]
                exp_avg_sqs = [self.state[p]["exp_avg_sq"] for p in members]
                torch._foreach_mul_(exp_avg_sqs, beta2)
                torch._foreach_addcmul_(exp_avg_sqs, grads, grads, value=1 - beta2)  # v_t
                denom = torch._foreach_div(exp_avg_sqs, 1 - beta2 ** step)
                torch._foreach_sqrt_(denom)
                torch._foreach_add_(denom, eps)
                normed = torch._foreach_div(grads, denom)  # n_t
                torch._foreach_mul_(exp_avgs, beta1)
                torch._foreach_add_(exp_avgs, normed, alpha=(1 - beta1) * lr)  # m_t
                torch._foreach_add_(members, exp_avgs, alpha=-lr / lr_sum)  # θ ← θ − (η_t/L_t) m_t
        return loss


def warmup_lr(update: int, lr: float = 4e-5, warmup: int = 1000) -> float:
    r"""η_k = lr · min(1, (k + 1) / warmup), k = completed updates (SPEC §7.2). No decay after."""
    return lr * min(1.0, (update + 1) / warmup)


@torch.no_grad()
def clip_grad_agc_(params, clip: float = 0.3, pmin: float = 1e-3) -> torch.Tensor:
    r"""Adaptive gradient clipping per tensor, in place (Brock et al., 2021; SPEC §7.3).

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
