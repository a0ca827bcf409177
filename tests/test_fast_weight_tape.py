"""Tests of fast/weight_tape.py: a loop's weight gradients formed in one matmul equal autograd's
per-step ones (float64 and bf16 autocast), input-only gradients, the layers' state after the
block, and the fast ``RSSM.observe`` against the plain loop (and stepping aside under compile)."""

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

import fast
from fast.weight_tape import compiled, loop_weight_grads
from networks import BlockLinear, linear
from rssm import RSSM


def is_taped(layer) -> bool:
    """Whether the layer's matmul goes through a tape (its forward is replaced on the instance)."""
    return "forward" in vars(layer)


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
            assert all(is_taped(layer) for layer in layers)
            return loss()
    taped_value, taped = _grads(params, taped_loss)
    assert not any(is_taped(layer) for layer in layers)  # ordinary layers again after the block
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
        assert not any(is_taped(layer) for layer in layers)
    with pytest.raises(RuntimeError, match="boom"):
        with loop_weight_grads(layers):
            raise RuntimeError("boom")
    assert not any(is_taped(layer) for layer in layers)


def test_loop_weight_grads_input_only_gradient():
    """torch.autograd.grad for the inputs alone (no weight gradient requested) is unchanged."""
    layers, inputs, loss = _recurrence(seed=2)
    plain = torch.autograd.grad(loss(), inputs)
    with loop_weight_grads(layers):
        value = loss()
    taped = torch.autograd.grad(value, inputs)
    for a, b in zip(taped, plain):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------- RSSM.observe
SIZES = dict(embed_size=10, action_dim=3, deter=16, hidden=8, stoch=4, classes=5, blocks=4)


def test_observe_batched_weight_gradients_equal_per_step_autograd():
    """The fast ``observe`` sums each loop layer's weight gradient over T in one matmul
    (WeightTape): the same posteriors and the same gradient for every parameter and the
    embeddings as the plain loop's per-step autograd, with episode starts inside the sequence
    (float64)."""
    torch.manual_seed(11)
    rssm = RSSM(**SIZES).double()
    batch, time = 3, 6
    embed = torch.randn(batch, time, 10, dtype=torch.float64, requires_grad=True)
    prev_action = torch.randn(batch, time, 3, dtype=torch.float64)
    is_first = torch.zeros(batch, time, dtype=torch.bool)
    is_first[0, 0] = is_first[1, 3] = True
    stoch0 = F.one_hot(torch.randint(0, 5, (batch, 4)), 5).double()
    deter0 = torch.randn(batch, 16, dtype=torch.float64)
    coef = {name: torch.randn(batch, time, *shape, dtype=torch.float64)
            for name, shape in (("stoch", (4, 5)), ("deter", (16,)), ("post_logits", (4, 5)), ("prior_logits", (4, 5)))}
    params = [*rssm.parameters(), embed]
    seen = []
    rssm.gru_in.register_forward_pre_hook(lambda module, args: seen.append(is_taped(module)))

    def run(fast_forms):
        for p in params:
            p.grad = None
        torch.manual_seed(3)  # the same Gumbel noise in both runs
        with fast.applied_to(rssm, fast_forms):
            out = rssm.observe(stoch0, deter0, prev_action, embed, is_first)
        sum((coef[name] * out[name]).sum() for name in coef).backward()
        return out, [p.grad.clone() for p in params]

    out_plain, plain = run(False)
    out_taped, taped_grads = run(True)
    assert seen == [False] * time + [True] * time  # the second run really went through the tape
    for name in coef:
        torch.testing.assert_close(out_taped[name], out_plain[name], rtol=0, atol=1e-12)
    for a, b in zip(taped_grads, plain):  # gradients reach 1e5 here: a relative bound too (float64 rounding)
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-10)
    weights = [rssm.gru_in.weight, rssm.gru_out.weight, rssm.in_stoch[0].weight]
    assert all(w.grad.abs().sum() > 0 for w in weights)
    assert not any(is_taped(m) for m in rssm.modules())


def test_compiled_sees_a_compiled_step_or_a_compiled_layer():
    """``Agent.compile_steps`` puts a compiled ``core`` on the instance; ``module.compile()``
    compiles a layer in place: either way the loop is compiled. (torch.compile is lazy: nothing
    is compiled here.)"""
    rssm = RSSM(**SIZES)
    assert not compiled(rssm)
    rssm.core = torch.compile(rssm.core)
    assert compiled(rssm)
    other = RSSM(**SIZES)
    other.posterior_net.compile()
    assert compiled(other)


def test_observe_leaves_the_layers_alone_when_the_step_is_replaced():
    """With a step method replaced on the instance (here an eager stand-in for the compiled one)
    the fast ``observe`` runs the plain loop; with the class's own methods it tapes."""
    torch.manual_seed(12)
    rssm = RSSM(**SIZES)
    seen = []
    rssm.gru_out.register_forward_pre_hook(lambda module, args: seen.append(is_taped(module)))
    stoch, deter = rssm.initial(2)
    args = (stoch, deter, torch.randn(2, 3, 3), torch.randn(2, 3, 10), torch.zeros(2, 3, dtype=torch.bool))
    with fast.applied_to(rssm):
        rssm.observe(*args)
        rssm.core = RSSM.core.__get__(rssm)  # what Agent.compile_steps does, minus the compiling
        rssm.observe(*args)
    assert seen == [True] * 3 + [False] * 3
