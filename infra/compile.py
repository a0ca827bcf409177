r"""torch.compile for the agent's per-step pieces (on by default on CUDA: ``--compile``).

The pieces that run many small elementwise kernels are compiled, and inductor fuses them: the
block-GRU step, the posterior and prior heads, the encoder, the reward/continue/actor/critic
MLPs. The RSSM loop itself stays in Python, so compilation takes a minute rather than many.
The mathematics is unchanged (tests/test_compile.py checks losses against eager).

Two settings make it work:

* ``dynamic=False``: each piece meets a few input shapes (acting on the envs, the replay batch,
  the B·T imagination starts). With automatic dynamic shapes, dynamo's second shape turns the
  sizes into symbols, and inductor then fails on the encoder's convolutions while ordering
  their strides ("cannot determine truth value of Relational"). Static shapes compile one
  graph per shape instead, a handful per piece.
* a raised recompile limit: the MLP heads share one ``forward`` whose guards differ per
  instance and per shape (with and without grad), more variants than dynamo's default of 8
  per function, past which it silently runs eagerly.
"""

from __future__ import annotations


def compile_agent(agent) -> None:
    """Compile ``agent``'s per-step pieces in place (see the module docstring)."""
    import torch._dynamo
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
    world_model, behavior = agent.world_model, agent.behavior
    rssm = world_model.rssm
    for name in ("core", "posterior_logits", "prior_logits"):
        setattr(rssm, name, torch.compile(getattr(rssm, name), dynamic=False))
    for module in (world_model.encoder, world_model.reward, world_model.cont,
                   behavior.actor, behavior.critic, behavior.slow_critic):
        module.compile(dynamic=False)
