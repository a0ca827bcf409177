r"""LaProp's step with multi-tensor (``torch._foreach_*``) ops: the fast form of ``optim.LaProp.step``.

The plain form (optim.py) updates one tensor at a time, a few small ops per tensor and step.
This form groups the tensors that share a step count, and with it the bias corrections and
L_t (normally all of them), and updates each group with a few fused multi-tensor ops. The
arithmetic is the same operation for operation, so the results are the same (bit for bit on
a CPU), and so is the state (``step``, ``lr_sum``, ``exp_avg``, ``exp_avg_sq`` per tensor): a
checkpoint written by either form loads into the other.
"""

from __future__ import annotations

import torch


@torch.no_grad()
def foreach_step(self, closure=None):
    r"""One LaProp step for every parameter with a gradient (the equations in ``optim.LaProp``)."""
    loss = None
    if closure is not None:
        with torch.enable_grad():
            loss = closure()
    for group in self.param_groups:
        beta1, beta2 = group["betas"]
        lr, eps = group["lr"], group["eps"]
        cohorts: dict[tuple, list] = {}  # (t, L_t) → the tensors at that step
        for param in group["params"]:
            if param.grad is None:
                continue
            state = self.state[param]
            if not state:
                state["step"] = 0
                state["lr_sum"] = 0.0
                state["exp_avg"] = torch.zeros_like(param)
                state["exp_avg_sq"] = torch.zeros_like(param)
            state["step"] += 1
            state["lr_sum"] = beta1 * state["lr_sum"] + (1 - beta1) * lr  # L_t
            cohorts.setdefault((state["step"], state["lr_sum"]), []).append(param)
        for (step, lr_sum), params in cohorts.items():
            grads = [p.grad for p in params]
            exp_avgs = [self.state[p]["exp_avg"] for p in params]
            exp_avg_sqs = [self.state[p]["exp_avg_sq"] for p in params]
            torch._foreach_mul_(exp_avg_sqs, beta2)
            torch._foreach_addcmul_(exp_avg_sqs, grads, grads, value=1 - beta2)  # v_t
            denom = torch._foreach_div(exp_avg_sqs, 1 - beta2 ** step)
            torch._foreach_sqrt_(denom)
            torch._foreach_add_(denom, eps)
            normed = torch._foreach_div(grads, denom)  # n_t
            torch._foreach_mul_(exp_avgs, beta1)
            torch._foreach_add_(exp_avgs, normed, alpha=(1 - beta1) * lr)  # m_t
            torch._foreach_add_(params, exp_avgs, alpha=-lr / lr_sum)  # θ ← θ − (η_t / L_t) m_t
    return loss


def with_optimizer_hooks(step):
    r"""``step`` inside torch.optim.Optimizer's hook and profiler wrapper, marked ``hooked``.

    Optimizer wraps a class's ``step`` so when the class's first instance is made, unless it is
    marked already. An optimiser that ``fast.apply`` moves to its fast class was made as a
    LaProp, so the fast class's ``step`` must come wrapped, or its step hooks would stop running.
    """
    if getattr(step, "hooked", False):
        return step
    wrapped = torch.optim.Optimizer.profile_hook_step(step)
    wrapped.hooked = True
    return wrapped


step = with_optimizer_hooks(foreach_step)
