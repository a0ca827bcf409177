r"""Behaviour learning in imagination: actor, critic and their losses (paper §3).

From every posterior state of the replay batch (N = B·T starts) the actor imagines H = 15
steps in the world model, without gradient. On the imagined trajectory:

    R_k = r_{k+1} + γ c_{k+1} [(1 − λ) v_{k+1} + λ R_{k+1}],  R_H = v_H      λ-return
    w_k = Π_{j=0..k} γ c_j                                                   trajectory weight
    S = max(1, EMA(P95(R)) − EMA(P5(R)))                                     return scale
    L_π = −mean_k w_k [log π(a_k | f_k) · sg((R_k − v_k) / S) + η H(π(·|f_k))]   REINFORCE
    L_V = mean_k w_k [−log p_V(R_k | f_k) − log p_V(v'_k | f_k)]             slow-target reg.
    L_repval: the same critic loss on the replay features, against λ-returns of the real
              rewards bootstrapped with R_0 of the rollout started at each replay state.

γ = 1 − 1/333, λ = 0.95, η = 3e-4; v is the critic, v' the slow critic (an EMA of the critic,
fraction 0.02 per update). The world model gets no gradient from the actor; it does get one
from L_repval (paper §3).

Shapes: N imagination starts, H horizon, F feature, A action size, B × T the replay batch.
"""

from __future__ import annotations

import copy

import torch
import torch.nn as nn

from typing import Protocol

from distributions import BoundedNormal, OneHotCategorical, TwoHot, symexp_bins
from networks import MLP


class ImaginationModel(Protocol):
    r"""What ``ActorCritic.imagine`` needs from a world model (``world_model.WorldModel`` is one).

    ``rssm.img_step(stoch, deter, action)`` → next (stoch (N, S, K), deter (N, D)), the prior step;
    ``rssm.stoch``, ``rssm.classes``, ``rssm.feat_size``: S, K and F = S·K + D;
    ``reward_dist(feat)`` → a distribution over (N, H+1) with ``.mean()``;
    ``cont_prob(feat)`` → (N, H+1) continue probabilities.
    """

    rssm: nn.Module

    def reward_dist(self, feat: torch.Tensor) -> TwoHot: ...

    def cont_prob(self, feat: torch.Tensor) -> torch.Tensor: ...


def lambda_return(reward: torch.Tensor, cont: torch.Tensor, value: torch.Tensor,
                  gamma: float, lam: float) -> torch.Tensor:
    r"""TD(λ) returns along an imagined trajectory (DreamerV3 §3, paper §3).

        R_H = v_H,   R_k = r_{k+1} + γ c_{k+1} ((1 − λ) v_{k+1} + λ R_{k+1}),  k = H−1 … 0

    Index k is imagined state k (k = 0 the start state); r_k and c_k are the reward and the
    continue probability predicted *at* state k, so the first step's reward is r_1.

    Args:
        reward, cont, value: (N, H+1) or (N, H+1, 1).
        gamma: discount γ; lam: λ.
    Returns:
        (N, H) returns R_0 … R_{H−1} (same trailing singleton as the inputs, if any).
    """
    assert reward.shape == cont.shape == value.shape, (reward.shape, cont.shape, value.shape)
    discount = gamma * cont[:, 1:]  # (N, H): γ c_{k+1}
    # The part of each target that does not depend on later returns: r_{k+1} + γ c_{k+1} (1−λ) v_{k+1}.
    base = reward[:, 1:] + discount * (1.0 - lam) * value[:, 1:]
    ret = value[:, -1]
    returns = []
    for k in reversed(range(reward.shape[1] - 1)):
        ret = base[:, k] + discount[:, k] * lam * ret
        returns.append(ret)
    return torch.stack(returns[::-1], 1)


