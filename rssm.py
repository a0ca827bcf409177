r"""Recurrent state-space model with a block-GRU core (paper §2).

    h_t = f_θ(h_{t−1}, z_{t−1}, a_{t−1})      deterministic block-GRU core
    z_t ~ q_ψ(z_t | h_t, e_t)                 posterior, used on real data
    ẑ_t ~ p_φ(ẑ_t | h_t)                      prior, used in imagination
    f_t = [flatten(z_t), h_t]                 the feature every head reads

z is S = 32 one-hot variables with K classes (16 at the default size), sampled with 1 % unimix
and the hard Gumbel straight-through estimator. The initial state is all zeros (there is no
learned initial state, as in the official code), and is_first resets h, z and the previous
action to zero.

Shapes: B batch, T time, N = B·T, S latent variables, K classes, D deter size, A action size,
E embedding, F = S·K + D feature.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from distributions import OneHotCategorical
from networks import MLP, BlockLinear, RMSNorm, hidden_layer


class RSSM(nn.Module):
    r"""The world model's latent dynamics.

    Args:
        embed_size: E, width of the encoder output.
        action_dim: A.
        deter: D (2048 at 12M).
        hidden: H, width of the input and head layers (256 at 12M).
        stoch: S latent variables (32).
        classes: K classes per variable (16 at 12M).
        blocks: G blocks of the block-GRU (8).
        unimix: uniform mixture of the latent categoricals (0.01).
    """

    def __init__(self, embed_size: int, action_dim: int, deter: int = 2048, hidden: int = 256,
                 stoch: int = 32, classes: int = 16, blocks: int = 8, unimix: float = 0.01):
        super().__init__()
        self.deter, self.stoch, self.classes, self.blocks = deter, stoch, classes, blocks
        self.unimix = unimix
        self.feat_size = stoch * classes + deter
        # Core input layers: x0 from h, x1 from flat z, x2 from the action.
        self.in_deter = hidden_layer(deter, hidden)
        self.in_stoch = hidden_layer(stoch * classes, hidden)
        self.in_action = hidden_layer(action_dim, hidden)
        # Block-GRU: block g reads [chunk_g(h), u] with u = [x0, x1, x2], through one
        # (G, D/G + 3H, D/G) weight, initialised with fan_in = G·(D/G + 3H) (the official layer).
        self.gru_in = BlockLinear(deter + blocks * 3 * hidden, deter, blocks)
        self.gru_norm = RMSNorm(deter)
        self.gru_out = BlockLinear(deter, 3 * deter, blocks)
        # Posterior q(z | h, e) with 1 hidden layer and prior p(z | h) with 2.
        self.posterior_net = MLP(deter + embed_size, hidden, 1, stoch * classes)
        self.prior_net = MLP(deter, hidden, 2, stoch * classes)

    # ----------------------------------------------------------------------------- state
    def initial(self, batch: int, device=None, dtype=torch.float32):
        r"""Zero state: stoch (batch, S, K), deter (batch, D)."""
        stoch = torch.zeros(batch, self.stoch, self.classes, device=device, dtype=dtype)
        deter = torch.zeros(batch, self.deter, device=device, dtype=dtype)
        return stoch, deter

    def feature(self, stoch: torch.Tensor, deter: torch.Tensor) -> torch.Tensor:
        r"""f = [flatten(z), h]: (..., S, K), (..., D) → (..., F), stoch first."""
        return torch.cat([stoch.flatten(-2), deter.to(stoch.dtype)], -1)

    def dist(self, logits: torch.Tensor) -> OneHotCategorical:
        """The unimix categorical over (..., S, K) logits."""
        return OneHotCategorical(logits, self.unimix)

    # ------------------------------------------------------------------------------ core
    def core(self, stoch: torch.Tensor, deter: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        r"""One block-GRU step h_t = f_θ(h_{t−1}, z_{t−1}, a_{t−1}) (paper §2).

            ã = a / sg(max(1, |a|))                              (soft clip to [−1, 1])
            u = [x0(h), x1(z), x2(ã)],  block g input [chunk_g(h), u]
            y = SiLU(RMSNorm(BlockLinear([chunk_g(h), u] for every block g)))
            reset, cand, update = BlockLinear(y) split per block
            r = σ(reset),  c̃ = tanh(r ⊙ cand),  μ = σ(update − 1)
            h_t = μ ⊙ c̃ + (1 − μ) ⊙ h_{t−1}

        Shapes: stoch (N, S, K), deter (N, D), action (N, A) → (N, D).
        """
        # sg on the denominator: the gradient sees a plain division by a constant.
        action = action / torch.clamp(action.abs(), min=1.0).detach()
        num, groups = deter.shape[0], self.blocks
        inputs = torch.cat([self.in_deter(deter), self.in_stoch(stoch.flatten(-2)),
                            self.in_action(action)], -1)  # u, (N, 3H)
        blocks_in = torch.cat([deter.reshape(num, groups, -1).to(inputs.dtype),
                               inputs.unsqueeze(1).expand(num, groups, inputs.shape[-1])], -1)  # (N, G, D/G + 3H)
        y = F.silu(self.gru_norm(self.gru_in(blocks_in.reshape(num, -1))))  # (N, D)
        gates = self.gru_out(y).reshape(num, groups, 3, -1)  # block g → (reset, cand, update)
        reset, cand, update = (gates[:, :, i].reshape(num, -1) for i in range(3))  # (N, D) each
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update - 1.0)  # −1: favour keeping the old state at init
        return update * cand + (1.0 - update) * deter

    def posterior_logits(self, deter: torch.Tensor, embed: torch.Tensor) -> torch.Tensor:
        """q logits from [h_t, e_t]: (..., D), (..., E) → (..., S, K)."""
        logits = self.posterior_net(torch.cat([deter, embed.to(deter.dtype)], -1))
        return logits.reshape(*logits.shape[:-1], self.stoch, self.classes)

    def prior_logits(self, deter: torch.Tensor) -> torch.Tensor:
        """p logits from h_t: (..., D) → (..., S, K)."""
        logits = self.prior_net(deter)
        return logits.reshape(*logits.shape[:-1], self.stoch, self.classes)

    # ----------------------------------------------------------------------- observe/imagine
    def obs_step(self, stoch, deter, prev_action, embed, is_first):
        r"""Filtering step on real data (paper §2).

        1. where is_first: h_{t−1}, z_{t−1}, a_{t−1} ← 0;  2. h_t = core(·);
        3. z_t ~ q(z_t | h_t, e_t).

        Shapes: stoch (N, S, K), deter (N, D), prev_action (N, A), embed (N, E), is_first (N,)
        → stoch (N, S, K), deter (N, D), logits (N, S, K).
        """
        keep = (~is_first.bool()).to(deter.dtype).unsqueeze(-1)  # (N, 1): 0 at episode starts
        stoch = stoch * keep.unsqueeze(-1)
        deter = deter * keep
        prev_action = prev_action * keep
        deter = self.core(stoch, deter, prev_action)
        logits = self.posterior_logits(deter, embed)
        stoch = self.dist(logits).sample().to(deter.dtype)
        return stoch, deter, logits

    def img_step(self, stoch, deter, action):
        r"""Imagination step: h_t = core(h_{t−1}, z_{t−1}, a_{t−1}), ẑ_t ~ p(ẑ_t | h_t).

        Shapes: stoch (N, S, K), deter (N, D), action (N, A) → stoch (N, S, K), deter (N, D).
        """
        deter = self.core(stoch, deter, action)
        stoch = self.dist(self.prior_logits(deter)).sample().to(deter.dtype)
        return stoch, deter

    def observe(self, stoch, deter, prev_action, embed, is_first):
        r"""Run the posterior over a sequence from a start state (paper §3).

            for t = 1 … T:  (z_t, h_t) = obs_step(z_{t−1}, h_{t−1}, a_{t−1}, e_t, is_first_t)

        The arguments come in ``obs_step``'s order, each with a time axis after the batch one
        (the start state has none). The prior logits are computed afterwards, in one batch, from
        every posterior h_t: they are needed only for the KL. (``fast.apply`` wraps this loop
        so that each layer applied at every step forms its weight gradient in one matmul:
        fast/weight_tape.py.)

        Args:
            stoch, deter: (B, S, K), (B, D) the state before step 0 (the replay context latent).
            prev_action: (B, T, A) the action taken *before* observation t (a_{t−1}).
            embed: (B, T, E) encoder outputs.
            is_first: (B, T) episode starts.
        Returns:
            dict of stoch (B, T, S, K), deter (B, T, D), post_logits and prior_logits (B, T, S, K).
        """
        batch, time = embed.shape[:2]
        assert stoch.shape == (batch, self.stoch, self.classes) and deter.shape == (batch, self.deter), \
            f"start state {tuple(stoch.shape)}, {tuple(deter.shape)} does not fit a batch of {batch}"
        assert prev_action.shape[:2] == (batch, time) and is_first.shape == (batch, time), \
            f"prev_action {tuple(prev_action.shape)} and is_first {tuple(is_first.shape)} must be (B, T, …) = ({batch}, {time}, …)"
        stochs, deters, logits = [], [], []
        for t in range(embed.shape[1]):
            stoch, deter, logit = self.obs_step(stoch, deter, prev_action[:, t], embed[:, t], is_first[:, t])
            stochs.append(stoch)
            deters.append(deter)
            logits.append(logit)
        deter = torch.stack(deters, 1)  # (B, T, D)
        return {
            "stoch": torch.stack(stochs, 1),  # (B, T, S, K)
            "deter": deter,
            "post_logits": torch.stack(logits, 1),  # (B, T, S, K)
            "prior_logits": self.prior_logits(deter),  # (B, T, S, K)
        }


def kl_loss(post_logits: torch.Tensor, prior_logits: torch.Tensor, free_nats: float = 1.0):
    r"""KL balancing with free bits (paper §3; DreamerV3).

        KL(q ‖ p) = Σ_s Σ_k q_sk (log q_sk − log p_sk),  from the softmax of the *raw* logits
        L_dyn = max(free, KL(sg(q) ‖ p))   trains the prior towards the posterior
        L_rep = max(free, KL(q ‖ sg(p)))   trains the posterior towards the prior

    Below ``free_nats`` the clip passes no gradient. The official code computes the KL without
    unimix (DreamerV3-JAX applies unimix inside the KL); this follows the official code.

    Args:
        post_logits, prior_logits: (..., S, K).
    Returns:
        dyn, rep: (...) per-step losses (the caller takes the mean).
    """

    def kl(q_logits, p_logits):
        q_log = q_logits.float().log_softmax(-1)
        p_log = p_logits.float().log_softmax(-1)
        return (q_log.exp() * (q_log - p_log)).sum((-2, -1))

    # sg(q): the dynamics loss moves only the prior; sg(p): the representation loss only q.
    dyn = kl(post_logits.detach(), prior_logits)
    rep = kl(post_logits, prior_logits.detach())
    return torch.clamp(dyn, min=free_nats), torch.clamp(rep, min=free_nats)
