r"""The redundancy-reduction (Barlow Twins) loss of R2-Dreamer (paper §2, SPEC §4.2).

R2-Dreamer replaces DreamerV3's image decoder with this loss between the projected latent
state z_t = P f_t and the encoder embedding e_t of the same time step. The two "views" are
internal to the model, so no data augmentation is needed. This file depends on torch alone so
that it can be copied into any project.

    ẑ = (z − mean_N z) / (std_N z + 1e-8),   ê = (e − mean_N e) / (std_N e + 1e-8)
    C = ẑᵀ ê / N                                            (E × E cross-correlation)
    L_R2 = Σ_i (1 − C_ii)²  +  λ Σ_i Σ_{j≠i} C_ij²            λ = 5e-4

std is the unbiased (N − 1) standard deviation over the N = B·T samples of the current batch.
The embedding side is detached: only z (the projector, and through it the RSSM and encoder)
receives gradient. In the agent the loss enters the total with scale 0.05.
"""

from __future__ import annotations

import torch


def _standardize(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """(N, E) → (N, E) with zero mean and unit unbiased std per column (+eps on the std)."""
    return (x - x.mean(0)) / (x.std(0) + eps)


def cross_correlation(z: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
    r"""C = ẑᵀ ê / N, the cross-correlation of the standardized columns of z and e.

    Args:
        z: (N, E) projected latents P f_t.
        e: (N, E) embeddings (not detached here; see ``redundancy_reduction_loss``).
    Returns:
        (E, E) matrix; C_ij is the correlation of z's i-th and e's j-th dimension over N
        (times (N−1)/N, because the std is unbiased and the mean divides by N).
    """
    assert z.ndim == 2 and z.shape == e.shape, f"expected two (N, E) tensors, got {tuple(z.shape)} and {tuple(e.shape)}"
    assert z.shape[0] >= 2, "the correlation needs at least 2 samples"
    z = _standardize(z.float())
    e = _standardize(e.float())
    return z.T @ e / z.shape[0]


def redundancy_reduction_loss(z: torch.Tensor, e: torch.Tensor, lambd: float = 5e-4, with_rank: bool = True):
    r"""L_R2 = Σ_i (1 − C_ii)² + λ Σ_{i≠j} C_ij², with the embedding side detached.

    Args:
        z: (N, E) projected latents (gradient flows into them).
        e: (N, E) encoder embeddings; detached here — sg(e) as in the paper: the encoder learns
            through the posterior, and a live target would let both sides collapse together.
        lambd: weight λ of the off-diagonal (redundancy) term.
        with_rank: also compute ``effective_rank`` (an SVD of z, ~0.1 s for 1024×1024 on a
            2-core CPU; the agent asks for it only on the updates it logs).
    Returns:
        loss: scalar tensor.
        metrics: dict of floats-as-tensors (detached):
            ``diag_mean`` mean of diag(C) (→ 1 as z learns to predict e),
            ``offdiag_sq`` mean square of the off-diagonal entries (→ 0 when decorrelated),
            ``effective_rank`` exp(entropy of z's normalised singular values), a collapse
            indicator: it falls towards 1 when the projected latents collapse onto few
            directions (the paper advises monitoring C for collapse). Only if ``with_rank``.
    """
    e = e.detach()  # sg(e): the target side of the loss gets no gradient (paper §2)
    # float32 whatever the autocast state: near C_ii = 1 bfloat16 resolves only 2^-8.
    with torch.autocast(z.device.type, enabled=False):
        corr = cross_correlation(z, e)  # (E, E)
    diag = torch.diagonal(corr)
    on_diag = (1.0 - diag).square().sum()
    off_diag = corr.square().sum() - diag.square().sum()
    loss = on_diag + lambd * off_diag
    with torch.no_grad():
        size = corr.shape[0]
        metrics = {
            "diag_mean": diag.mean(),
            "offdiag_sq": off_diag / max(size * size - size, 1),
        }
        if with_rank:
            centred = z.float() - z.float().mean(0)
            singular = torch.linalg.svdvals(centred)
            prob = singular / singular.sum().clamp_min(1e-12)
            metrics["effective_rank"] = torch.exp(-(prob * prob.clamp_min(1e-12).log()).sum())
    return loss, {name: value.detach() for name, value in metrics.items()}
