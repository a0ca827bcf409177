"""Tests of fast/: the switch, and each fast form against the plain form it replaces (values and
gradients in float64, closeness under bf16 autocast where the fast form rounds its own way):
RMSNorm, the LaProp step and the decoder's sub-pixel convolution. The weight tape (the fast
``RSSM.observe``) has its own file, test_fast_weight_tape.py."""

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

import fast
import networks
import optim
import rssm
from baselines.decoder import ConvDecoder
from fast.upsample_conv import interleave_phases, subpixel_conv, upsample_taps


# ------------------------------------------------------------------------------- switch
def test_enable_puts_every_fast_form_in_place_and_disable_puts_the_plain_ones_back():
    owners = {name: (owner, attribute) for name, (owner, attribute) in zip(
        ("rmsnorm", "observe", "laprop", "decoder"),
        [(networks.RMSNorm, "forward"), (rssm.RSSM, "observe"), (optim.LaProp, "step"), (ConvDecoder, "upsample_conv")])}
    assert [(owner, name) for owner, name, _ in fast.REPLACEMENTS] == list(owners.values())
    with fast.enabled(False):
        plain = {key: vars(owner)[attr] for key, (owner, attr) in owners.items()}
        assert not fast.is_enabled()
        fast.enable()
        assert fast.is_enabled()
        for (owner, attr, fast_form), key in zip(fast.REPLACEMENTS, owners):
            assert vars(owner)[attr] is fast_form and fast_form is not plain[key]
        fast.disable()
        assert {key: vars(owner)[attr] for key, (owner, attr) in owners.items()} == plain


def test_enabled_block_restores_the_previous_setting_even_on_error():
    with fast.enabled(True):
        with pytest.raises(RuntimeError, match="boom"):
            with fast.enabled(False):
                assert not fast.is_enabled()
                raise RuntimeError("boom")
        assert fast.is_enabled()


# ------------------------------------------------------------------------------ RMSNorm
def _rmsnorm_run(norm, x, cotangent, fast_form):
    with fast.enabled(fast_form):
        x = x.detach().requires_grad_(True)
        norm.weight.grad = None
        out = norm(x)
        (out.float() * cotangent).sum().backward()
    return out, x.grad, norm.weight.grad


def test_fast_rmsnorm_equals_plain_values_and_gradients_float64():
    torch.manual_seed(0)
    norm = networks.RMSNorm(24).double()
    nn.init.uniform_(norm.weight, 0.5, 1.5)
    x = torch.randn(5, 7, 24, dtype=torch.float64) * 3
    x[0] *= 1e-2  # rows where ε matters
    cotangent = torch.randn(5, 7, 24, dtype=torch.float64)
    plain = _rmsnorm_run(norm, x, cotangent, False)
    fast_ = _rmsnorm_run(norm, x, cotangent, True)
    for a, b in zip(fast_, plain):
        assert a.dtype == b.dtype == torch.float64
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    assert plain[2].abs().sum() > 0


def test_fast_rmsnorm_under_bf16_autocast_is_close_to_plain_and_keeps_the_dtypes():
    """The fast form multiplies in bfloat16 (the plain one in float32 before one rounding): the
    values agree to a few bf16 roundings, the gradients closely; output bf16, gradients float32."""
    torch.manual_seed(1)
    layer, norm = nn.Linear(32, 256), networks.RMSNorm(256)
    nn.init.uniform_(norm.weight, 0.5, 1.5)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        hidden = layer(torch.randn(64, 32)).detach()
    assert hidden.dtype == torch.bfloat16
    cotangent = torch.randn(64, 256)
    plain = _rmsnorm_run(norm, hidden, cotangent, False)
    fast_ = _rmsnorm_run(norm, hidden, cotangent, True)
    assert plain[0].dtype == fast_[0].dtype == torch.bfloat16
    assert plain[2].dtype == fast_[2].dtype == torch.float32
    torch.testing.assert_close(fast_[0].float(), plain[0].float(), rtol=2 ** -6, atol=1e-3)
    for a, b in zip(fast_[1:], plain[1:]):
        torch.testing.assert_close(a.float(), b.float(), rtol=0.02, atol=0.02 * b.abs().max().item())


