r"""The redundancy-reduction (Barlow Twins) loss of R2-Dreamer (paper §2).

R2-Dreamer replaces DreamerV3's image decoder with this loss between the projection P f_t of
the latent state (the projector P applied to the feature f_t) and the encoder embedding e_t of
the same time step. The two "views" are internal to the model, so no data augmentation is
needed. This file depends on torch alone so that it can be copied into any project.

    x̂ = (x − mean_N x) / (std_N x + 1e-8)          each column standardised, for x = P f and x = e
    C = (P f)^ᵀ ê / N                                (E × E cross-correlation; (P f)^ standardised P f)
    L_R2 = Σ_i (1 − C_ii)²  +  λ Σ_i Σ_{j≠i} C_ij²            λ = 5e-4

std is the unbiased (N − 1) standard deviation over the N = B·T samples of the current batch.
The embedding side is detached: only P f_t (the projector, and through it the RSSM and encoder)
receives gradient. In the agent the loss enters the total with scale 0.05.

    loss, metrics = redundancy_reduction_loss(projector(feat), embed)   # (N, E) each
"""

from __future__ import annotations

import torch


def _standardize(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """(N, E) → (N, E) with zero mean and unit unbiased std per column (+eps on the std)."""
    return (x - x.mean(0)) / (x.std(0) + eps)


def cross_correlation(projection: torch.Tensor, embed: torch.Tensor) -> torch.Tensor:
    r"""C = (P f)^ᵀ ê / N, the cross-correlation of the standardized columns of P f and e.

    Args:
        projection: (N, E) projections P f_t.
        embed: (N, E) embeddings e_t (not detached here; see ``redundancy_reduction_loss``).
    Returns:
        (E, E) float32 matrix; C_ij is the correlation of P f's i-th and e's j-th dimension over N
        (times (N−1)/N, because the std is unbiased and the mean divides by N).
    """
    assert projection.ndim == 2 and projection.shape == embed.shape, \
        f"expected two (N, E) tensors, got {tuple(projection.shape)} and {tuple(embed.shape)}"
    assert projection.shape[0] >= 2, "the correlation needs at least 2 samples"
    projection_hat = _standardize(projection.float())  # (P f)^, (N, E)
    embed_hat = _standardize(embed.float())  # ê, (N, E)
    return projection_hat.T @ embed_hat / projection_hat.shape[0]


def redundancy_reduction_loss(projection: torch.Tensor, embed: torch.Tensor, lambd: float = 5e-4):
    r"""L_R2 = Σ_i (1 − C_ii)² + λ Σ_{i≠j} C_ij², with the embedding side detached (paper §2).

    Args:
        projection: (N, E) projections P f_t (gradient flows into them).
        embed: (N, E) encoder embeddings e_t; detached here — sg(e) as in the paper: the encoder
            learns through the posterior, and a live target would let both sides collapse together.
        lambd: weight λ of the off-diagonal (redundancy) term.
    Returns:
        loss: scalar float32 tensor (computed in float32 whatever the autocast state).
        metrics: dict of detached scalar tensors:
            ``diag_mean`` mean of diag(C) (→ 1 as the projection learns to predict e),
            ``offdiag_sq`` mean square of the off-diagonal entries (→ 0 when decorrelated).
    """
    embed = embed.detach()  # sg(e): the target side of the loss gets no gradient (paper §2)
    # float32 whatever the autocast state: near C_ii = 1 bfloat16 resolves only 2^-8.
    with torch.autocast(projection.device.type, enabled=False):
        corr = cross_correlation(projection, embed)  # (E, E)
        diag = torch.diagonal(corr)
        on_diag = (1.0 - diag).square().sum()
        off_diag = corr.square().sum() - diag.square().sum()
        loss = on_diag + lambd * off_diag
    size = corr.shape[0]
    metrics = {"diag_mean": diag.mean(), "offdiag_sq": off_diag / max(size * size - size, 1)}
    return loss, {name: value.detach() for name, value in metrics.items()}


@torch.no_grad()
def effective_rank(projection: torch.Tensor) -> torch.Tensor:
    r"""exp(H(σ / Σσ)), σ the singular values of the centred (N, E) projections: a collapse monitor.

    It is E for whitened projections and falls towards 1 when they collapse onto few directions
    (the paper advises monitoring C for collapse). An SVD (~0.1 s for 1024 × 1024 on a 2-core
    CPU): for the updates that are logged, not for every update. Returns a scalar tensor.
    """
    centred = projection.float() - projection.float().mean(0)
    singular = torch.linalg.svdvals(centred)
    prob = singular / singular.sum().clamp_min(1e-12)
    return torch.exp(-(prob * prob.clamp_min(1e-12).log()).sum())
