r"""Dreamer-InfoNCE: the contrastive representation loss the paper compares against (paper §4).

It keeps R2-Dreamer's setting, the projection P f_t (the same bias-free projector P: F → E)
and the encoder embedding e_t of the same step, and replaces the Barlow-Twins loss
with a contrastive one over the N = B·T samples of the batch: sample n must pick its own
embedding out of all N, the other N − 1 (other sequences and other steps of the same sequence)
being the negatives.

    ℓ_nm = (P f)_n · sg(e_m)                                (N × N logits, no temperature)
    L_InfoNCE = −(1/N) Σ_n log softmax_m(ℓ_nm − max_m' ℓ_nm')[m = n]

There is no normalisation of P f or e and no temperature; the row maximum is subtracted for
numerical stability only (a constant per row changes neither the loss nor its gradient). In
the agent the loss enters the total with scale 1.0. This file depends on torch alone.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def infonce_loss(projected: torch.Tensor, embed: torch.Tensor):
    r"""L_InfoNCE = cross-entropy of the logits P f · sg(e)ᵀ, the diagonal being the positives.

    Args:
        projected: (N, E) projections P f_t (gradient flows into them: the projector,
            and through f_t the RSSM and the encoder).
        embed: (N, E) encoder embeddings e_t; detached here — sg(e), as for L_R2: the target side
            gets no gradient, the encoder learns through the posterior.
    Returns:
        loss: scalar tensor, the mean over the N rows.
        metrics: dict of detached scalar tensors:
            ``accuracy`` share of rows whose largest logit is the positive (chance 1/N),
            ``positive_logit`` mean of the diagonal ℓ_nn minus the row maximum (0 when every
            positive wins).
    """
    assert projected.ndim == 2 and projected.shape == embed.shape, \
        f"expected two (N, E) tensors, got {tuple(projected.shape)} and {tuple(embed.shape)}"
    embed = embed.detach()  # sg(e): the target side of the loss gets no gradient
    logits = projected.float() @ embed.float().T  # ℓ = (P f) sg(e)ᵀ, (N, N)
    # Row maximum subtracted for stability; not detached (as the official code): its gradient is
    # exactly zero because the softmax cross-entropy is invariant to a constant per row.
    logits = logits - logits.max(dim=1, keepdim=True).values
    labels = torch.arange(logits.shape[0], device=logits.device)  # the positive of row n is column n
    loss = F.cross_entropy(logits, labels)
    with torch.no_grad():
        metrics = {
            "accuracy": (logits.argmax(dim=1) == labels).float().mean(),
            "positive_logit": logits.diagonal().mean(),
        }
    return loss, metrics
