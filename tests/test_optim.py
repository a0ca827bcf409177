"""Tests of optim.py: LaProp against its equations in a Python loop, the warm-up, and AGC. (The fast
LaProp, fast/laprop.py, is tested against this plain one in test_fast.py and test_fast_laprop.py.)"""

import math

import pytest
import torch

from optim import LaProp, clip_grad_agc_, warmup_lr


def make_params(seed=0):
    gen = torch.Generator().manual_seed(seed)
    return [torch.nn.Parameter(torch.randn(3, 4, generator=gen)), torch.nn.Parameter(torch.randn(5, generator=gen))]


def grad_sequence(steps, seed=1):
    gen = torch.Generator().manual_seed(seed)
    return [[torch.randn(3, 4, generator=gen) * (t + 1), torch.randn(5, generator=gen) * 0.1] for t in range(steps)]


def naive_laprop(theta, grads, lrs, beta1=0.9, beta2=0.999, eps=1e-20):
    """LaProp's equations element by element in float64 Python."""
    theta = [p.detach().double().flatten().tolist() for p in theta]
    m = [[0.0] * len(p) for p in theta]
    v = [[0.0] * len(p) for p in theta]
    lr_sum = 0.0
    for t, (step_grads, lr) in enumerate(zip(grads, lrs), start=1):
        lr_sum = beta1 * lr_sum + (1 - beta1) * lr  # L_t
        for i, g_tensor in enumerate(step_grads):
            g_list = g_tensor.double().flatten().tolist()
            for j, g in enumerate(g_list):
                v[i][j] = beta2 * v[i][j] + (1 - beta2) * g * g
                normed = g / (math.sqrt(v[i][j] / (1 - beta2 ** t)) + eps)
                m[i][j] = beta1 * m[i][j] + (1 - beta1) * lr * normed
                theta[i][j] -= lr / lr_sum * m[i][j]
    return theta


def run_laprop(params, grads, lrs, **kwargs):
    opt = LaProp(params, lr=lrs[0], **kwargs)
    for step_grads, lr in zip(grads, lrs):
        for p, g in zip(params, step_grads):
            p.grad = g.clone()
        for group in opt.param_groups:
            group["lr"] = lr
        opt.step()
    return opt


def test_laprop_matches_the_equations_loop_with_varying_lr():
    params = make_params()
    initial = [p.detach().clone() for p in params]
    grads = grad_sequence(6)
    lrs = [1e-2, 3e-2, 2e-2, 5e-3, 1e-2, 4e-2]
    run_laprop(params, grads, lrs)
    expected = naive_laprop(initial, grads, lrs)
    for p, p0, e in zip(params, initial, expected):
        torch.testing.assert_close(p.detach().double().flatten(), torch.tensor(e, dtype=torch.float64),
                                   rtol=1e-5, atol=1e-6)
        assert not torch.allclose(p.detach(), p0)


def test_laprop_constant_lr_reduces_to_momentum_of_normalized_grads_over_bias_correction():
    params = make_params(2)
    initial = [p.detach().double().clone() for p in params]
    grads = grad_sequence(5, seed=3)
    lr, beta1, beta2 = 1e-2, 0.9, 0.999
    run_laprop(params, grads, [lr] * 5)
    theta = [p.clone() for p in initial]
    m_bar = [torch.zeros_like(p) for p in initial]
    v = [torch.zeros_like(p) for p in initial]
    for t, step_grads in enumerate(grads, start=1):
        for i, g in enumerate(step_grads):
            g = g.double()
            v[i] = beta2 * v[i] + (1 - beta2) * g * g
            m_bar[i] = beta1 * m_bar[i] + (1 - beta1) * g / (torch.sqrt(v[i] / (1 - beta2 ** t)) + 1e-20)
            theta[i] = theta[i] - lr * m_bar[i] / (1 - beta1 ** t)
    for p, e in zip(params, theta):
        torch.testing.assert_close(p.detach().double(), e, rtol=1e-5, atol=1e-6)


def test_laprop_first_step_is_lr_times_sign():
    """Step 1: n = g/|g|, m = (1−β₁)ηn, L = (1−β₁)η, so θ moves by exactly −η·sign(g)."""
    params = make_params(4)
    initial = [p.detach().clone() for p in params]
    grads = grad_sequence(1, seed=5)
    run_laprop(params, grads, [0.1])
    for p, p0, g in zip(params, initial, grads[0]):
        torch.testing.assert_close(p.detach(), p0 - 0.1 * torch.sign(g))


def test_laprop_defaults_and_no_weight_decay():
    opt = LaProp(make_params())
    group = opt.param_groups[0]
    assert group["lr"] == 4e-5 and group["betas"] == (0.9, 0.999) and group["eps"] == 1e-20
    assert "weight_decay" not in group
    # a zero gradient leaves the weights where they are (no decay)
    params = make_params()
    before = [p.detach().clone() for p in params]
    opt = LaProp(params, lr=0.1)
    for p in params:
        p.grad = torch.zeros_like(p)
    opt.step()
    for p, b in zip(params, before):
        assert torch.equal(p.detach(), b)


def test_warmup_lr():
    assert warmup_lr(0) == pytest.approx(4e-8, rel=1e-12)
    assert warmup_lr(499) == pytest.approx(2e-5, rel=1e-12)
    assert warmup_lr(999) == pytest.approx(4e-5, rel=1e-12)
    assert warmup_lr(1000) == warmup_lr(10 ** 6) == pytest.approx(4e-5, rel=1e-12)


def test_agc_exact_ratio_per_tensor_and_returns_preclip_norms():
    big = torch.nn.Parameter(torch.full((4, 4), 0.5))  # ‖θ‖ = 2
    small = torch.nn.Parameter(torch.full((3,), 2.0))  # ‖θ‖ ≈ 3.46
    tiny = torch.nn.Parameter(torch.full((2,), 1e-6))  # ‖θ‖ < 1e-3: pmin applies
    no_grad = torch.nn.Parameter(torch.ones(2))
    gen = torch.Generator().manual_seed(0)
    big.grad = torch.randn(4, 4, generator=gen) * 5  # ‖g‖ ≫ 0.3·2
    small.grad = torch.randn(3, generator=gen) * 0.01  # ‖g‖ ≪ 0.3·3.46: untouched
    tiny.grad = torch.tensor([3e-4, -4e-4])  # ‖g‖ = 5e-4 > 0.3·1e-3
    grads = [big.grad.clone(), small.grad.clone(), tiny.grad.clone()]
    norms = clip_grad_agc_([big, small, tiny, no_grad], clip=0.3, pmin=1e-3)
    expected_norms = [g.norm().item() for g in grads]
    torch.testing.assert_close(norms, torch.tensor(expected_norms))
    for param, g in zip([big, small, tiny], grads):
        limit = 0.3 * max(param.detach().norm().item(), 1e-3)
        factor = min(1.0, limit / g.norm().item())
        torch.testing.assert_close(param.grad, g * factor)
    assert torch.equal(small.grad, grads[1]), "an unclipped tensor is unchanged"
    assert big.grad.norm().item() == pytest.approx(0.3 * 2.0, rel=1e-5)
    assert tiny.grad.norm().item() == pytest.approx(0.3 * 1e-3, rel=1e-5)
    assert no_grad.grad is None
