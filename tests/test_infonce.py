"""Tests of baselines/infonce.py against the InfoNCE cross-entropy written out with loops."""

import math

import torch

from baselines.infonce import infonce_loss


def naive_infonce(projected, embed):
    """−(1/N) Σ_n [ℓ_nn − log Σ_m exp ℓ_nm], ℓ_nm = Σ_i y1_ni y2_mi, by loops (float64)."""
    y1, y2 = projected.double().tolist(), embed.double().tolist()
    num, size = len(y1), len(y1[0])
    total, correct = 0.0, 0
    for n in range(num):
        logits = [sum(y1[n][i] * y2[m][i] for i in range(size)) for m in range(num)]
        top = max(logits)
        log_norm = top + math.log(sum(math.exp(value - top) for value in logits))
        total += -(logits[n] - log_norm)
        correct += int(max(range(num), key=lambda m: logits[m]) == n)
    return total / num, correct / num


def pair(num=12, size=5, seed=0, scale=1.0):
    gen = torch.Generator().manual_seed(seed)
    embed = torch.randn(num, size, generator=gen) * scale
    projected = 0.8 * embed + 0.5 * torch.randn(num, size, generator=gen) * scale
    return projected, embed


def test_matches_written_out_cross_entropy():
    projected, embed = pair()
    loss, metrics = infonce_loss(projected, embed)
    expected, accuracy = naive_infonce(projected, embed)
    assert abs(loss.item() - expected) < 1e-5
    assert abs(metrics["accuracy"].item() - accuracy) < 1e-6
    assert 0 < accuracy < 1  # the example has both right and wrong rows


def test_large_logits_stay_finite():
    """No temperature and no normalisation: logits of several hundred must not overflow."""
    projected, embed = pair(num=8, size=6, seed=1, scale=12.0)
    loss, _ = infonce_loss(projected, embed)
    expected, _ = naive_infonce(projected, embed)
    assert torch.isfinite(loss) and abs(loss.item() - expected) < 1e-3 * max(1.0, expected)
    assert (projected @ embed.T).abs().max() > 200


def test_embedding_side_gets_no_gradient():
    projected, embed = pair()
    projected.requires_grad_(True)
    embed.requires_grad_(True)
    loss, metrics = infonce_loss(projected, embed)
    loss.backward()
    assert embed.grad is None
    assert projected.grad is not None and projected.grad.abs().sum() > 0
    assert all(not value.requires_grad for value in metrics.values())


def test_gradient_matches_softmax_formula():
    r"""∂L/∂y1_n = (1/N) Σ_m (softmax_m(ℓ_n) − [m = n]) y2_m, by loops (the row-max shift adds nothing)."""
    projected, embed = pair(num=6, size=4, seed=2)
    projected = projected.double().requires_grad_(True)
    embed = embed.double()
    loss, _ = infonce_loss(projected, embed)
    loss.backward()
    num = projected.shape[0]
    expected = torch.zeros_like(projected)
    for n in range(num):
        logits = [float(projected[n].detach() @ embed[m]) for m in range(num)]
        norm = sum(math.exp(v) for v in logits)
        for m in range(num):
            expected[n] += (math.exp(logits[m]) / norm - (m == n)) * embed[m] / num
    torch.testing.assert_close(projected.grad, expected.to(projected.grad.dtype), rtol=1e-4, atol=1e-6)


def test_perfect_alignment_gives_full_accuracy():
    embed = torch.eye(5) * 20.0
    loss, metrics = infonce_loss(embed.clone(), embed)
    assert metrics["accuracy"].item() == 1.0 and metrics["positive_logit"].item() == 0.0
    assert loss.item() < 1e-6
