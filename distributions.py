r"""Distributions and value transforms of DreamerV3 as used by R2-Dreamer (paper §2–3).

* ``symlog`` / ``symexp``: the squashing used by the state encoder (paper §2).
* ``symexp_bins`` / ``twohot`` / ``TwoHot``: the 255-bin categorical that the reward and critic
  heads predict (paper §3). The bins live in *raw* value space (their spacing is even in symlog
  space), so targets are two-hot encoded without symlog and the expectation needs no symexp.
* ``OneHotCategorical``: the 1 %-unimix categorical of the RSSM latents and of discrete actions,
  sampled with the hard Gumbel-softmax straight-through estimator (paper §2).
* ``BoundedNormal``: the continuous actor distribution (paper §3).

Shapes: K number of bins or classes; ``...`` any leading batch shape.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def symlog(x: torch.Tensor) -> torch.Tensor:
    r"""symlog(x) = sign(x) · ln(1 + |x|)   (DreamerV3 §2, paper §2). Elementwise."""
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: torch.Tensor) -> torch.Tensor:
    r"""symexp(x) = sign(x) · (exp(|x|) − 1), the inverse of ``symlog``. Elementwise."""
    return torch.sign(x) * torch.expm1(x.abs())


def symexp_bins(num: int = 255, low: float = -20.0, high: float = 20.0) -> torch.Tensor:
    r"""The bin locations b_1 < … < b_num of the two-hot heads (paper §3).

    b = symexp(linspace(low, high, num)), built so that the bins are exactly symmetric:
    the lower half is symexp of ``(num + 1) // 2`` points evenly spaced in [low, 0] and the upper
    half is its negated mirror without the 0. With the defaults: 255 bins, the centre bin is
    exactly 0, the extremes are ±(e²⁰ − 1) ≈ ±4.85e8 and the symlog spacing is 20/127.

    Returns:
        (num,) float32 tensor, sorted ascending.
    """
    assert num % 2 == 1, "an odd number of bins keeps an exact 0 bin"
    assert low == -high, "the bins are symmetric around 0"
    half = symexp(torch.linspace(low, 0.0, (num + 1) // 2, dtype=torch.float64))  # (…, 0]
    bins = torch.cat([half, -half[:-1].flip(0)])
    return bins.float()


def twohot_parts(x: torch.Tensor, bins: torch.Tensor):
    r"""The two non-zero entries of ``twohot(x, bins)``: indices i, i + 1 and the upper weight.

    Returns below (...) int64, above (...) int64 and frac_above (...), with
    twohot(x)_below = 1 − frac_above and twohot(x)_above = frac_above (NaN stays NaN in frac_above).
    """
    x = x.to(bins.dtype)
    num = bins.shape[0]
    # Index of the largest bin ≤ x (−1 if x is below every bin), and the next one up.
    below = torch.searchsorted(bins, x.contiguous(), right=True) - 1  # (...)
    below = below.clamp(0, num - 1)
    above = (below + 1).clamp(0, num - 1)
    low, high = bins[below], bins[above]
    span = high - low
    # Fraction of the mass on the upper bin; 0 where both indices coincide (the end bins).
    frac_above = torch.where(span > 0, (x - low) / span.clamp_min(1e-30), torch.zeros_like(x))
    frac_above = frac_above.clamp(0.0, 1.0)
    # A NaN target stays NaN (searchsorted would put it on the top bin and hide it from the
    # agent's non-finite-loss guard).
    return below, above, frac_above.masked_fill(torch.isnan(x), float("nan"))


def twohot(x: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    r"""Two-hot encode targets x over sorted ``bins`` in raw value space (paper §3).

    With b_i ≤ x < b_{i+1}:  w_i = (b_{i+1} − x) / (b_{i+1} − b_i),  w_{i+1} = 1 − w_i,
    all other weights 0, so Σ_k w_k = 1 and Σ_k w_k b_k = x for x inside [b_1, b_K].
    A target outside the range puts all its mass on the nearest end bin; a NaN target gives NaN.

    Args:
        x: (...) targets.
        bins: (K,) sorted bin locations.
    Returns:
        (..., K) weights.
    """
    below, above, frac_above = twohot_parts(x, bins)
    num = bins.shape[0]
    weights = F.one_hot(below, num).to(frac_above.dtype) * (1.0 - frac_above).unsqueeze(-1)
    weights = weights + F.one_hot(above, num).to(frac_above.dtype) * frac_above.unsqueeze(-1)
    return weights.masked_fill(torch.isnan(frac_above).unsqueeze(-1), float("nan"))


class TwoHot:
    r"""Categorical over the symexp bins, read as a scalar prediction (paper §3).

    mean = Σ_k softmax(l)_k · b_k, with mirrored bins added pairwise (``mean``).
    log_prob(y) = Σ_k twohot(y)_k · log softmax(l)_k.

    Args:
        logits: (..., K) logits; computed in float32 whatever the autocast dtype.
        bins: (K,) bin locations from ``symexp_bins``.
    """

    def __init__(self, logits: torch.Tensor, bins: torch.Tensor):
        self.logits = logits.float()
        self.bins = bins
        self._log_probs = None  # log softmax, computed once however many targets are scored

    def mean(self) -> torch.Tensor:
        r"""(...) expected value Σ_k p_k b_k in raw space, with the mirrored bins paired first.

        The bins are symmetric (b_{m−j} = −b_{m+j} around the centre bin m), so the sum is taken
        as p_m b_m + Σ_j (p_{m−j} b_{m−j} + p_{m+j} b_{m+j}), pairing the mirrored bins as the
        official code does (docs/deviations.md): each pair cancels to its small difference before
        anything is added to it, so broad (near-uniform) distributions keep their small mean,
        which summing each half first would lose between two large half-sums.
        """
        probs = self.logits.softmax(-1)
        mid = (self.bins.shape[0] - 1) // 2
        weighted = probs * self.bins  # (..., K)
        lower = weighted[..., :mid].flip(-1)  # b_{m−1}, b_{m−2}, … outwards
        upper = weighted[..., mid + 1:]  # b_{m+1}, b_{m+2}, … outwards
        return (lower + upper).sum(-1) + weighted[..., mid]

    def log_prob(self, target: torch.Tensor) -> torch.Tensor:
        r"""(...) log-likelihood of raw-space targets (no symlog: the bins are already raw).

        Σ_k twohot(y)_k log p_k has two non-zero terms, (1 − f) log p_i + f log p_{i+1}: they
        are gathered rather than summed over all K bins of a dense two-hot tensor.
        """
        if self._log_probs is None:
            self._log_probs = self.logits.log_softmax(-1)
        below, above, frac_above = twohot_parts(target, self.bins)
        log_below = self._log_probs.gather(-1, below.unsqueeze(-1)).squeeze(-1)
        log_above = self._log_probs.gather(-1, above.unsqueeze(-1)).squeeze(-1)
        return (1.0 - frac_above) * log_below + frac_above * log_above


class OneHotCategorical:
    r"""Categorical with a uniform mixture, sampled straight-through (paper §2).

    p = (1 − u) · softmax(l) + u / K with u = ``unimix`` (0.01);  log p is used as the logits.
    ``sample()`` draws the hard Gumbel-softmax with τ = 1: the forward value is
    one_hot(argmax(log p + g)), g ~ Gumbel(0, 1), an exact sample from p; the backward pass uses
    the gradient of softmax(log p + g) with the same noise.

    Args:
        logits: (..., K) raw logits (the last dimension is the category).
        unimix: uniform mixture weight u.
    """

    def __init__(self, logits: torch.Tensor, unimix: float = 0.01):
        logits = logits.float()
        num = logits.shape[-1]
        probs = logits.softmax(-1)
        if unimix > 0:
            probs = (1.0 - unimix) * probs + unimix / num
        self.probs = probs  # (..., K)
        self.logits = probs.log()  # (..., K) log p

    def sample(self) -> torch.Tensor:
        """(..., K) one-hot sample carrying the straight-through Gumbel-softmax gradient."""
        uniform = torch.rand_like(self.logits).clamp_(1e-20, 1.0)
        noisy = self.logits - torch.log(-torch.log(uniform))  # log p + Gumbel noise
        hard = F.one_hot(noisy.argmax(-1), self.logits.shape[-1]).to(noisy.dtype)
        if not noisy.requires_grad:  # imagination and acting: no gradient to carry
            return hard
        soft = noisy.softmax(-1)
        # Straight-through: forward value `hard`, gradient of `soft` (sg(hard − soft) + soft).
        return hard + soft - soft.detach()

    def mode(self) -> torch.Tensor:
        """(..., K) one-hot of the most likely class."""
        return F.one_hot(self.probs.argmax(-1), self.probs.shape[-1]).to(self.probs.dtype)

    def log_prob(self, onehot: torch.Tensor) -> torch.Tensor:
        """(...) log p of a one-hot value."""
        return (onehot * self.logits).sum(-1)

    def entropy(self) -> torch.Tensor:
        """(...) entropy −Σ_k p_k log p_k of the unimixed probabilities."""
        return -(self.probs * self.logits).sum(-1)


class BoundedNormal:
    r"""Independent normal with a tanh-bounded mean, the continuous actor (paper §3).

    The actor outputs 2A numbers [μ_raw, σ_raw]:
        mean = tanh(μ_raw),   std = (max − min) · σ(σ_raw + 2) + min,  std ∈ [0.1, 1.0].
    Samples are neither clipped nor squashed (the RSSM soft-clips its action input and the
    environment clamps); log_prob and entropy are summed over the A dimensions.

    Args:
        raw: (..., 2A) actor outputs.
    """

    def __init__(self, raw: torch.Tensor, min_std: float = 0.1, max_std: float = 1.0):
        mean_raw, std_raw = raw.float().chunk(2, -1)
        self.mean = torch.tanh(mean_raw)  # (..., A)
        self.std = (max_std - min_std) * torch.sigmoid(std_raw + 2.0) + min_std  # (..., A)

    def sample(self) -> torch.Tensor:
        """(..., A) reparameterised sample (the actor uses it only as a detached REINFORCE action)."""
        return self.mean + self.std * torch.randn_like(self.mean)

    def mode(self) -> torch.Tensor:
        """(..., A) the mean, used for greedy evaluation."""
        return self.mean

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        r"""(...) Σ_a log N(action_a; mean_a, std_a²)."""
        z = (action - self.mean) / self.std
        return (-0.5 * z.square() - self.std.log() - 0.5 * math.log(2 * math.pi)).sum(-1)

    def entropy(self) -> torch.Tensor:
        r"""(...) Σ_a ½ log(2πe·std_a²)."""
        return (self.std.log() + 0.5 * math.log(2 * math.pi * math.e)).sum(-1)
