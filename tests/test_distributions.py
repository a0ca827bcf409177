"""Tests of distributions.py against hand-written formulas and the properties paper §2 state."""

import math

import pytest
import torch
import torch.nn.functional as F

from distributions import BoundedNormal, OneHotCategorical, TwoHot, symexp, symexp_bins, symlog, twohot


# ----------------------------------------------------------------------------- symlog / symexp
def test_symlog_matches_formula_and_symexp_inverts_it_including_large_values():
    x = torch.tensor([-1e15, -4.85e8, -1234.5, -1.0, -1e-6, 0.0, 1e-6, 0.5, 3.0, 1e5, 4.85e8, 1e15],
                     dtype=torch.float64)
    expected = torch.tensor([math.copysign(math.log1p(abs(v)), v) for v in x.tolist()], dtype=torch.float64)
    torch.testing.assert_close(symlog(x), expected, rtol=1e-12, atol=0)
    torch.testing.assert_close(symexp(symlog(x)), x, rtol=1e-10, atol=1e-15)
    y = torch.linspace(-20, 20, 401, dtype=torch.float64)
    torch.testing.assert_close(symlog(symexp(y)), y, rtol=1e-12, atol=1e-12)
    # float32 round trip of a large value stays within float32 precision
    big = torch.tensor([3e8, -3e8])
    torch.testing.assert_close(symexp(symlog(big)), big, rtol=1e-5, atol=0)
    assert symlog(torch.tensor(0.0)) == 0 and symexp(torch.tensor(0.0)) == 0


# ----------------------------------------------------------------------------------- bins
def test_symexp_bins_sorted_symmetric_zero_centre_ends_and_spacing():
    bins = symexp_bins(255)
    assert bins.shape == (255,) and bins.dtype == torch.float32
    assert (bins[1:] > bins[:-1]).all(), "strictly increasing"
    assert torch.equal(bins, -bins.flip(0)), "exactly symmetric"
    assert bins[127].item() == 0.0, "centre bin exactly 0"
    end = math.exp(20) - 1
    assert bins[-1].item() == pytest.approx(end, rel=1e-6)
    assert bins[0].item() == pytest.approx(-end, rel=1e-6)
    spacing = torch.diff(symlog(bins.double()))
    torch.testing.assert_close(spacing, torch.full_like(spacing, 20 / 127), rtol=0, atol=1e-5)


# ---------------------------------------------------------------------------------- twohot
def naive_twohot(x: float, bins: list) -> list:
    """Loop over the bins: the largest b_i ≤ x and the next one, linear weights in raw units."""
    weights = [0.0] * len(bins)
    if x <= bins[0]:
        weights[0] = 1.0
        return weights
    if x >= bins[-1]:
        weights[-1] = 1.0
        return weights
    for i in range(len(bins) - 1):
        if bins[i] <= x < bins[i + 1]:
            weights[i] = (bins[i + 1] - x) / (bins[i + 1] - bins[i])
            weights[i + 1] = (x - bins[i]) / (bins[i + 1] - bins[i])
            return weights
    raise AssertionError("unreachable")


