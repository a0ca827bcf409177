r"""Optimisation of R2-Dreamer: LaProp, adaptive gradient clipping and the warm-up (paper §3).

One LaProp optimiser with one learning rate trains every module (encoder, RSSM, heads,
projector, actor and critic) from one summed loss. Gradients are clipped per tensor by AGC
before the step. This file depends on torch alone. (``fast.apply(agent)`` gives the agent's
LaProp its multi-tensor step, fast/laprop.py: the same update and state.)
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
    State per tensor: ``step`` t, ``lr_sum`` L_t, ``exp_avg`` m_t, ``exp_avg_sq`` v_t.

    t and L_t live on the device, as 0-dim float64 tensors (exact for the counts, and L_t is the
    float64 of the plain arithmetic): the tensors that were always stepped together hold the same
    pair (a cohort), so one computation serves them all. ``state_dict`` gives them as python
    numbers (``int``, ``float``) and ``load_state_dict`` takes them so, as the checkpoints have
    always held them. ``step(lr=, finite=)`` takes η_t and a NaN guard as device tensors, so the
    update never waits on the host (agent.py).
    """

    def __init__(self, params, lr: float = 4e-5, betas=(0.9, 0.999), eps: float = 1e-20):
        if lr < 0 or eps < 0 or not all(0.0 <= b < 1.0 for b in betas):
            raise ValueError(f"invalid LaProp settings lr={lr} betas={betas} eps={eps}")
        super().__init__(params, dict(lr=lr, betas=tuple(betas), eps=eps))

    @torch.no_grad()
    def step(self, closure=None, *, lr=None, finite=None):
        """One LaProp step of every tensor with a gradient.

        Args:
            lr: η_t of this step, a number or a 0-dim float64 tensor (default: each group's ``lr``).
            finite: None, or a 0-dim bool tensor; where it is False the step leaves the weights
                and the whole state (t, L_t, m, v) as they were, decided on the device
                (``advance_counters``: the gradients are zeroed, β₁ = β₂ = 1, no step).
        """
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            eta, eps = group["lr"] if lr is None else lr, group["eps"]
            for counters, params in self.cohorts(group):
                beta1, beta2, bias, rate, size = advance_counters(*counters, eta, *group["betas"], finite)
                for param in params:
                    grad, state = zero_unless(finite, param.grad), self.state[param]
                    exp_avg, exp_avg_sq = state["exp_avg"], state["exp_avg_sq"]
                    exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - group["betas"][1])  # v_t
                    normed = grad / ((exp_avg_sq / bias).sqrt() + eps)  # n_t
                    exp_avg.mul_(beta1).addcmul_(normed, rate)  # m_t, rate = (1 − β₁) η_t
                    param.addcmul_(exp_avg, size)  # θ ← θ − (η_t / L_t) m_t
        return loss

    def cohorts(self, group: dict) -> list[tuple[tuple, list]]:
        """The group's tensors with a gradient, by the (t, L_t) pair they share: [(pair, tensors)].

        A tensor without state gets zero moments and the fresh pair (t = 0, L_0 = 0) of its
        device; a pair whose tensors part (some have no gradient at this step) is copied for the
        ones that step, so that each pair keeps counting for exactly the tensors holding it.
        """
        stepping = [param for param in group["params"] if param.grad is not None]
        fresh = {}
        for param in stepping:
            state = self.state[param]
            if not state:
                if param.device not in fresh:
                    fresh[param.device] = (torch.zeros((), dtype=torch.float64, device=param.device),
                                           torch.zeros((), dtype=torch.float64, device=param.device))
                state["step"], state["lr_sum"] = fresh[param.device]  # t = 0, L_0 = 0
                state["exp_avg"] = torch.zeros_like(param)  # m_0
                state["exp_avg_sq"] = torch.zeros_like(param)  # v_0
        held = {}
        for param in group["params"]:
            if self.state.get(param):
                held.setdefault(id(self.state[param]["step"]), []).append(param)
        parting = {key for key, params in held.items() if any(p.grad is None for p in params)}
        cohorts, copies = {}, {}
        for param in stepping:
            state = self.state[param]
            key = id(state["step"])
            if key in parting:  # some of the pair's tensors step, the others not: the ones that step copy it
                if key not in copies:
                    copies[key] = (state["step"].clone(), state["lr_sum"].clone())
                state["step"], state["lr_sum"] = copies[key]
            pair = (state["step"], state["lr_sum"])
            cohorts.setdefault(id(pair[0]), (pair, []))[1].append(param)
        return list(cohorts.values())

    def state_dict(self) -> dict:
        """The state with t and L_t as python numbers (one read from the device per tensor); a
        tensor still at t = 0 (its only steps were skipped, ``finite``) has none, as before it
        was first stepped."""
        saved = super().state_dict()
        states = {}
        for index, state in saved["state"].items():
            if "step" in state:
                state = {**state, "step": int(state["step"]), "lr_sum": float(state["lr_sum"])}
                if state["step"] == 0:
                    continue
            states[index] = state
        saved["state"] = states
        return saved

    def load_state_dict(self, state_dict: dict) -> None:
        """Load a state dict (t and L_t numbers or tensors); the tensors with equal t and L_t on
        one device share one pair again."""
        super().load_state_dict(state_dict)
        for group in self.param_groups:
            pairs = {}
            for param in group["params"]:
                state = self.state.get(param)
                if state and "step" in state:
                    key = (param.device, int(state["step"]), float(state["lr_sum"]))
                    if key not in pairs:
                        pairs[key] = tuple(torch.tensor(value, dtype=torch.float64, device=param.device)
                                           for value in key[1:])
                    state["step"], state["lr_sum"] = pairs[key]


