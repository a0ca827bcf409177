r"""The update that never waits on the host: the fast form of ``agent.Agent.update``.

The plain update (agent.py) reads two numbers on the host at every update: the count of
completed updates k (for the slow critic's schedule and the warm-up η_k) and the skip flag
(is the loss and every gradient finite?). On a CPU those reads cost nothing. On a GPU each
one waits for every kernel queued before it, so the host cannot queue the next update's work
while the GPU runs this one. This form takes the same steps in the same order and decides
both on the device:

    η_k = lr · min(1, (k + 1) / warmup)     from the device count k (float64, as the plain form)
    θ' ← 0.02 θ + 0.98 θ'                   where k % slow_every = 0, selected on the device
    finite = isfinite(L) ∧ isfinite(‖g‖) for every tensor
    LaProp step (fast/laprop.py)            kept as it was where not finite, on the device
    k ← k + finite,  skipped ← skipped + ¬finite
    latents = finite ? posteriors : the sample's stored ones

so the same losses, metrics, weights, optimiser state, slow critic, return-scale EMAs,
DreamerPro state, counters and skips come out (tests/test_update_sync.py holds the two forms
equal, bit for bit, over updates with a NaN reward and an Inf gradient), and an unlogged update
copies nothing to the host. It needs LaProp's fast form (the counters on the device) on the
agent's optimiser, and says so if it is missing (a deep copy or pickle of an agent keeps the
forms of its modules, but torch pickles an optimiser as its state and groups alone).
"""

from __future__ import annotations

import functools

import torch

from agent import Agent, UpdateResult
from behavior import ActorCritic
from fast import laprop
from optim import clip_grad_agc_


def warmup_lr(updates: torch.Tensor, lr: float, warmup: int) -> torch.Tensor:
    r"""``optim.warmup_lr`` of a 0-dim integer tensor k: η_k as a 0-dim float64 tensor on its
    device, the same number (the same float64 operations), no host read."""
    return ((updates + 1).double() / warmup).clamp(max=1.0) * lr


@torch.no_grad()
def update_slow_critic(behavior: ActorCritic, updates: torch.Tensor) -> None:
    r"""``ActorCritic.update_slow_critic`` of a 0-dim count k on the device: θ' ← 0.02 θ + 0.98 θ'
    where k % slow_every = 0 (every update in the paper's runs: then nothing is selected)."""
    if behavior.slow_every == 1:
        behavior.update_slow_critic(0)
        return
    due = updates % behavior.slow_every == 0
    for slow, online in zip(behavior.slow_critic.parameters(), behavior.critic.parameters()):
        torch.where(due, slow.lerp(online, behavior.slow_fraction), slow, out=slow)


def update(self: Agent, sample: dict) -> UpdateResult:
    r"""``Agent.update``, fast form: the same update with the skip decided on the device."""
    batch, stoch0, deter0 = self.split_sample(sample)
    update_slow_critic(self.behavior, self.updates)  # 1. before the losses (official order)
    total, metrics, post = self.losses(batch, stoch0, deter0)  # 2.–5.
    self.optimizer.zero_grad(set_to_none=True)
    total.backward()
    grad_norms = clip_grad_agc_(self.trained, self.agc, self.agc_pmin)  # 6.
    finite = torch.isfinite(total) & torch.isfinite(grad_norms).all()
    lr = warmup_lr(self.updates, self.lr, self.warmup)
    step = vars(self.optimizer).get("step")
    if not (isinstance(step, functools.partial) and step.func is laprop.step):
        raise RuntimeError("the fast Agent.update needs LaProp's fast step on the agent's optimiser, which a copy "
                           "or pickle of the agent loses (torch keeps an optimiser's state only): call "
                           "fast.apply(agent) on it")
    step(lr=lr, finite=finite)  # weights and LaProp state kept where not finite
    self.updates += finite
    self.skipped += ~finite
    self.optimizer.zero_grad(set_to_none=True)
    metrics.update({"opt/grad_norm": grad_norms.square().sum().sqrt(), "opt/lr": lr, "opt/finite": finite.float()})
    stoch = torch.where(finite, post["stoch"].detach(), sample["stoch"][:, 1:])  # 7.
    deter = torch.where(finite, post["deter"].detach(), sample["deter"][:, 1:])
    return UpdateResult(finite, metrics, stoch, deter)