# ------------------------------------------------------------------------------- LaProp
LRS = [1e-2, 3e-2, 2e-2, 5e-3, 1e-2, 4e-2]


def _laprop_params(dtype=torch.float32):
    gen = torch.Generator().manual_seed(0)
    return [nn.Parameter(torch.randn(4, 5, generator=gen, dtype=dtype)),
            nn.Parameter(torch.randn(5, generator=gen, dtype=dtype)),
            nn.Parameter(torch.randn(3, 3, 2, generator=gen, dtype=dtype))]


def _laprop_steps(opt, params, steps, fast_form):
    """LaProp steps with varying lr; the bias has no gradient at step 2, so from then on two
    tensors are at different step counts (two cohorts in the fast form)."""
    with fast.enabled(fast_form):
        for step in steps:
            gen = torch.Generator().manual_seed(100 + step)
            for index, p in enumerate(params):
                grad = torch.randn(p.shape, generator=gen, dtype=p.dtype) * (step + 1)
                p.grad = None if (index == 1 and step == 2) else grad
            opt.param_groups[0]["lr"] = LRS[step]
            opt.step()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fast_laprop_step_equals_plain_bit_for_bit(dtype):
    runs = {}
    for fast_form in (False, True):
        params = _laprop_params(dtype)
        opt = optim.LaProp(params, lr=1e-2)
        _laprop_steps(opt, params, range(6), fast_form)
        runs[fast_form] = params, opt.state_dict()["state"]
    (plain_params, plain_state), (fast_params, fast_state) = runs[False], runs[True]
    for a, b in zip(fast_params, plain_params):
        assert torch.equal(a, b)
    assert plain_state[1]["step"] == 5 and plain_state[0]["step"] == 6
    for index, state in plain_state.items():
        other = fast_state[index]
        assert state.keys() == other.keys() == {"step", "lr_sum", "exp_avg", "exp_avg_sq"}
        assert state["step"] == other["step"] and state["lr_sum"] == other["lr_sum"]
        assert torch.equal(state["exp_avg"], other["exp_avg"]) and torch.equal(state["exp_avg_sq"], other["exp_avg_sq"])


def test_laprop_state_dict_moves_between_the_forms():
    """A checkpoint written by one form resumes in the other: 3 steps in one form, the state
    dict loaded into a fresh optimiser, 3 steps in the other form, ends where 6 plain steps end."""
    reference = _laprop_params()
    _laprop_steps(optim.LaProp(reference, lr=1e-2), reference, range(6), False)
    for first, second in ((False, True), (True, False)):
        params = _laprop_params()
        opt = optim.LaProp(params, lr=1e-2)
        _laprop_steps(opt, params, range(3), first)
        resumed_params = [nn.Parameter(p.detach().clone()) for p in params]
        resumed = optim.LaProp(resumed_params, lr=1e-2)
        resumed.load_state_dict(opt.state_dict())
        _laprop_steps(resumed, resumed_params, range(3, 6), second)
        for a, b in zip(resumed_params, reference):
            assert torch.equal(a, b)


def test_fast_laprop_step_keeps_the_optimizer_step_hooks():
    param = nn.Parameter(torch.ones(3))
    opt = optim.LaProp([param], lr=0.1)
    calls = []
    opt.register_step_pre_hook(lambda *args: calls.append("pre"))
    opt.register_step_post_hook(lambda *args: calls.append("post"))
    param.grad = torch.ones(3)
    with fast.enabled(True):
        opt.step()
    with fast.enabled(False):
        opt.step()
    assert calls == ["pre", "post"] * 2
    torch.testing.assert_close(param.detach(), torch.full((3,), 0.8))  # two steps of −η·sign(g), η = 0.1


