r"""LaProp's step with multi-tensor (``torch._foreach_*``) ops: the fast form of ``optim.LaProp.step``.

The plain form (optim.py) updates one tensor at a time, a few small ops per tensor and step.
This form updates each cohort (the tensors sharing one (t, L_t) pair, normally all of them)
with a few multi-tensor ops, from the same 0-dim scalars (``optim.advance_counters``). The
arithmetic is the same operation for operation, so the results are the same (bit for bit on
a CPU), and so is the state (``step``, ``lr_sum``, ``exp_avg``, ``exp_avg_sq`` per tensor): a
checkpoint written by either form loads into the other.

A per-cohort scalar that is a device tensor (η_t inside m_t, η_t / L_t) enters as a
multiply-add with a 0-dim tensor, one tensor at a time, on a CPU, where torch's multi-tensor
ops run one tensor at a time anyway (the rounding of the plain form's multiply-add); on a GPU
as one fused multiply and one fused add over the cohort.
"""

from __future__ import annotations

import torch

from optim import advance_counters, zero_unless


def _add_scaled_(tensors: list, others: list, scalar: torch.Tensor, on_cpu: bool) -> None:
    """tensors += scalar · others (``scalar`` a 0-dim tensor), in place."""
    if on_cpu:
        for tensor, other in zip(tensors, others):
            tensor.addcmul_(other, scalar)
    else:
        torch._foreach_add_(tensors, torch._foreach_mul(others, scalar))


@torch.no_grad()
def foreach_step(self, closure=None, *, lr=None, finite=None):
    r"""One LaProp step for every parameter with a gradient (the equations in ``optim.LaProp``)."""
    loss = None
    if closure is not None:
        with torch.enable_grad():
            loss = closure()
    for group in self.param_groups:
        eta, eps = group["lr"] if lr is None else lr, group["eps"]
        for counters, params in self.cohorts(group):
            beta1, beta2, bias, rate, size = advance_counters(*counters, eta, *group["betas"], finite)
            on_cpu = params[0].device.type == "cpu"
            grads = [zero_unless(finite, p.grad) for p in params]
            exp_avgs = [self.state[p]["exp_avg"] for p in params]
            exp_avg_sqs = [self.state[p]["exp_avg_sq"] for p in params]
            torch._foreach_mul_(exp_avg_sqs, beta2)
            torch._foreach_addcmul_(exp_avg_sqs, grads, grads, value=1 - group["betas"][1])  # v_t
            denom = torch._foreach_div(exp_avg_sqs, bias)
            torch._foreach_sqrt_(denom)
            torch._foreach_add_(denom, eps)
            normed = torch._foreach_div(grads, denom)  # n_t
            torch._foreach_mul_(exp_avgs, beta1)
            _add_scaled_(exp_avgs, normed, rate, on_cpu)  # m_t
            _add_scaled_(params, exp_avgs, size, on_cpu)  # θ ← θ − (η_t / L_t) m_t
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
