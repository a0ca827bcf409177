"""Tests of r2_loss.py against the Barlow-Twins formula of paper §2 written with explicit loops."""

import math

import pytest
import torch

from r2_loss import cross_correlation, effective_rank, redundancy_reduction_loss


def naive_cross_correlation(z, e):
    """C_ij = Σ_n ẑ_ni ê_nj / N with ẑ = (z − mean)/(unbiased std + 1e-8), by loops over i, j."""
    z, e = z.double().tolist(), e.double().tolist()
    num, size = len(z), len(z[0])

    def standardize(x):
        cols = []
        for i in range(size):
            col = [x[n][i] for n in range(num)]
            mean = sum(col) / num
            std = math.sqrt(sum((v - mean) ** 2 for v in col) / (num - 1))
            cols.append([(v - mean) / (std + 1e-8) for v in col])
        return cols  # cols[i][n]

    zc, ec = standardize(z), standardize(e)
    corr = [[sum(zc[i][n] * ec[j][n] for n in range(num)) / num for j in range(size)] for i in range(size)]
    return torch.tensor(corr, dtype=torch.float64)


def naive_loss(corr, lambd):
    size = corr.shape[0]
    on = sum((1 - corr[i, i].item()) ** 2 for i in range(size))
    off = sum(corr[i, j].item() ** 2 for i in range(size) for j in range(size) if i != j)
    return on + lambd * off, on, off


def correlated_pair(num=40, size=6, seed=0):
    gen = torch.Generator().manual_seed(seed)
    e = torch.randn(num, size, generator=gen) * torch.linspace(0.5, 3, size) + 2.0
    z = 0.7 * e @ torch.randn(size, size, generator=gen) * 0.3 + 0.6 * e + torch.randn(num, size, generator=gen)
    return z, e


def test_cross_correlation_matches_loops():
    z, e = correlated_pair()
    torch.testing.assert_close(cross_correlation(z, e).double(), naive_cross_correlation(z, e), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("lambd", [5e-4, 0.3])
def test_loss_matches_formula(lambd):
    z, e = correlated_pair(seed=1)
    corr = naive_cross_correlation(z, e)
    expected, _, _ = naive_loss(corr, lambd)
    loss, _ = redundancy_reduction_loss(z, e, lambd)
    assert loss.item() == pytest.approx(expected, rel=1e-5)


def test_default_lambda_is_5e_4():
    z, e = correlated_pair(seed=2)
    expected, _, _ = naive_loss(naive_cross_correlation(z, e), 5e-4)
    assert redundancy_reduction_loss(z, e)[0].item() == pytest.approx(expected, rel=1e-5)


def test_no_gradient_reaches_the_embedding_side():
    z, e = correlated_pair(seed=3)
    z.requires_grad_(True)
    e.requires_grad_(True)
    loss, _ = redundancy_reduction_loss(z, e)
    loss.backward()
    assert e.grad is None or torch.count_nonzero(e.grad) == 0
    assert z.grad is not None and z.grad.abs().sum() > 0


def test_metrics_match_the_correlation_matrix():
    z, e = correlated_pair(num=50, size=5, seed=4)
    corr = naive_cross_correlation(z, e)
    _, metrics = redundancy_reduction_loss(z, e)
    size = corr.shape[0]
    assert metrics["diag_mean"].item() == pytest.approx(sum(corr[i, i].item() for i in range(size)) / size, abs=1e-5)
    _, _, off = naive_loss(corr, 0)
    assert metrics["offdiag_sq"].item() == pytest.approx(off / (size * size - size), rel=1e-4)
    assert "effective_rank" not in metrics
    assert all(not value.requires_grad for value in metrics.values())


def test_identical_views_give_diagonal_n_minus_1_over_n():
    """C = ẑᵀẑ/N with the unbiased std: the diagonal is (N − 1)/N, as the docstring says."""
    _, e = correlated_pair(num=20, size=4, seed=5)
    corr = cross_correlation(e * 3 + 1, e)
    torch.testing.assert_close(torch.diagonal(corr), torch.full((4,), 19 / 20), rtol=0, atol=1e-5)


def test_effective_rank_one_for_rank_one_and_full_for_whitened():
    torch.manual_seed(6)
    num, size = 256, 16
    direction = torch.randn(size)
    rank_one = torch.randn(num, 1) * direction + 5.0 + 1e-6 * torch.randn(num, size)
    assert effective_rank(rank_one).item() == pytest.approx(1.0, abs=0.05)

    centred = torch.randn(num, size)
    centred = centred - centred.mean(0)
    whitened, _ = torch.linalg.qr(centred)  # orthonormal, zero-mean columns: equal singular values
    assert effective_rank(whitened * 3.0).item() == pytest.approx(size, rel=1e-3)


def test_fewer_than_two_samples_fail():
    with pytest.raises((AssertionError, ValueError)):
        redundancy_reduction_loss(torch.randn(1, 4), torch.randn(1, 4))
    with pytest.raises((AssertionError, ValueError)):
        cross_correlation(torch.randn(1, 4), torch.randn(1, 4))


def test_loss_is_float32_under_bfloat16_autocast():
    """On a well-predicted batch (z ≈ e, so C_ii ≈ 1 where bfloat16 resolves only 2^-8) the
    loss under torch.autocast(cpu, bfloat16) agrees with a float64 evaluation to 1e-4."""
    torch.manual_seed(0)
    e = torch.randn(512, 256)
    z = (e + 0.05 * torch.randn(512, 256)).requires_grad_()
    reference, _ = redundancy_reduction_loss(z.detach().double(), e.double())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, _ = redundancy_reduction_loss(z @ torch.eye(256), e)  # z in bf16, as a projector gives it
    assert loss.dtype == torch.float32
    assert abs(loss.item() - reference.item()) <= 1e-4 * reference.item()
