r"""The R2-Dreamer world model and its loss (paper §3).

    e_t = f_o(o_t)                       encoder (CNN for images, symlog-MLP for states)
    h_t, z_t, ẑ_t                        RSSM posterior and prior (rssm.py)
    r̂_t ~ p_r(r_t | f_t)                 two-hot reward head over 255 symexp bins
    ĉ_t ~ p_c(c_t | f_t)                 Bernoulli continue head, c_t = 1 − is_terminal_t
    P f_t                                bias-free projector P to the embedding space

    L_wm = 1.0·L_dyn + 0.1·L_rep + 0.05·L_R2 + 1.0·L_rew + 1.0·L_con      (scales in agent.py)

There is no image decoder: L_R2 (r2_loss.py) between P f_t and sg(e_t) takes the place of
DreamerV3's reconstruction term. Every term is a plain mean over all B·T steps, without
masking at episode starts (paper §3).

The baselines of paper §4 (baselines/) replace L_R2 and P with their own term: an object of the
``RepresentationTerm`` protocol below, passed in as ``representation``. Without one, this file's
L_R2 is the term.

Shapes: B batch, T time, N = B·T, E embedding, F feature, S × K latents, A actions.
"""

from __future__ import annotations

from typing import Callable, Protocol

import torch
import torch.nn as nn
import torch.nn.functional as F

from distributions import TwoHot, symexp_bins
from networks import ConvEncoder, MLP, MLPEncoder, Projector
from r2_loss import effective_rank, redundancy_reduction_loss
from rssm import RSSM, kl_loss


class RepresentationTerm(Protocol):
    r"""A representation term in place of L_R2 (a baseline of paper §4): what the world model and
    the agent need of it. It is built by the world model once the encoder and the RSSM exist,
    ``representation(obs_space, encoder, rssm, units, depth)``.

    name: its ``rep_loss`` name; its metrics are logged under it.
    scales: {loss name: scale} of the losses it returns; they replace "r2" in ``Agent.scales``.
    """

    name: str
    scales: dict

    def parameter_groups(self) -> dict:
        """{name: nn.Module}: its modules, held by the world model under these names (the
        checkpoint keys ``world_model.<name>.…``) and counted by ``Agent.parameter_counts``."""

    def __call__(self, batch: dict, post: dict, feat: torch.Tensor, embed: torch.Tensor,
                 context: tuple) -> tuple:
        """(losses, metrics) of the batch: losses named as ``scales``, scalar tensors. Called once
        per update; a term that keeps state between updates steps it here."""


class Encoder(nn.Module):
    r"""e_t = f_o(o_t): the CNN embedding of ``image``, the MLP embedding of ``state``, or both
    concatenated (paper §2). Shapes: dict of (B, T, ...) → (B, T, E)."""

    def __init__(self, obs_space: dict, depth: int, units: int):
        super().__init__()
        self.cnn = self.mlp = None
        self.out_features = 0
        if "image" in obs_space:
            shape = obs_space["image"][0]
            assert shape[0] == shape[1] and shape[0] % 16 == 0, f"square image with a side divisible by 16 expected, got {shape}"
            self.cnn = ConvEncoder(depth, image_size=shape[0])
            self.out_features += self.cnn.out_features
        if "state" in obs_space:
            self.mlp = MLPEncoder(obs_space["state"][0][0], units)
            self.out_features += self.mlp.out_features
        assert self.out_features > 0, "the observation has neither 'image' nor 'state'"

    def forward(self, obs: dict) -> torch.Tensor:
        parts = []
        if self.cnn is not None:
            parts.append(self.cnn(obs["image"]))
        if self.mlp is not None:
            parts.append(self.mlp(obs["state"].float()))
        return torch.cat(parts, -1) if len(parts) > 1 else parts[0]


