r"""DreamerPro: prototypical representation learning without a decoder (Deng et al., 2022; paper §4).

The decoder-free baseline that the paper compares with, as the official R2-Dreamer code runs it
(``rep_loss: dreamerpro``). Two randomly shifted copies of every replay sequence (views 1 and 2,
``augment.random_shift``, ±3 px, one shift per sequence) go through the online encoder and the
RSSM; an exponential-moving-average (EMA) copy of the encoder and of the observation projection
gives the targets. With K = 2500 learned prototypes c_k ∈ ℝ³² (unit norm), temperature τ = 0.1:

    u_t = g_o(e_t),   w_t = g_f(f_t)                 online projections of embedding and feature
    ū_t = ḡ_o(ē_t),   ē_t = f̄_o(o_t)                  EMA encoder and projection (no gradient)
    p_t = softmax_k(c_k · û_t / τ),   p^f_t = softmax_k(c_k · ŵ_t / τ),   x̂ = x / ‖x‖
    q_t = Sinkhorn(c_k · ū̂_t)   per view, ε = 0.05, 3 iterations          (targets, sg)

    L_swav = −½ mean_{b,t} Σ_k q²_{t,k} log p¹_{t,k} − ½ mean_{b,t} Σ_k q¹_{t,k} log p²_{t,k}
    L_temp = −mean_{b,t} Σ_k q_{t,k} log p^f_{t,k}                 (each view its own targets)
    L_norm = mean (‖u_t‖ − 1)² + mean (‖w_t‖ − 1)²

each with scale 1.0. The means in L_swav and L_temp leave out the first ``warm_up`` = 1 step of
every sequence (as Deng et al. do); L_norm covers every step. The gradient of L_swav reaches
the encoder through u_t, that of L_temp the RSSM and the encoder through f_t; both reach the
prototypes (once they are unfrozen); the targets q are constants.

What the world model does differently (the official ``_cal_grad``):

* Everything else (KL, reward, continue, the imagination starts, the replay value loss and the
  latents written back to the replay) comes from the usual pass over the *unaugmented* batch.
* On top of it, a second pass (``terms.DreamerProTerm``): ``augment`` doubles the batch to 2B
  sequences (first B = view 1, last B = view 2, every other entry of the batch repeated), the
  online encoder embeds them (with gradient), and the RSSM filters them (``observe``, with
  gradient) from the same context latent as the clean pass, repeated twice. The two views' embeddings are computed once, in that
  one 2B pass, and serve both L_swav (through g_o) and, through the posterior f_t of the augmented
  pass, L_temp. The KL of the augmented pass is not used.

Deng et al. (2022) differ: there the whole world model (KL, heads, imagination) runs on the 2B
augmented batch and there is no clean pass; their EMA update follows the optimiser step and
the prototypes are frozen for exactly the first 10,000 updates. The official R2-Dreamer code,
followed here, updates the EMA copies (and renormalises the prototypes) *before* each update's
losses, copying the online weights outright the first time, and zeroes the prototypes' gradient
while its EMA counter (already incremented for the current update) is below 10,000, i.e. for the
first 9,999 updates. The official ``obs_proj``/``feat_proj`` are plain ``nn.Linear`` layers
with bias and PyTorch's default initialisation, and the prototypes start as N(0, 1) draws.

Trainable parameters (12M, 64×64 images): prototypes 2500·32 = 80,000, g_o (1024 → 32) 32,800,
g_f (2560 → 32) 81,952; no R2 projector. The EMA copies are parameters with
``requires_grad=False``: the state dict (and so a checkpoint) keeps them, with the EMA counter
``ema_updates`` (a buffer), while the optimiser and the parameter counts leave them out.

Shapes: B batch, T time, T' = T − warm_up, E embedding, F feature, P = 32 projection, K = 2500.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from baselines.augment import random_shift


def sinkhorn(scores: torch.Tensor, eps: float = 0.05, iters: int = 3) -> torch.Tensor:
    r"""Sinkhorn-Knopp: soft, balanced assignments of N samples to K prototypes (SwAV).

        Q ∝ exp(S / ε)                                  (N × K, normalised to sum 1)
        repeat ``iters`` times:
            Q_{:,k} ← Q_{:,k} / (K Σ_n Q_{n,k})         every prototype gets mass 1/K
            Q_{n,:} ← Q_{n,:} / (N Σ_k Q_{n,k})         every sample gets mass 1/N
        return N·Q                                      each row a distribution over prototypes

    computed in log space. After the last step every row sums to 1 exactly; the columns sum to
    about N/K (exactly in the limit of many iterations): the prototypes share the batch equally.

    Args:
        scores: (..., K) similarities c_k · x̂; all leading dimensions together are the N
            samples that share the equal-partition constraint.
        eps: ε, the entropic regularisation (0.05): smaller is closer to hard assignments.
        iters: number of alternating normalisations (3).
    Returns:
        (..., K) targets q, the same shape, in float32. No gradient flows through the
        normalisations (the callers use it under ``torch.no_grad``).
    """
    shape = scores.shape
    num_prototypes = shape[-1]
    log_q = scores.float().reshape(-1, num_prototypes) / eps  # (N, K)
    num_samples = log_q.shape[0]
    log_q = (log_q.reshape(-1).log_softmax(0)).reshape(num_samples, num_prototypes)  # Σ_{n,k} Q = 1
    for _ in range(iters):
        log_q = log_q - torch.logsumexp(log_q, dim=0, keepdim=True) - math.log(num_prototypes)  # columns → 1/K
        log_q = log_q - torch.logsumexp(log_q, dim=1, keepdim=True) - math.log(num_samples)  # rows → 1/N
    return (log_q + math.log(num_samples)).exp().reshape(shape)


@torch.no_grad()
def ema_update_(target: nn.Module, online: nn.Module, fraction) -> None:
    r"""θ̄ ← fraction · θ + (1 − fraction) · θ̄ for every parameter, in place.

    Args:
        target: the EMA copy (its parameters are overwritten).
        online: the trained module of the same structure.
        fraction: a float or a 0-dim tensor; 1.0 copies the online weights outright.
    """
    pairs = list(zip(online.named_parameters(), target.named_parameters()))
    assert len(pairs) == len(list(online.parameters())) == len(list(target.parameters()))
    for (name, source), (target_name, dest) in pairs:
        assert name == target_name, f"EMA copy does not match: {name} vs {target_name}"
        dest.copy_(fraction * source + (1 - fraction) * dest)


def swav_loss(obs_scores: torch.Tensor, targets: torch.Tensor, temperature: float = 0.1) -> torch.Tensor:
    r"""Swapped prediction between the two views (DreamerPro's L_swav).

        p^v = softmax_k(S^v / τ)
        L_swav = −½ mean_{b,t} Σ_k q²_k log p¹_k − ½ mean_{b,t} Σ_k q¹_k log p²_k

    Args:
        obs_scores: (2B, T', K) online scores c_k · û_t, view 1 in the first B rows, view 2 in
            the last B.
        targets: (2B, T', K) Sinkhorn targets of the EMA scores, laid out the same way.
        temperature: τ.
    Returns:
        scalar tensor.
    """
    assert obs_scores.shape == targets.shape and obs_scores.shape[0] % 2 == 0
    log_p1, log_p2 = (obs_scores.float() / temperature).log_softmax(-1).chunk(2, 0)  # (B, T', K) each
    q1, q2 = targets.float().chunk(2, 0)
    return -0.5 * (q2 * log_p1).sum(-1).mean() - 0.5 * (q1 * log_p2).sum(-1).mean()


def temporal_loss(feat_scores: torch.Tensor, targets: torch.Tensor, temperature: float = 0.1) -> torch.Tensor:
    r"""The latent feature predicts the prototype assignment of its own view (L_temp).

        L_temp = −mean_{b,t} Σ_k q_{t,k} log softmax_k(S^f_t / τ)_k

    Args:
        feat_scores: (2B, T', K) scores c_k · ŵ_t of the projected latent features.
        targets: (2B, T', K) Sinkhorn targets of the same view and step.
        temperature: τ.
    Returns:
        scalar tensor.
    """
    assert feat_scores.shape == targets.shape
    log_p = (feat_scores.float() / temperature).log_softmax(-1)
    return -(targets.float() * log_p).sum(-1).mean()


def norm_loss(obs_proj: torch.Tensor, feat_proj: torch.Tensor) -> torch.Tensor:
    r"""Keeps the projections near the unit sphere that the scores are taken on (L_norm).

        L_norm = mean_{b,t} (‖u_t‖ − 1)² + mean_{b,t} (‖w_t‖ − 1)²

    Args:
        obs_proj: (..., P) unnormalised projections u_t = g_o(e_t) (every step).
        feat_proj: (..., P) unnormalised projections w_t = g_f(f_t) (every step).
    Returns:
        scalar tensor.
    """
    obs_norm = torch.linalg.vector_norm(obs_proj.float(), dim=-1)
    feat_norm = torch.linalg.vector_norm(feat_proj.float(), dim=-1)
    return (obs_norm - 1).square().mean() + (feat_norm - 1).square().mean()


def _scores(proj: torch.Tensor, prototypes: torch.Tensor) -> torch.Tensor:
    r"""S_k = c_k · x̂ with x̂ = x / ‖x‖: (..., P), (K, P) unit-norm → (..., K), in float32 with
    autocast off (bfloat16 would blur scores that 1/τ = 10 and 1/ε = 20 then magnify)."""
    with torch.autocast(proj.device.type, enabled=False):
        return F.normalize(proj.float(), dim=-1) @ prototypes.float().T


class DreamerProHead(nn.Module):
    r"""Prototypes, projections and EMA targets of DreamerPro (see the module docstring).

    Args:
        encoder: the world model's online encoder (a module mapping the observation dict to
            (..., E)); copied here as the EMA encoder. No reference to it is kept: pass it again
            to ``update_ema_``.
        embed_size: E; feat_size: F.
        num_prototypes: K (2500); proto_dim: P (32); temperature: τ (0.1).
        sinkhorn_eps, sinkhorn_iters: ε (0.05) and iterations (3) of ``sinkhorn``.
        ema_fraction: 0.05, applied at every update (the first copies outright).
        freeze_prototypes: 10,000; the prototypes take a zero gradient while the EMA counter is
            below it.
        warm_up: 1, leading steps of every sequence left out of L_swav and L_temp.
        shift: 3, the largest random shift in pixels (``augment.random_shift``).
    """

    def __init__(self, encoder: nn.Module, embed_size: int, feat_size: int, num_prototypes: int = 2500,
                 proto_dim: int = 32, temperature: float = 0.1, sinkhorn_eps: float = 0.05,
                 sinkhorn_iters: int = 3, ema_fraction: float = 0.05, freeze_prototypes: int = 10_000,
                 warm_up: int = 1, shift: int = 3):
        super().__init__()
        self.temperature, self.sinkhorn_eps, self.sinkhorn_iters = temperature, sinkhorn_eps, sinkhorn_iters
        self.ema_fraction, self.freeze_prototypes = ema_fraction, freeze_prototypes
        self.warm_up, self.shift = warm_up, shift
        self.prototypes = nn.Parameter(torch.randn(num_prototypes, proto_dim))  # (K, P), N(0, 1) as official
        self.obs_proj = nn.Linear(embed_size, proto_dim)  # g_o, default nn.Linear init as official
        self.feat_proj = nn.Linear(feat_size, proto_dim)  # g_f
        # EMA copies: parameters (kept in the state dict) that the optimiser never sees.
        self.ema_encoder = copy.deepcopy(encoder).requires_grad_(False)
        self.ema_obs_proj = copy.deepcopy(self.obs_proj).requires_grad_(False)
        self.register_buffer("ema_updates", torch.zeros((), dtype=torch.int64))

    def parameter_counts(self) -> dict:
        """Trainable parameters of the head (the EMA copies are not trained, so not counted)."""
        return {"prototypes": self.prototypes.numel(),
                "obs_proj": sum(p.numel() for p in self.obs_proj.parameters()),
                "feat_proj": sum(p.numel() for p in self.feat_proj.parameters())}

    def augment(self, batch: dict, generator: torch.Generator | None = None) -> dict:
        r"""Two randomly shifted views of the batch: every tensor repeated to 2B sequences (view 1
        first, view 2 second) and ``image`` shifted independently per sequence.

        Args:
            batch: dict of (B, T, ...) tensors with ``image`` (B, T, H, W, 3) uint8.
        Returns:
            dict of (2B, T, ...) tensors with the same keys.
        """
        assert "image" in batch, "DreamerPro needs image observations"
        doubled = {name: torch.cat([value, value], 0) for name, value in batch.items()}
        doubled["image"] = random_shift(doubled["image"], self.shift, generator)
        return doubled

    def embed_views(self, encoder: nn.Module, views: dict, embed: torch.Tensor) -> torch.Tensor:
        r"""e_t of the two views: the online encoder on the (2B, T) ``views``, with gradient.

        Args:
            encoder: the world model's online encoder.
            views: ``augment`` output, (2B, T, ...).
            embed: (B, T, E), the clean pass's embeddings of the unaugmented batch; unused here.
                (fast/dreamerpro.py: at ``shift`` = 0 both views are that batch, and its form
                returns ``embed`` twice instead of encoding them again.)
        Returns:
            (2B, T, E).
        """
        return encoder(views)

    def target_projections(self, views: dict) -> torch.Tensor:
        r"""ū_t = ḡ_o(f̄_o(o_t)), the EMA encoder and projection on the (2B, T) ``views``:
        (2B, T, P). The caller takes no gradient (the targets are constants)."""
        return self.ema_obs_proj(self.ema_encoder(views))

    @torch.no_grad()
    def update_ema_(self, encoder: nn.Module) -> None:
        r"""Once per update, before the losses: renormalise the prototypes to unit length and move
        the EMA copies towards the online encoder and projection,

            c_k ← c_k / ‖c_k‖,   θ̄ ← m θ + (1 − m) θ̄,   m = 1 at the first call, else 0.05,

        then count the update (``ema_updates``; m is chosen on the device, no host read). An
        update whose optimiser step is skipped (a NaN/Inf) keeps this step, as the official code does.
        """
        self.prototypes.copy_(F.normalize(self.prototypes, dim=-1))
        mix = torch.where(self.ema_updates == 0, 1.0, self.ema_fraction).to(self.prototypes.dtype)
        ema_update_(self.ema_encoder, encoder, mix)
        ema_update_(self.ema_obs_proj, self.obs_proj, mix)
        self.ema_updates += 1

    def losses(self, obs_aug: dict, embed_aug: torch.Tensor, feat_aug: torch.Tensor):
        r"""L_swav, L_temp and L_norm on the two augmented views (module docstring).

        Args:
            obs_aug: ``augment`` output, (2B, T, ...) — the EMA encoder embeds it here.
            embed_aug: (2B, T, E) online embeddings of ``obs_aug`` (with gradient).
            feat_aug: (2B, T, F) features f_t of the RSSM posterior filtered on ``embed_aug``.
        Returns:
            losses: {"swav", "temp", "norm"} scalar tensors (scale 1.0 each).
            metrics: detached scalars: ``prototypes_frozen`` (1 while frozen), ``obs_norm`` and
                ``feat_norm`` (mean ‖u‖, ‖w‖), ``prototypes_used`` (distinct prototypes that are
                some target's argmax; collapse drives it towards 1).
        """
        assert embed_aug.ndim == 3 and feat_aug.shape[:2] == embed_aug.shape[:2] and embed_aug.shape[0] % 2 == 0, \
            f"expected (2B, T, E) and (2B, T, F), got {tuple(embed_aug.shape)} and {tuple(feat_aug.shape)}"
        assert embed_aug.shape[1] > self.warm_up, "the sequence must be longer than warm_up"
        # Frozen while ema_updates (already counting this update) < freeze_prototypes: the
        # prototypes take a zero gradient, as the official code zeroes theirs, so LaProp still
        # steps them (t counts) without moving them. Selected on the device.
        frozen = self.ema_updates < self.freeze_prototypes
        prototypes = torch.where(frozen, self.prototypes.detach(), self.prototypes)
        prototypes = F.normalize(prototypes.float(), dim=-1)  # (K, P)
        obs_proj = self.obs_proj(embed_aug).float()  # u, (2B, T, P)
        feat_proj = self.feat_proj(feat_aug).float()  # w, (2B, T, P)
        with torch.no_grad():  # sg: the targets come from the EMA encoder and projection
            ema_proj = self.target_projections(obs_aug).float()  # ū, (2B, T, P)
        start = self.warm_up
        obs_scores = _scores(obs_proj[:, start:], prototypes)  # (2B, T', K)
        feat_scores = _scores(feat_proj[:, start:], prototypes)  # (2B, T', K)
        with torch.no_grad():  # sg: Sinkhorn targets are constants, one balanced assignment per view
            ema_scores = _scores(ema_proj[:, start:], prototypes)  # (2B, T', K)
            targets = torch.cat([sinkhorn(view, self.sinkhorn_eps, self.sinkhorn_iters)
                                 for view in ema_scores.chunk(2, 0)], 0)  # (2B, T', K)
        losses = {
            "swav": swav_loss(obs_scores, targets, self.temperature),
            "temp": temporal_loss(feat_scores, targets, self.temperature),
            "norm": norm_loss(obs_proj, feat_proj),
        }
        with torch.no_grad():
            used = torch.zeros(targets.shape[-1], device=targets.device)
            used.scatter_(0, targets.argmax(-1).reshape(-1), 1.0)
            metrics = {
                "prototypes_frozen": frozen.float(),
                "obs_norm": torch.linalg.vector_norm(obs_proj, dim=-1).mean(),
                "feat_norm": torch.linalg.vector_norm(feat_proj, dim=-1).mean(),
                "prototypes_used": used.sum(),
            }
        return losses, metrics
