r"""The two-hot mean as one matrix-vector product: the fast form of ``distributions.TwoHot.mean``.

The plain form multiplies the (..., 255) probabilities by the bins, flips the lower half and
adds it to the upper half, so that each mirrored pair cancels before the pairs are summed. With
exactly symmetric bins (b_{m−j} = −b_{m+j}, as ``symexp_bins`` builds them) each pair is

    p_{m−j} b_{m−j} + p_{m+j} b_{m+j} = (p_{m+j} − p_{m−j}) b_{m+j},

so the mean is one product of the pairs' differences with the upper bins, and the centre bin:

    mean = (p_upper − flip(p_lower)) · b_upper + p_m b_m

The pairs still cancel first (each difference is formed before any sum across pairs); the 255
wide products and the 127 wide row sums of the plain form, which run slowly on a CPU (the rows
are not a multiple of the vector width), become one matrix-vector product. Bins that are not
exactly symmetric take the plain form.

A TwoHot is made afresh at every call of the modules' methods that return one
(``WorldModel.reward_dist``, ``ActorCritic.value``): ``made_fast`` is such a method with the
distribution it returns in the fast form (``fast.FORMS``' ``made_by``).
"""

from __future__ import annotations

import functools

import torch

from distributions import TwoHot

_plain_mean = TwoHot.mean  # the definition (distributions.py)


def symmetric(bins: torch.Tensor) -> bool:
    """Whether ``bins`` (K,) has an odd length and b_{m−j} = −b_{m+j} exactly for every j."""
    if bins.dim() != 1 or bins.shape[0] % 2 == 0:
        return False
    mid = (bins.shape[0] - 1) // 2
    return bool(torch.equal(bins[:mid].flip(0), -bins[mid + 1:]))


_checked: dict = {}  # (data_ptr, version, length) → symmetric(bins), so each bins tensor is checked once


def mean(self: TwoHot) -> torch.Tensor:
    r"""``TwoHot.mean``, fast form: (...) Σ_k p_k b_k with the mirrored pairs differenced first."""
    bins = self.bins
    key = (bins.data_ptr(), bins._version, bins.shape[0], bins.dtype, bins.device)
    if key not in _checked:
        _checked[key] = symmetric(bins)
    if not _checked[key] or torch.compiler.is_compiling():
        return _plain_mean(self)
    probs = self.logits.softmax(-1)
    probs = probs.to(torch.promote_types(probs.dtype, bins.dtype))  # as the plain form's product promotes
    mid = (bins.shape[0] - 1) // 2
    pairs = probs[..., mid + 1:] - probs[..., :mid].flip(-1)  # p_{m+j} − p_{m−j}, j = 1 … m
    return pairs @ bins[mid + 1:] + probs[..., mid] * bins[mid]


def made_fast(method, plain: type, fast: type):
    """``method`` (a module's, returning a ``plain`` distribution) returning it as ``fast``, its
    subclass with the fast ``mean`` (the same object otherwise: logits, bins, cached log-probs)."""
    @functools.wraps(method)
    def fast_method(self, *args, **kwargs):
        dist = method(self, *args, **kwargs)
        if type(dist) is plain and not torch.compiler.is_compiling():
            dist.__class__ = fast
        return dist
    return fast_method
