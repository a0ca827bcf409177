"""Tests of weight_tape.py: a loop's weight gradients formed in one matmul equal autograd's
per-step ones (float64 and bf16 autocast), input-only gradients, and the layers' state after
the block. The RSSM's use of it is checked in test_rssm.py."""

import pytest
import torch
import torch.nn as nn

from networks import BlockLinear, linear
from weight_tape import loop_weight_grads


def _recurrence(dtype=torch.float64, seed=0):
    """A small recurrence that uses every kind of layer the tape handles at every step:
    h_{t+1} = tanh(Block(h_t) + Dense(x_t) + DenseNoBias(h_t)), loss = Σ_t c_t · h_{t+1}."""
    torch.manual_seed(seed)
    layers = nn.ModuleList([BlockLinear(8, 8, 2), linear(5, 8), linear(8, 8, bias=False)]).to(dtype)
    for layer in layers:
        if getattr(layer, "bias", None) is not None:
            nn.init.normal_(layer.bias)  # non-zero, so a lost bias would show
    xs = torch.randn(6, 3, 5, dtype=dtype, requires_grad=True)
    h0 = torch.randn(3, 8, dtype=dtype, requires_grad=True)
    coef = torch.randn(6, 3, 8, dtype=dtype)

    def loss():
        h, total = h0, 0.0
        for x, c in zip(xs, coef):
            h = torch.tanh(layers[0](h) + layers[1](x) + layers[2](h))
            total = total + (c * h.float() if dtype == torch.bfloat16 else c * h).sum()
        return total
    return layers, (xs, h0), loss


def _grads(params, loss):
    for p in params:
        p.grad = None
    value = loss()
    value.backward()
    return value.detach(), [p.grad.clone() for p in params]


def test_loop_weight_grads_equal_autograds_per_step_gradients():
    """The tape computes Σ_t x_tᵀ g_t in one matmul: the same loss and gradients (weights,
    biases and inputs) as plain autograd, which forms each step's term on its own."""
    layers, inputs, loss = _recurrence()
    params = [*layers.parameters(), *inputs]
    plain_value, plain = _grads(params, loss)

    def taped_loss():
        with loop_weight_grads(layers):
            assert all(layer.tape is not None for layer in layers)
            return loss()
    taped_value, taped = _grads(params, taped_loss)
    assert all(layer.tape is None for layer in layers)  # ordinary layers again after the block
    torch.testing.assert_close(taped_value, plain_value, rtol=0, atol=1e-12)
    for a, b in zip(taped, plain):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    assert all(g.abs().sum() > 0 for g in taped)


def test_loop_weight_grads_under_bf16_autocast_match_plain_autocast():
    """Under autocast the weights are cast once on entry; the gradients agree with autocast's
    own to bf16 rounding (the taped sum is rounded once, the per-step one T times)."""
    layers, inputs, loss = _recurrence(torch.float32, seed=1)
    params = [*layers.parameters(), *inputs]

    def run(taped):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            with loop_weight_grads(layers, enabled=taped):
                return loss()
    _, plain = _grads(params, lambda: run(False))
    _, taped = _grads(params, lambda: run(True))
    for a, b in zip(taped, plain):
        assert a.dtype == b.dtype == torch.float32
        torch.testing.assert_close(a, b, rtol=0.05, atol=0.05 * b.abs().max().item())


def test_loop_weight_grads_is_inert_without_grad_and_restores_layers_on_error():
    layers, (xs, h0), _ = _recurrence()
    with torch.no_grad(), loop_weight_grads(layers):
        assert all(layer.tape is None for layer in layers)
    with pytest.raises(RuntimeError, match="boom"):
        with loop_weight_grads(layers):
            raise RuntimeError("boom")
    assert all(layer.tape is None for layer in layers)


def test_loop_weight_grads_input_only_gradient():
    """torch.autograd.grad for the inputs alone (no weight gradient requested) is unchanged."""
    layers, inputs, loss = _recurrence(seed=2)
    plain = torch.autograd.grad(loss(), inputs)
    with loop_weight_grads(layers):
        value = loss()
    taped = torch.autograd.grad(value, inputs)
    for a, b in zip(taped, plain):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
