r"""LaProp with its counters on the device and multi-tensor ops: the fast form of ``optim.LaProp``.

The plain form (optim.py) keeps each tensor's t and L_t as python numbers and updates one tensor
at a time. This form computes the same equations, operation for operation, so the results are
the same (bit for bit on a CPU), with two changes that only speed asks for:

* **The counters on the device**, as 0-dim float64 tensors (exact for the counts; L_t the
  float64 of the plain arithmetic). ``step(lr=, finite=)`` then takes η_t and a skip flag as
  device tensors, so the update that never waits on the host (fast/update.py) needs no read:
  where ``finite`` is False the step leaves the weights and the whole state as they were.
  The tensors that always step together share one (t, L_t) pair, a *cohort* (normally all of
  them), so one computation serves them all.
* **Multi-tensor ops** (``torch._foreach_*``): a few launches per cohort instead of a few per
  tensor. A per-cohort scalar that is a device tensor (η_t inside m_t, η_t / L_t) enters as a
  multiply-add with a 0-dim tensor, one tensor at a time on a CPU (where torch's multi-tensor
  ops run one tensor at a time anyway, and this is the plain form's rounding), on a GPU as one
  fused multiply and one fused add over the cohort.

``state_dict`` gives t and L_t as python numbers and ``load_state_dict`` takes them so, as the
plain form and the checkpoints hold them: a checkpoint written by either form loads into the
other. ``fast.apply`` puts ``step``, ``state_dict`` and ``load_state_dict`` on the optimiser
instance and carries its state across in that format.
"""

from __future__ import annotations

import torch


@torch.no_grad()
def advance_counters(step: torch.Tensor, lr_sum: torch.Tensor, lr, beta1: float, beta2: float, finite=None):
    r"""A cohort's counters and scalars of one LaProp step (``optim.LaProp``'s equations):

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


def cohorts(optimizer, group: dict) -> list[tuple[tuple, list]]:
    """The group's tensors with a gradient, by the (t, L_t) pair they share: [(pair, tensors)].

    A tensor without state gets zero moments and the fresh pair (t = 0, L_0 = 0) of its device;
    a pair whose tensors part (some have no gradient at this step) is copied for the ones that
    step, so that each pair keeps counting for exactly the tensors holding it.
    """
    stepping = [param for param in group["params"] if param.grad is not None]
    fresh = {}
    for param in stepping:
        state = optimizer.state[param]
        if not state:
            if param.device not in fresh:
                fresh[param.device] = (torch.zeros((), dtype=torch.float64, device=param.device),
                                       torch.zeros((), dtype=torch.float64, device=param.device))
            state["step"], state["lr_sum"] = fresh[param.device]  # t = 0, L_0 = 0
            state["exp_avg"] = torch.zeros_like(param)  # m_0
            state["exp_avg_sq"] = torch.zeros_like(param)  # v_0
    held = {}
    for param in group["params"]:
        if optimizer.state.get(param):
            held.setdefault(id(optimizer.state[param]["step"]), []).append(param)
    parting = {key for key, params in held.items() if any(p.grad is None for p in params)}
    found, copies = {}, {}
    for param in stepping:
        state = optimizer.state[param]
        key = id(state["step"])
        if key in parting:  # some of the pair's tensors step, the others not: the ones that step copy it
            if key not in copies:
                copies[key] = (state["step"].clone(), state["lr_sum"].clone())
            state["step"], state["lr_sum"] = copies[key]
        pair = (state["step"], state["lr_sum"])
        found.setdefault(id(pair[0]), (pair, []))[1].append(param)
    return list(found.values())


def _add_scaled_(tensors: list, others: list, scalar: torch.Tensor, on_cpu: bool) -> None:
    """tensors += scalar · others (``scalar`` a 0-dim tensor), in place."""
    if on_cpu:
        for tensor, other in zip(tensors, others):
            tensor.addcmul_(other, scalar)
    else:
        torch._foreach_add_(tensors, torch._foreach_mul(others, scalar))


@torch.no_grad()
def step(self, closure=None, *, lr=None, finite=None):
    r"""``LaProp.step``, fast form: one step of every tensor with a gradient.

    Args:
        lr: η_t of this step, a number or a 0-dim float64 tensor (default: each group's ``lr``).
        finite: None, or a 0-dim bool tensor; where it is False the step leaves the weights and
            the whole state (t, L_t, m, v) as they were, decided on the device.
    """
    loss = None
    if closure is not None:
        with torch.enable_grad():
            loss = closure()
    for group in self.param_groups:
        eta, eps = group["lr"] if lr is None else lr, group["eps"]
        for counters, params in cohorts(self, group):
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


# torch.optim.Optimizer runs its step hooks (and the profiler) in a wrapper of the class's step;
# the instance's step comes in the same wrapper, so that hooks registered on it still run.
step = torch.optim.Optimizer.profile_hook_step(step)


def state_dict(self) -> dict:
    """``LaProp.state_dict``, fast form: t and L_t as python numbers (one read from the device per
    tensor), as the plain form holds them; a tensor still at t = 0 (its only steps were skipped)
    has none, as before it was first stepped."""
    saved = torch.optim.Optimizer.state_dict(self)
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
    """``LaProp.load_state_dict``, fast form: a state dict of either form (t and L_t numbers or
    tensors); the tensors with equal t and L_t on one device share one pair of device counters."""
    torch.optim.Optimizer.load_state_dict(self, state_dict)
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