def replay_return(reward: torch.Tensor, is_terminal: torch.Tensor, is_last: torch.Tensor,
                  bootstrap: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    r"""λ-returns over real replay data for the replay value loss (paper §3).

        R_{T−1} = b_{T−1}
        R_t = r_{t+1} + γ (1 − term_{t+1}) [(1 − λ_{t+1}) b_{t+1} + λ_{t+1} R_{t+1}],
        λ_{t+1} = λ (1 − last_{t+1})

    so an episode end at t+1 cuts the recursion and bootstraps from b_{t+1} alone.

    Args:
        reward, is_terminal, is_last: (B, T) real data (reward_t arrives with observation t).
        bootstrap: (B, T) b_t, here R_0 of the imagined rollout started at replay state t.
    Returns:
        (B, T) returns; R_{T−1} = b_{T−1} (its loss is not used).
    """
    discount = gamma * (1.0 - is_terminal[:, 1:].float())  # (B, T−1)
    lam_next = lam * (1.0 - is_last[:, 1:].float())  # (B, T−1)
    ret = bootstrap[:, -1]
    returns = [ret]
    for t in reversed(range(reward.shape[1] - 1)):
        ret = reward[:, t + 1] + discount[:, t] * ((1 - lam_next[:, t]) * bootstrap[:, t + 1] + lam_next[:, t] * ret)
        returns.append(ret)
    return torch.stack(returns[::-1], 1)


class ReturnNormalizer(nn.Module):
    r"""Percentile return scale (DreamerV3 §3, paper §3).

        low ← 0.99 low + 0.01 P5(R),  high ← 0.99 high + 0.01 P95(R)   (start 0, no bias fix)
        S = max(1, high − low)

    Returns below the 1-unit range are not scaled up: small rewards keep their small advantages.
    """

    def __init__(self, decay: float = 0.99, low: float = 0.05, high: float = 0.95):
        super().__init__()
        self.decay, self.quantiles, self._quantiles = decay, (low, high), {}
        self.register_buffer("low", torch.zeros(()))
        self.register_buffer("high", torch.zeros(()))

    @torch.no_grad()
    def update(self, ret: torch.Tensor) -> torch.Tensor:
        """Update the EMAs with a batch of returns (any shape); returns the new scale S."""
        ret = ret.detach().to(self.low.dtype).flatten()  # float32 (float64 in tests)
        key = (ret.device, ret.dtype)  # the percentiles as a tensor, made once per device (no copy per update)
        if key not in self._quantiles:
            self._quantiles[key] = torch.tensor(self.quantiles, device=ret.device, dtype=ret.dtype)
        q = torch.quantile(ret, self._quantiles[key])
        # A non-finite batch (an update the NaN guard will skip) must not poison the EMAs.
        finite = torch.isfinite(q).all()
        self.low.copy_(torch.where(finite, self.low.lerp(q[0], 1 - self.decay), self.low))
        self.high.copy_(torch.where(finite, self.high.lerp(q[1], 1 - self.decay), self.high))
        return self.scale()

    def scale(self) -> torch.Tensor:
        return torch.clamp(self.high - self.low, min=1.0)


class ActorCritic(nn.Module):
    r"""Actor π(a | f), critic v(f), slow critic v'(f), and the return normaliser (paper §3).

    The update calls, in this order (``agent.Agent.update``): ``update_slow_critic`` (before the
    losses), ``imagine`` from the detached posteriors, ``ret_norm.update(traj["ret"])`` for the
    scale S, then ``loss(traj, S, replay_feat, batch)``; the caller sums and backpropagates.

    Args:
        feat_size: F; action_dim: A; discrete: one-hot actions instead of a bounded normal.
        units: U (256); actor_layers, critic_layers: hidden layers of actor and critic (3 each).
        horizon: H (15); gamma: γ (1 − 1/333); lam: λ (0.95); entropy: η (3e-4);
        slow_fraction: EMA fraction of the slow critic (0.02), applied every ``slow_every`` (1)
        updates; unimix: discrete-actor mixture; bins: two-hot bins of the critic (255);
        ret_decay, ret_low, ret_high: the return normaliser's EMA decay (0.99) and percentiles
        (5 %, 95 %); min_std, max_std: the bounded-normal policy's std range (0.1, 1.0).
    """

    def __init__(self, feat_size: int, action_dim: int, discrete: bool = False, units: int = 256,
                 actor_layers: int = 3, critic_layers: int = 3, horizon: int = 15, gamma: float = 1 - 1 / 333,
                 lam: float = 0.95,
                 entropy: float = 3e-4, slow_fraction: float = 0.02, slow_every: int = 1,
                 unimix: float = 0.01, bins: int = 255, ret_decay: float = 0.99, ret_low: float = 0.05,
                 ret_high: float = 0.95, min_std: float = 0.1, max_std: float = 1.0):
        super().__init__()
        self.discrete, self.unimix = discrete, unimix
        self.horizon, self.gamma, self.lam, self.entropy = horizon, gamma, lam, entropy
        self.slow_fraction, self.slow_every = slow_fraction, slow_every
        self.min_std, self.max_std = min_std, max_std
        self.actor = MLP(feat_size, units, actor_layers, action_dim if discrete else 2 * action_dim, outscale=0.01)
        self.critic = MLP(feat_size, units, critic_layers, bins, outscale=0.0)  # starts predicting 0
        self.slow_critic = copy.deepcopy(self.critic).requires_grad_(False)  # not optimised
        self.ret_norm = ReturnNormalizer(ret_decay, ret_low, ret_high)
        self.register_buffer("bins", symexp_bins(bins), persistent=False)

    def policy(self, feat: torch.Tensor):
        """π(· | f): (..., F) → a distribution over (..., A)."""
        return self._policy_dist(self.actor(feat))

    def _policy_dist(self, out: torch.Tensor):
        return OneHotCategorical(out, self.unimix) if self.discrete else BoundedNormal(out, self.min_std, self.max_std)

    def value(self, feat: torch.Tensor, slow: bool = False) -> TwoHot:
        """p_V(· | f) (or the slow critic's): (..., F) → TwoHot over (..., 255)."""
        return TwoHot((self.slow_critic if slow else self.critic)(feat), self.bins)

    @torch.no_grad()
    def update_slow_critic(self, updates: int = 0) -> None:
        r"""θ' ← f θ + (1 − f) θ' with f = 0.02, before the losses of every ``slow_every``-th update
        (every update in the paper's runs; ``updates`` counts the completed ones)."""
        if updates % self.slow_every == 0:
            for slow, online in zip(self.slow_critic.parameters(), self.critic.parameters()):
                slow.lerp_(online, self.slow_fraction)

    @torch.no_grad()
    def imagine(self, world_model: ImaginationModel, stoch: torch.Tensor, deter: torch.Tensor) -> dict:
        r"""Roll out H steps of the prior from N start states, acting with π (paper §3).

        Runs without gradient, with the current world-model and actor weights. At each of the
        H + 1 states it predicts r_k, c_k (soft continue probability), v_k and v'_k; it returns
        the λ-returns R_k and the weights w_k for k = 0 … H−1.

        Args:
            stoch, deter: (N, S, K), (N, D) start states (posteriors of the replay batch).
        Returns:
            dict feat (N, H+1, F) (in the autocast dtype under autocast), action (N, H, A),
            value, slow_value (N, H+1),
            ret, weight (N, H).
        """
        rssm = world_model.rssm
        num, flat = deter.shape[0], rssm.stoch * rssm.classes
        # f_k = [flatten(z_k), h_k] is written straight into one (N, H+1, F) buffer. Under autocast
        # it holds the autocast dtype: every reader starts with a linear layer, which would cast
        # its input to that dtype anyway, so the values are the same and the ~6 casts of the
        # whole buffer (one per head) are saved. The recurrent state itself stays float32.
        device_type = deter.device.type
        dtype = torch.get_autocast_dtype(device_type) if torch.is_autocast_enabled(device_type) else deter.dtype
        feat = torch.empty(num, self.horizon + 1, rssm.feat_size, dtype=dtype, device=deter.device)
        actions = []
        for k in range(self.horizon + 1):
            feat[:, k, :flat], feat[:, k, flat:] = stoch.flatten(-2), deter
            if k == self.horizon:
                break
            action = self.policy(feat[:, k]).sample().to(deter.dtype)
            stoch, deter = rssm.img_step(stoch, deter, action)
            actions.append(action)
        reward = world_model.reward_dist(feat).mean()  # (N, H+1)
        cont = world_model.cont_prob(feat)  # (N, H+1), soft: never thresholded
        value = self.value(feat).mean()
        ret = lambda_return(reward, cont, value, self.gamma, self.lam)  # (N, H)
        weight = torch.cumprod(self.gamma * cont, 1)[:, :-1]  # w_k = Π_{j≤k} γ c_j, (N, H)
        return {"feat": feat, "action": torch.stack(actions, 1), "value": value,
                "slow_value": self.value(feat, slow=True).mean(), "ret": ret, "weight": weight}

    def loss(self, traj: dict, scale: torch.Tensor, replay_feat: torch.Tensor, batch: dict):
        r"""Actor, critic and replay-value losses (paper §3).

        Args:
            traj: the output of ``imagine`` (all detached; imagination has no gradient).
            scale: S, the return scale from ``ReturnNormalizer.update``.
            replay_feat: (B, T, F) posterior features of the replay batch, *not* detached.
            batch: replay batch with reward, is_terminal, is_last (B, T).
        Returns:
            losses dict (policy, value, repval) and metrics dict.
        """
        horizon = self.horizon
        # The heads read all H + 1 states and their outputs are cut to states 0 … H−1: slicing
        # the (N, H+1, F) features instead would copy them for every head.
        feat = traj["feat"]  # (N, H+1, F)
        weight, ret = traj["weight"], traj["ret"]  # (N, H)
        # Actor: REINFORCE on the stored (detached) actions; sg on the advantage.
        policy = self._policy_dist(self.actor(feat)[:, :horizon])
        advantage = (ret - traj["value"][:, :horizon]) / scale  # (N, H)
        log_prob = policy.log_prob(traj["action"])  # (N, H)
        entropy = policy.entropy()  # (N, H)
        policy_loss = -(weight * (log_prob * advantage.detach() + self.entropy * entropy)).mean()
        # Critic on imagination: λ-return target plus the slow-critic regulariser.
        value_dist = TwoHot(self.critic(feat)[:, :horizon], self.bins)
        value_nll = -value_dist.log_prob(ret) - value_dist.log_prob(traj["slow_value"][:, :horizon])
        value_loss = (weight * value_nll).mean()
        # Replay value loss: bootstrap b_t = R_0 of the rollout that started at replay state t.
        batch_size, length = replay_feat.shape[:2]
        bootstrap = ret[:, 0].reshape(batch_size, length)  # (B, T)
        replay_ret = replay_return(batch["reward"].float(), batch["is_terminal"], batch["is_last"],
                                   bootstrap, self.gamma, self.lam)  # (B, T)
        with torch.no_grad():
            replay_slow = self.value(replay_feat, slow=True).mean()  # (B, T)
        replay_dist = self.value(replay_feat)  # gradient reaches the critic and the world model
        replay_nll = -replay_dist.log_prob(replay_ret) - replay_dist.log_prob(replay_slow)  # (B, T)
        replay_weight = 1.0 - batch["is_last"].float()
        repval_loss = (replay_weight * replay_nll)[:, :-1].mean()
        losses = {"policy": policy_loss, "value": value_loss, "repval": repval_loss}
        with torch.no_grad():
            metrics = {"ret": ret.mean(), "advantage": advantage.mean(), "policy_entropy": entropy.mean(),
                       "value": traj["value"].mean(), "ret_scale": scale, "weight": weight.mean()}
        return losses, metrics