class WorldModel(nn.Module):
    r"""Encoder, RSSM, reward and continue heads and the R2 projector P (paper §2–3).

    Args:
        obs_space: {"image": ((H, W, 3), uint8)} and/or {"state": ((n,), float32)}.
        action_dim: A.
        deter, hidden, stoch, classes, blocks: RSSM sizes (rssm.RSSM).
        depth: CNN depth (16 at 12M); units: U, width of the heads and the MLP encoder.
        unimix: latent uniform mixture; free_nats: KL free bits; r2_lambda: λ of L_R2.
        representation: None for R2-Dreamer (L_R2 with the projector P); otherwise the builder of
            a baseline's ``RepresentationTerm`` (``baselines.representation_term``), which then
            replaces L_R2 and P.
    """

    def __init__(self, obs_space: dict, action_dim: int, deter: int = 2048, hidden: int = 256,
                 stoch: int = 32, classes: int = 16, blocks: int = 8, depth: int = 16,
                 units: int = 256, unimix: float = 0.01, free_nats: float = 1.0,
                 r2_lambda: float = 5e-4, bins: int = 255,
                 representation: Callable[..., RepresentationTerm] | None = None):
        super().__init__()
        self.free_nats, self.r2_lambda = free_nats, r2_lambda
        self.encoder = Encoder(obs_space, depth, units)
        embed = self.encoder.out_features
        self.rssm = RSSM(embed, action_dim, deter, hidden, stoch, classes, blocks, unimix)
        feat = self.rssm.feat_size
        self.reward = MLP(feat, units, 1, bins, outscale=0.0)  # starts predicting exactly 0
        self.cont = MLP(feat, units, 1, 1, outscale=1.0)
        self.term = None  # R2-Dreamer: L_R2 below, with the projector P
        if representation is None:
            self.projector = Projector(feat, embed)  # P: f_t → P f_t, compared with sg(e_t)
        else:  # a baseline's term and its modules in place of P (paper §4)
            self.term = representation(obs_space, self.encoder, self.rssm, units, depth)
            for name, module in self.term.parameter_groups().items():
                self.add_module(name, module)
        self.rep_loss = "r2" if self.term is None else self.term.name
        self.register_buffer("bins", symexp_bins(bins), persistent=False)

    def reward_dist(self, feat: torch.Tensor) -> TwoHot:
        """p_r(r | f): (..., F) → TwoHot over (..., 255)."""
        return TwoHot(self.reward(feat), self.bins)

    def cont_prob(self, feat: torch.Tensor) -> torch.Tensor:
        """p_c(c = 1 | f), the soft continue probability: (..., F) → (...)."""
        return torch.sigmoid(self.cont(feat).squeeze(-1).float())

    @torch.no_grad()
    def latent_ranks(self, batch: dict, stoch: torch.Tensor, deter: torch.Tensor) -> dict:
        r"""Effective ranks of the posterior features f_t and of the projections P f_t on a batch.

        The collapse monitor (paper §2; ``r2_loss.effective_rank``): a rank falling towards 1 means
        the representation has collapsed onto few directions. The feature rank is every agent's
        (a baseline's too), the projection rank only that of an agent with a projector P
        (``world_model.projector``: R2-Dreamer's, or a baseline term's of that name). A no-grad
        forward pass (encoder, posterior, projector) of the (B, T) batch, N = B·T rows, for the
        updates that are logged.
        Returns {"feature": scalar tensor[, "projection": scalar tensor]}.
        """
        embed = self.encoder(batch)
        post = self.rssm.observe(stoch, deter, batch["prev_action"], embed, batch["is_first"])
        feat = self.rssm.feature(post["stoch"], post["deter"])
        feat = feat.reshape(-1, feat.shape[-1])
        ranks = {"feature": effective_rank(feat)}
        if hasattr(self, "projector"):
            ranks["projection"] = effective_rank(self.projector(feat))
        return ranks

    def loss(self, batch: dict, stoch: torch.Tensor, deter: torch.Tensor):
        r"""World-model losses on one replay batch (paper §3; scales are applied by the caller).

            L_dyn, L_rep = kl_loss(q, p)                                   (free bits 1 nat)
            L_R2  = redundancy_reduction_loss(P f_t, sg(e_t))   over all N = B·T samples
            L_rew = −log p_r(r_t | f_t)      (two-hot in raw space)
            L_con = −log p_c(1 − is_terminal_t | f_t)

        Args:
            batch: image/state (B, T, ...), prev_action (B, T, A) = a_{t−1}, reward (B, T),
                is_first (B, T), is_terminal (B, T).
            stoch, deter: (B, S, K), (B, D) context latent before step 0.
        Returns:
            losses: dict name → scalar (unscaled means): dyn, rep, r2 (or a baseline term's
                losses, ``RepresentationTerm.scales``), reward, cont.
            metrics: dict name → scalar tensor (detached).
            post: dict stoch (B, T, S, K), deter (B, T, D), feat (B, T, F) — *not* detached:
                the replay value loss backpropagates through ``feat`` (paper §3).
        """
        embed = self.encoder(batch)  # (B, T, E)
        post = self.rssm.observe(stoch, deter, batch["prev_action"], embed, batch["is_first"])
        feat = self.rssm.feature(post["stoch"], post["deter"])  # (B, T, F)
        dyn, rep = kl_loss(post["post_logits"], post["prior_logits"], self.free_nats)  # (B, T)
        if self.term is None:  # L_R2 = redundancy_reduction_loss(P f_t, sg(e_t)) over all N = B·T samples
            flat_feat = feat.reshape(-1, feat.shape[-1])  # (N, F)
            flat_embed = embed.reshape(-1, embed.shape[-1])  # (N, E)
            r2, r2_metrics = redundancy_reduction_loss(self.projector(flat_feat), flat_embed, self.r2_lambda)
            rep_losses, rep_metrics = {"r2": r2}, r2_metrics
        else:  # a baseline's term in place of L_R2 (paper §4)
            rep_losses, rep_metrics = self.term(batch, post, feat, embed, (stoch, deter))
        reward_nll = -self.reward_dist(feat).log_prob(batch["reward"].float())  # (B, T)
        cont_target = 1.0 - batch["is_terminal"].float()
        cont_nll = F.binary_cross_entropy_with_logits(
            self.cont(feat).squeeze(-1).float(), cont_target, reduction="none")  # (B, T)
        losses = {"dyn": dyn.mean(), "rep": rep.mean(), **rep_losses,
                  "reward": reward_nll.mean(), "cont": cont_nll.mean()}
        with torch.no_grad():
            post_ent = self.rssm.dist(post["post_logits"]).entropy().sum(-1).mean()
            prior_ent = self.rssm.dist(post["prior_logits"]).entropy().sum(-1).mean()
        metrics = {f"{self.rep_loss}/{name}": value for name, value in rep_metrics.items()}
        metrics.update({"post_entropy": post_ent, "prior_entropy": prior_ent})
        return losses, metrics, {"stoch": post["stoch"], "deter": post["deter"], "feat": feat}