@torch.no_grad()
def advance_counters(step: torch.Tensor, lr_sum: torch.Tensor, lr, beta1: float, beta2: float, finite=None):
    r"""A cohort's counters and scalars of one LaProp step (``LaProp``'s equations):

        t ← t + 1,   L_t = β₁ L_{t−1} + (1 − β₁) η_t

    in place on the 0-dim float64 ``step`` and ``lr_sum`` (kept as they were where ``finite`` is
    False), in the float64 operations of the plain scalar arithmetic, term for term.

    Returns:
        (β₁, β₂, 1 − β₂ᵗ, (1 − β₁) η_t, −η_t / L_t): the decays, the bias correction of v_t, the
        rate of n_t in m_t and the step size on m_t, 0-dim float64 tensors (a float32 weight takes
        them as float32, as it takes the python numbers of the plain arithmetic; the decays stay
        numbers when ``finite`` is None). Where ``finite`` is False: β₁ = β₂ = 1 and step size −0,
        which with a zero gradient (``zero_unless``) leave v, m and θ as they were, bit for bit
        (v ← v·1 + 0 and m ← m·1 + 0·rate, both never −0; θ ← θ + (−0)·m: the same number, a
        weight at −0.0 with m < 0 coming back as +0.0).
    """
    if not torch.is_tensor(lr):  # a python η: its tensor, filled on the device (no copy from the host)
        lr = torch.full_like(lr_sum, lr)
    t = step + 1
    new_lr_sum = lr_sum * beta1 + lr * (1 - beta1)  # L_t
    bias, rate, size = 1 - beta2 ** t, lr * (1 - beta1), -lr / new_lr_sum  # (-η) / L_t: a true division
    if finite is None:
        step.copy_(t)
        lr_sum.copy_(new_lr_sum)
        return beta1, beta2, bias, rate, size
    torch.where(finite, t, step, out=step)
    torch.where(finite, new_lr_sum, lr_sum, out=lr_sum)
    one = torch.ones_like(lr_sum)
    return (torch.where(finite, beta1, one), torch.where(finite, beta2, one), bias, rate,
            torch.where(finite, size, -0.0))


def zero_unless(finite, grad: torch.Tensor) -> torch.Tensor:
    """``grad`` where ``finite`` (a 0-dim bool tensor) is True, else zeros, in place on the device
    (a NaN/Inf gradient of a skipped step goes no further); ``finite`` None: ``grad``."""
    if finite is None:
        return grad
    return torch.where(finite, grad, torch.zeros((), dtype=grad.dtype, device=grad.device), out=grad)


@torch.no_grad()
def keep_where_(keep, tensors, new) -> None:
    """``tensors`` ← ``new`` where ``keep`` (a 0-dim bool tensor) is True, else as they were, on
    the device (no host synchronisation)."""
    for tensor, value in zip(tensors, new, strict=True):
        torch.where(keep, value, tensor, out=tensor)


def warmup_lr(update, lr: float = 4e-5, warmup: int = 1000):
    r"""η_k = lr · min(1, (k + 1) / warmup), k = completed updates (the official schedule). No decay after.

    ``update`` an int: a float; a 0-dim integer tensor (the agent's count on the device): a 0-dim
    float64 tensor on its device, the same number (the same float64 operations), no host read.
    """
    if torch.is_tensor(update):
        return ((update + 1).double() / warmup).clamp(max=1.0) * lr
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