# ------------------------------------------------------------------- sub-pixel upsample_conv
def test_upsample_taps_written_out():
    taps = upsample_taps()
    for a in range(2):
        for p in range(3):
            for d in range(5):
                assert taps[a, p, d] == float(p == (a + d - 2) // 2 + 1)


@pytest.mark.parametrize("size", [(4, 4), (3, 5)])
def test_upsample_conv_equals_nearest_upsample_then_conv5(size):
    """The sub-pixel form is the same function as upsample → conv5 ("same" padding), values and
    gradients (float64, so any difference is a bug, not rounding)."""
    torch.manual_seed(0)
    x = torch.randn(2, *size, 6, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(7, 6, 5, 5, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(7, dtype=torch.float64, requires_grad=True)
    ours = interleave_phases(subpixel_conv(x, weight, bias))
    upsampled = F.interpolate(x.permute(0, 3, 1, 2), scale_factor=2, mode="nearest")
    reference = F.conv2d(upsampled, weight, bias, padding=2).permute(0, 2, 3, 1)
    assert ours.shape == reference.shape == (2, 2 * size[0], 2 * size[1], 7)
    torch.testing.assert_close(ours, reference, rtol=0, atol=1e-12)
    cotangent = torch.randn_like(reference)
    for a, b in zip(torch.autograd.grad((ours * cotangent).sum(), (x, weight, bias)),
                    torch.autograd.grad((reference * cotangent).sum(), (x, weight, bias))):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-11)


def _decoder_run(decoder, stoch, deter, cotangent, fast_form, autocast=False):
    decoder.zero_grad(set_to_none=True)
    with fast.enabled(fast_form), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        image = decoder(stoch, deter)
    (image.float() * cotangent).sum().backward()
    return image, [p.grad.clone() for p in decoder.parameters()]


def test_fast_decoder_equals_plain_values_and_gradients_float64():
    torch.manual_seed(2)
    decoder = ConvDecoder(stoch_size=12, deter=32, blocks=4, units=8, depth=4, image_size=32).double()
    for conv in decoder.convs:
        nn.init.normal_(conv.bias)
    stoch, deter = torch.randn(2, 3, 12, dtype=torch.float64), torch.randn(2, 3, 32, dtype=torch.float64)
    cotangent = torch.randn(2, 3, 32, 32, 3, dtype=torch.float64)
    plain_image, plain = _decoder_run(decoder, stoch, deter, cotangent, False)
    fast_image, fast_grads = _decoder_run(decoder, stoch, deter, cotangent, True)
    torch.testing.assert_close(fast_image, plain_image, rtol=0, atol=1e-12)
    for a, b in zip(fast_grads, plain):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    assert all(g.abs().sum() > 0 for g in plain)


def test_fast_decoder_under_bf16_autocast_is_close_to_plain():
    """bf16 rounds the folded 3×3 kernels and the 5×5 ones differently: close, not equal."""
    torch.manual_seed(3)
    decoder = ConvDecoder(stoch_size=12, deter=32, blocks=4, units=8, depth=4, image_size=32)
    stoch, deter = torch.randn(6, 12), torch.randn(6, 32)
    cotangent = torch.randn(6, 32, 32, 3)
    plain_image, plain = _decoder_run(decoder, stoch, deter, cotangent, False, autocast=True)
    fast_image, fast_grads = _decoder_run(decoder, stoch, deter, cotangent, True, autocast=True)
    assert plain_image.dtype == fast_image.dtype == torch.bfloat16
    torch.testing.assert_close(fast_image.float(), plain_image.float(), rtol=0, atol=0.02)
    for a, b in zip(fast_grads, plain):
        assert a.dtype == b.dtype == torch.float32
        torch.testing.assert_close(a, b, rtol=0.1, atol=0.1 * b.abs().max().item())


def test_fast_upsample_conv_falls_back_to_plain_for_other_kernels():
    torch.manual_seed(4)
    decoder = ConvDecoder(stoch_size=12, deter=32, blocks=4, units=8, depth=4, kernel=3, image_size=32).double()
    stoch, deter = torch.randn(2, 12, dtype=torch.float64), torch.randn(2, 32, dtype=torch.float64)
    with fast.enabled(False):
        plain = decoder(stoch, deter)
    with fast.enabled(True):
        torch.testing.assert_close(decoder(stoch, deter), plain, rtol=0, atol=1e-12)
