r"""The baselines as representation terms of the world model (paper §4).

R2-Dreamer's world model computes L_R2 = redundancy_reduction_loss(P f_t, sg(e_t)) itself
(world_model.py). A baseline replaces that one term: each class below is a
``world_model.RepresentationTerm`` that brings

* its losses (``term(batch, post, feat, embed, context) → (losses, metrics)``) and
  their names and scales (``scales``, in place of "r2" in ``Agent.scales``);
* its modules (``parameter_groups``), which the world model holds under those names (the
  checkpoint keys ``world_model.<name>.…``) and ``Agent.parameter_counts`` counts under them.

Nothing else: what a term keeps between updates (DreamerPro's EMA targets and prototype freeze)
it does inside its own call, where the official code does it.

``baselines.representation_term`` picks one from the run's settings. Each class is built by the
world model once its encoder and RSSM exist: ``Class(obs_space, encoder, rssm, units, depth,
**options)``.

Shapes: B batch, T time, N = B·T, E embedding, F feature, S × K latents, D deter.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from baselines.decoder import ConvDecoder
from baselines.dreamerpro import DreamerProHead
from baselines.infonce import infonce_loss
from distributions import symlog
from networks import MLP, Projector


class DecoderTerm:
    r"""DreamerV3's reconstruction term (``rep_loss: dreamer``): an image decoder and/or a
    symlog-MSE state head in place of the projector P (baselines/decoder.py).

        L_image = Σ_pixels (x̂_t − o_t / 255)²,   x̂_t = dec(z_t, h_t)       mean over B·T
        L_state = Σ_i (ŝ_t − symlog s_t)²_i,      ŝ_t = MLP_3(f_t)           mean over B·T

    one of each for the observations the agent has, each at scale 1.0.
    """

    name = "dreamer"

    def __init__(self, obs_space: dict, encoder: nn.Module, rssm: nn.Module, units: int, depth: int):
        self.decoder = self.state_decoder = None
        if "image" in obs_space:
            self.decoder = ConvDecoder(rssm.stoch * rssm.classes, rssm.deter, rssm.blocks, units, depth,
                                       image_size=obs_space["image"][0][0])
        if "state" in obs_space:
            self.state_decoder = MLP(rssm.feat_size, units, 3, obs_space["state"][0][0])
        self.scales = {name: 1.0 for name in obs_space if name in ("image", "state")}

    def parameter_groups(self) -> dict:
        return {name: module for name, module in (("decoder", self.decoder), ("state_decoder", self.state_decoder))
                if module is not None}

    def __call__(self, batch: dict, post: dict, feat: torch.Tensor, embed: torch.Tensor,
                 context: tuple):
        """Losses {"image" and/or "state"}, no metrics (see the class docstring)."""
        losses = {}
        if self.decoder is not None:
            recon = self.decoder(post["stoch"].flatten(-2), post["deter"])  # (B, T, H, W, 3)
            target = batch["image"].to(recon.dtype) / 255.0
            losses["image"] = (recon.float() - target.float()).square().sum((-3, -2, -1)).mean()
        if self.state_decoder is not None:
            pred = self.state_decoder(feat).float()  # (B, T, n)
            losses["state"] = (pred - symlog(batch["state"].float())).square().sum(-1).mean()
        return losses, {}


class InfoNCETerm:
    r"""Dreamer-InfoNCE (``rep_loss: infonce``): R2's projector P, the contrastive loss
    L_InfoNCE = infonce_loss(P f_t, sg(e_t)) over all N = B·T samples, scale 1.0
    (baselines/infonce.py)."""

    name = "infonce"
    scales = {"infonce": 1.0}

    def __init__(self, obs_space: dict, encoder: nn.Module, rssm: nn.Module, units: int, depth: int):
        self.projector = Projector(rssm.feat_size, encoder.out_features)

    def parameter_groups(self) -> dict:
        return {"projector": self.projector}

    def __call__(self, batch: dict, post: dict, feat: torch.Tensor, embed: torch.Tensor,
                 context: tuple):
        """Losses {"infonce"}, metrics ``accuracy`` and ``positive_logit`` (``infonce_loss``)."""
        flat_feat, flat_embed = feat.reshape(-1, feat.shape[-1]), embed.reshape(-1, embed.shape[-1])  # (N, F), (N, E)
        loss, metrics = infonce_loss(self.projector(flat_feat), flat_embed)  # sg(e) inside
        return {"infonce": loss}, metrics


class DreamerProTerm:
    r"""DreamerPro (``rep_loss: dreamerpro``): L_swav, L_temp, L_norm on two shifted views of the
    batch, scale 1.0 each (baselines/dreamerpro.py, whose module docstring gives the equations).

    The views are filtered by a second pass of the RSSM (``observe``, with gradient) from the clean
    pass's context latent, repeated twice. Each call first moves the EMA targets (the official
    order: once per update, before its DreamerPro losses, which nothing before them reads); the
    prototypes take a zero gradient for the first updates (``DreamerProHead.losses``).

    Args: ``DreamerProHead``'s options (num_prototypes, proto_dim, temperature, sinkhorn_eps,
    sinkhorn_iters, ema_fraction, freeze_prototypes, warm_up, shift).
    """

    name = "dreamerpro"
    scales = {"swav": 1.0, "temp": 1.0, "norm": 1.0}

    def __init__(self, obs_space: dict, encoder: nn.Module, rssm: nn.Module, units: int, depth: int, **options):
        if "image" not in obs_space:
            raise ValueError("rep_loss 'dreamerpro' augments images: it needs image observations (--obs pixels)")
        self.dreamerpro = DreamerProHead(encoder, encoder.out_features, rssm.feat_size, **options)
        self.encoder, self.rssm = encoder, rssm  # the world model's own, for the pass over the views

    def parameter_groups(self) -> dict:
        return {"dreamerpro": self.dreamerpro}  # prototypes and projections (its EMA copies are not trained)

    def __call__(self, batch: dict, post: dict, feat: torch.Tensor, embed: torch.Tensor,
                 context: tuple):
        """Losses {"swav", "temp", "norm"} and the head's metrics (``DreamerProHead.losses``), after
        the step of the EMA targets (``DreamerProHead.update_ema_``)."""
        head = self.dreamerpro
        head.update_ema_(self.encoder)  # the targets move before the losses
        # A second pass on two shifted views of the batch (2B sequences), from the same context.
        views = head.augment({k: batch[k] for k in ("image", "state", "prev_action", "is_first") if k in batch})
        embed_aug = head.embed_views(self.encoder, views, embed)  # (2B, T, E)
        stoch0, deter0 = context  # (B, S, K), (B, D)
        post_aug = self.rssm.observe(stoch0.repeat(2, 1, 1), deter0.repeat(2, 1), views["prev_action"],
                                     embed_aug, views["is_first"])
        feat_aug = self.rssm.feature(post_aug["stoch"], post_aug["deter"])  # (2B, T, F)
        return head.losses(views, embed_aug, feat_aug)
