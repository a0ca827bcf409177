r"""The two-hot mean as one matrix-vector product: the fast form of ``distributions.TwoHot.mean``.

The plain form multiplies the (..., 255) probabilities by the bins, flips the lower half and
adds it to the upper half, so that each mirrored pair cancels before the pairs are summed. With
exactly symmetric bins (b_{m−j} = −b_{m+j}, as ``symexp_bins`` builds them) each pair is

    p_{m−j} b_{m−j} + p_{m+j} b_{m+j} = (p_{m+j} − p_{m−j}) b_{m+j},

so the mean is one product of the pairs' differences with the upper bins, and the centre bin:

    mean = (p_upper − flip(p_lower)) · b_upper + p_m b_m

The pairs still cancel first (each difference is formed before any sum across pairs); the 255
wide products and the 127 wide row sums of the plain form, which run slowly on a CPU (the rows
are not a multiple of the vector width), become one matrix-vector product.

A TwoHot is made afresh at every call of the two methods that return one,
``WorldModel.reward_dist`` and ``ActorCritic.value``; their fast forms below return the same
distribution as a ``SymmetricTwoHot`` (``fast.FORMS``' ``made_by``) when the module's bins are
exactly symmetric (checked once per module and bins version), and the plain ``TwoHot`` otherwise.
"""

from __future__ import annotations

import torch

from behavior import ActorCritic
from distributions import TwoHot
from world_model import WorldModel


def symmetric(bins: torch.Tensor) -> bool:
    """Whether ``bins`` (K,) has an odd length and b_{m−j} = −b_{m+j} exactly for every j."""
    if bins.dim() != 1 or bins.shape[0] % 2 == 0:
        return False
    mid = (bins.shape[0] - 1) // 2
    return bool(torch.equal(bins[:mid].flip(0), -bins[mid + 1:]))


class SymmetricTwoHot(TwoHot):
    """A ``TwoHot`` over exactly symmetric bins, with the fast mean (the module docstring)."""

    def mean(self) -> torch.Tensor:
        r"""``TwoHot.mean``, fast form: (...) Σ_k p_k b_k with the mirrored pairs differenced first."""
        if torch.compiler.is_compiling():
            return TwoHot.mean(self)
        bins = self.bins
        probs = self.logits.softmax(-1)
        probs = probs.to(torch.promote_types(probs.dtype, bins.dtype))  # as the plain form's product promotes
        mid = (bins.shape[0] - 1) // 2
        pairs = probs[..., mid + 1:] - probs[..., :mid].flip(-1)  # p_{m+j} − p_{m−j}, j = 1 … m
        return pairs @ bins[mid + 1:] + probs[..., mid] * bins[mid]


def _made(owner, logits: torch.Tensor) -> TwoHot:
    """The TwoHot of ``logits`` over ``owner.bins``: a ``SymmetricTwoHot`` where the bins are symmetric.
    Whether they are is kept on ``owner`` while its bins are the same tensor at the same version."""
    bins = owner.bins
    key = (bins.data_ptr(), bins._version, bins.dtype, bins.device)
    kept = getattr(owner, "_fast_symmetric_bins", None)
    if kept is None or kept[0] != key:
        kept = (key, symmetric(bins))
        owner._fast_symmetric_bins = kept  # a plain attribute: not in the state dict
    fast = kept[1] and not torch.compiler.is_compiling()
    return (SymmetricTwoHot if fast else TwoHot)(logits, bins)


def reward_dist(self: WorldModel, feat: torch.Tensor) -> TwoHot:
    """``WorldModel.reward_dist``, fast form: p_r(r | f) with the fast mean."""
    return _made(self, self.reward(feat))


def value(self: ActorCritic, feat: torch.Tensor, slow: bool = False) -> TwoHot:
    """``ActorCritic.value``, fast form: p_V(· | f) (or the slow critic's) with the fast mean."""
    return _made(self, (self.slow_critic if slow else self.critic)(feat))