def test_twohot_weights_against_loop_and_properties():
    torch.manual_seed(0)
    bins = symexp_bins(255).double()
    x = torch.cat([symexp(torch.empty(200, dtype=torch.float64).uniform_(-19.9, 19.9)),
                   torch.tensor([0.0, 1.0, -1.0, 0.3, -7.25, 123.0], dtype=torch.float64),
                   bins[[1, 50, 127, 200, 253]]])  # exactly on a bin
    weights = twohot(x, bins)
    assert weights.shape == (x.shape[0], 255)
    expected = torch.tensor([naive_twohot(v, bins.tolist()) for v in x.tolist()], dtype=torch.float64)
    torch.testing.assert_close(weights, expected, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(weights.sum(-1), torch.ones(x.shape[0], dtype=torch.float64))
    assert (weights >= 0).all()
    for row in weights:
        nonzero = torch.nonzero(row).flatten()
        assert 1 <= len(nonzero) <= 2
        if len(nonzero) == 2:
            assert nonzero[1] - nonzero[0] == 1, "the two bins are adjacent"
    # expectation reproduces x inside the range (relative tolerance: the bins span 1e8)
    torch.testing.assert_close((weights * bins).sum(-1), x, rtol=1e-9, atol=1e-9)


def test_twohot_float32_expectation_and_batch_shape():
    torch.manual_seed(1)
    bins = symexp_bins(255)
    x = symexp(torch.empty(3, 7).uniform_(-15, 15))
    weights = twohot(x, bins)
    assert weights.shape == (3, 7, 255)
    torch.testing.assert_close((weights.double() * bins.double()).sum(-1), x.double(), rtol=1e-5, atol=1e-5)


def test_twohot_out_of_range_all_mass_on_end_bin_and_nan_stays_nan():
    bins = symexp_bins(255)
    weights = twohot(torch.tensor([1e10, -1e10, float("inf"), -float("inf")]), bins)
    assert weights[0, -1] == 1 and weights[0, :-1].abs().sum() == 0
    assert weights[1, 0] == 1 and weights[1, 1:].abs().sum() == 0
    assert weights[2, -1] == 1 and weights[3, 0] == 1
    # A NaN target must not be silently mapped onto a bin (the agent's NaN guard relies on it).
    assert torch.isnan(twohot(torch.tensor([float("nan")]), bins)).all()


# ---------------------------------------------------------------------------------- TwoHot
def test_twohot_mean_exactly_zero_for_uniform_logits():
    bins = symexp_bins(255)
    mean = TwoHot(torch.zeros(4, 3, 255), bins).mean()
    assert mean.shape == (4, 3)
    assert (mean == 0).all(), mean


def test_twohot_mean_keeps_a_small_value_on_a_broad_distribution():
    """Uniform logits but one bin next to the centre slightly raised: the mean is tiny
    (~1e-7) and must survive (summing each half of the bins first rounds it to 0); against
    a float64 evaluation of Σ_k p_k b_k from the same float32 probabilities."""
    bins = symexp_bins(255)
    logits = torch.zeros(3, 255)
    logits[0, 128], logits[1, 126], logits[2, 200] = 1e-4, 3e-4, 1e-5
    probs = logits.softmax(-1)
    reference = (probs.double() * bins.double()).sum(-1)
    mean = TwoHot(logits, bins).mean()
    assert (reference[:2].abs() < 1e-6).all() and (reference[:2].abs() > 1e-8).all()
    torch.testing.assert_close(mean.double(), reference, rtol=2e-2, atol=0)  # summing halves first gives 0


def test_twohot_mean_against_float64_on_near_uniform_and_peaked_logits():
    """Σ_k p_k b_k with the mirrored bins paired: close to float64 on broad distributions
    (whose half-sums are ~1e6 and lose everything below ~0.25 in float32) and peaked ones."""
    bins = symexp_bins(255)
    torch.manual_seed(0)
    broad = torch.randn(64, 255) * 1e-6
    peaked = torch.randn(64, 255) * 0.1
    peaked[torch.arange(64), torch.randint(0, 255, (64,))] += 30.0
    for logits, atol, rtol in ((broad, 1.0, 0.0), (peaked, 1e-3, 1e-5)):
        probs = logits.softmax(-1)
        reference = (probs.double() * bins.double()).sum(-1)
        torch.testing.assert_close(TwoHot(logits, bins).mean().double(), reference, rtol=rtol, atol=atol)


def test_twohot_mean_and_log_prob_match_formula():
    torch.manual_seed(2)
    bins = symexp_bins(255)
    logits = torch.randn(5, 255) * 3
    dist = TwoHot(logits, bins)
    probs = logits.double().softmax(-1)
    torch.testing.assert_close(dist.mean().double(), (probs * bins.double()).sum(-1), rtol=1e-5, atol=1e-4)
    target = torch.tensor([0.0, 2.5, -40.0, 1e3, 1e12])
    log_softmax = logits.double() - torch.logsumexp(logits.double(), -1, keepdim=True)
    expected = torch.stack([
        sum(w * log_softmax[n, k] for k, w in enumerate(naive_twohot(target[n].item(), bins.double().tolist())) if w)
        for n in range(5)])
    torch.testing.assert_close(dist.log_prob(target).double(), expected, rtol=1e-5, atol=1e-5)


def test_twohot_log_prob_equals_dense_sum_values_gradients_and_nan():
    """The gathered log-likelihood is Σ_k twohot(y)_k log softmax(l)_k: values and logit
    gradients agree, and a NaN target gives a NaN loss (the NaN guard relies on it)."""
    torch.manual_seed(3)
    bins = symexp_bins(255)
    logits = (torch.randn(6, 4, 255) * 2).requires_grad_()
    target = torch.randn(6, 4) * 50
    target[0, 0], target[1, 1], target[2, 2] = 1e9, -1e9, bins[7]  # both ends and exactly on a bin
    ours = TwoHot(logits, bins).log_prob(target)
    dense = (twohot(target, bins) * logits.log_softmax(-1)).sum(-1)
    torch.testing.assert_close(ours, dense)
    cotangent = torch.randn_like(ours)
    torch.testing.assert_close(torch.autograd.grad(ours, logits, cotangent)[0],
                               torch.autograd.grad(dense, logits, cotangent)[0])
    assert torch.isnan(TwoHot(logits, bins).log_prob(torch.tensor(float("nan")).expand(6, 4))).all()


# ------------------------------------------------------------------------ OneHotCategorical
def test_onehot_unimix_probs_logits_entropy_mode():
    torch.manual_seed(3)
    logits = torch.randn(2, 6, 5) * 4
    dist = OneHotCategorical(logits, unimix=0.01)
    probs = 0.99 * torch.exp(logits) / torch.exp(logits).sum(-1, keepdim=True) + 0.01 / 5
    torch.testing.assert_close(dist.probs, probs)
    torch.testing.assert_close(dist.logits, probs.log())
    torch.testing.assert_close(dist.entropy(), -(probs * probs.log()).sum(-1))
    assert torch.equal(dist.mode(), F.one_hot(probs.argmax(-1), 5).float())
    onehot = F.one_hot(torch.randint(0, 5, (2, 6)), 5).float()
    torch.testing.assert_close(dist.log_prob(onehot), (onehot * probs.log()).sum(-1))
    # no unimix: plain softmax
    torch.testing.assert_close(OneHotCategorical(logits, unimix=0.0).probs, logits.softmax(-1))


def test_onehot_sample_is_hard_forward_and_straight_through_gumbel_softmax_backward():
    torch.manual_seed(4)
    base = torch.randn(3, 4, 5)
    upstream = torch.randn(3, 4, 5)

    logits = base.clone().requires_grad_(True)
    torch.manual_seed(123)
    sample = OneHotCategorical(logits).sample()
    (sample * upstream).sum().backward()

    ref_logits = base.clone().requires_grad_(True)
    log_p = (0.99 * ref_logits.softmax(-1) + 0.01 / 5).log()
    torch.manual_seed(123)
    uniform = torch.rand_like(log_p).clamp(1e-20, 1.0)
    noisy = log_p - torch.log(-torch.log(uniform))
    (noisy.softmax(-1) * upstream).sum().backward()

    # forward: one-hot at argmax(log p + g) (up to the float rounding of hard + soft − sg(soft))
    torch.testing.assert_close(sample.detach(), F.one_hot(noisy.argmax(-1), 5).float(), rtol=0, atol=1e-6)
    # backward: the gradient of softmax(log p + g) with the same noise
    torch.testing.assert_close(logits.grad, ref_logits.grad)


def test_onehot_sample_frequencies_match_probs():
    torch.manual_seed(5)
    logits = torch.tensor([2.0, 0.0, -1.0, 1.0, -5.0])
    dist = OneHotCategorical(logits.expand(20000, 5))
    freq = dist.sample().mean(0)
    torch.testing.assert_close(freq, dist.probs[0], rtol=0, atol=0.015)


# ----------------------------------------------------------------------------- BoundedNormal
def test_bounded_normal_mean_std_bounds_and_init_std():
    raw = torch.tensor([[0.0, 0.0, 0.0, 0.0], [3.0, -100.0, 100.0, -100.0]])  # A = 2
    dist = BoundedNormal(raw)
    torch.testing.assert_close(dist.mean, torch.tanh(raw[:, :2]))
    torch.testing.assert_close(dist.mode(), torch.tanh(raw[:, :2]))
    expected_std = 0.9 / (1 + math.exp(-2.0)) + 0.1
    assert expected_std == pytest.approx(0.893, abs=1e-3)
    torch.testing.assert_close(dist.std[0], torch.full((2,), expected_std))
    torch.testing.assert_close(dist.std[1], torch.tensor([1.0, 0.1]))
    wide = BoundedNormal(torch.randn(1000, 6) * 20)
    assert (wide.std >= 0.1).all() and (wide.std <= 1.0).all()


def test_bounded_normal_log_prob_entropy_vs_torch_normal():
    torch.manual_seed(6)
    raw = torch.randn(7, 6)
    dist = BoundedNormal(raw)
    reference = torch.distributions.Normal(torch.tanh(raw[:, :3]), 0.9 * torch.sigmoid(raw[:, 3:] + 2) + 0.1)
    action = torch.randn(7, 3) * 2
    torch.testing.assert_close(dist.log_prob(action), reference.log_prob(action).sum(-1))
    torch.testing.assert_close(dist.entropy(), reference.entropy().sum(-1))


def test_bounded_normal_samples_are_not_clipped():
    torch.manual_seed(7)
    raw = torch.cat([torch.full((50000, 1), 2.0), torch.full((50000, 1), 10.0)], -1)  # mean ≈ 0.96, std ≈ 1
    sample = BoundedNormal(raw).sample()
    assert (sample.abs() > 1).float().mean() > 0.3
    assert sample.mean().item() == pytest.approx(math.tanh(2.0), abs=0.03)
    assert sample.std().item() == pytest.approx(0.9 * torch.sigmoid(torch.tensor(12.0)).item() + 0.1, abs=0.03)
