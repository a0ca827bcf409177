"""Tests of fast/: each fast form against the plain form it replaces (values and
gradients in float64, closeness under bf16 autocast where the fast form rounds its own way):
RMSNorm, the LaProp step, the decoder's sub-pixel convolution, the NN-layout linear layer, the
no-gradient block-GRU step, the two-hot mean and DreamerPro's unshifted views. The weight tape (the fast ``RSSM.observe``)
has its own file, test_fast_weight_tape.py; where the forms act (one agent, nothing else), test_fast_scope.py."""

import io

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

import distributions
import fast
import networks
import optim
import rssm
from baselines.decoder import ConvDecoder
from fast import linear as fast_linear, twohot as fast_twohot
from fast.upsample_conv import interleave_phases, subpixel_conv, upsample_taps


# ------------------------------------------------------------------------------ RMSNorm
def _rmsnorm_run(norm, x, cotangent, fast_form):
    with fast.applied_to(norm, fast_form):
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
    with fast.applied_to(opt, fast_form):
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
    with fast.applied_to(opt, True):
        assert opt.step.func is fast.laprop.step and fast.applied(opt) == ["LaProp.step"]
        opt.step()
    with fast.applied_to(opt, False):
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
    with fast.applied_to(decoder, fast_form), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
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
    plain = decoder(stoch, deter)
    with fast.applied_to(decoder):
        assert "ConvDecoder.upsample_conv" in fast.applied(decoder)
        torch.testing.assert_close(decoder(stoch, deter), plain, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------ NN-layout linear
@pytest.mark.parametrize("shape, bias, strided", [((7, 5), True, False), ((3, 4, 5), True, False),
                                                  ((6, 5), False, False), ((4, 6, 5), True, True)])
def test_fast_linear_equals_f_linear_values_and_gradients_float64(shape, bias, strided):
    torch.manual_seed(5)
    layer = nn.Linear(5, 9, bias=bias).double()
    if bias:
        nn.init.normal_(layer.bias)
    base = torch.randn(*shape[:-1], 2 * shape[-1], dtype=torch.float64)
    x = (base[..., ::2] if strided else base[..., :shape[-1]]).detach().requires_grad_(True)
    assert x.is_contiguous() == (not strided and base.shape[-1] == shape[-1]) or strided
    cotangent = torch.randn(*shape[:-1], 9, dtype=torch.float64)
    runs = []
    for flag in (False, True):
        with fast.applied_to(layer, flag):
            assert (fast.applied(layer) == ["Linear.forward"]) == flag and type(layer) is nn.Linear
            out = layer(x)
            params = [x, *layer.parameters()]
            runs.append((out, torch.autograd.grad((out * cotangent).sum(), params)))
    (plain_out, plain_grads), (fast_out, fast_grads) = runs
    torch.testing.assert_close(fast_out, plain_out, rtol=1e-13, atol=1e-13)
    for a, b in zip(fast_grads, plain_grads):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-13)
    assert all(g.abs().sum() > 0 for g in plain_grads)


def test_fast_linear_transposed_weight_follows_in_place_changes_and_new_weights():
    """The cached Wᵀ is remade after an optimiser-style in-place step and for a new weight tensor."""
    torch.manual_seed(6)
    layer, x = nn.Linear(4, 3), torch.randn(2, 4)
    with fast.applied_to(layer):
        first = layer(x)
        with torch.no_grad():
            layer.weight.add_(1.0)  # in place: the version moves on
        torch.testing.assert_close(layer(x), F.linear(x, layer.weight, layer.bias))
        assert not torch.allclose(layer(x), first)
        layer.weight = nn.Parameter(torch.randn(3, 4))  # a new tensor
        torch.testing.assert_close(layer(x), F.linear(x, layer.weight, layer.bias))
        assert set(layer.state_dict()) == {"weight", "bias"}  # the copy is not saved with the weights
        buffer = io.BytesIO()
        torch.save(layer, buffer)  # and the layer still pickles whole, in its fast form
        buffer.seek(0)
        loaded = torch.load(buffer, weights_only=False)
    assert fast.applied(loaded) == ["Linear.forward"] and loaded.forward.args == (loaded,)
    assert type(loaded) is type(layer) is nn.Linear and fast.applied(layer) == []
    torch.testing.assert_close(loaded(x), F.linear(x, layer.weight, layer.bias))


def test_fast_linear_takes_the_plain_path_under_autocast():
    torch.manual_seed(7)
    layer, x = nn.Linear(8, 4), torch.randn(3, 8)
    with fast.applied_to(layer), torch.autocast("cpu", dtype=torch.bfloat16):
        assert not fast_linear.applies(x, layer.weight)
        out = layer(x)
    assert out.dtype == torch.bfloat16  # autocast's cast, which only F.linear does
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(layer(x), out)


# --------------------------------------------------------------------- no-grad block-GRU
def _rssm(dtype=torch.float64, seed=8):
    torch.manual_seed(seed)
    model = rssm.RSSM(embed_size=12, action_dim=3, deter=16, hidden=8, stoch=4, classes=3, blocks=4).to(dtype)
    for module in model.modules():
        if getattr(module, "bias", None) is not None:
            nn.init.normal_(module.bias, std=0.5)  # non-zero, so a lost or doubled bias would show
    stoch = F.one_hot(torch.randint(0, 3, (5, 4)), 3).to(dtype)
    deter, action = torch.randn(5, 16, dtype=dtype), torch.randn(5, 3, dtype=dtype) * 2  # some |a| > 1
    return model, stoch, deter, action


def test_fast_core_without_grad_equals_plain_float64():
    model, stoch, deter, action = _rssm()
    with torch.no_grad():
        plain = model.core(stoch, deter, action)
        with fast.applied_to(model):
            fast_out = model.core(stoch, deter, action)
            again = model.core(stoch, deter, action)  # the cached input weight, reused
    torch.testing.assert_close(fast_out, plain, rtol=1e-13, atol=1e-13)
    assert torch.equal(again, fast_out) and fast_out.is_contiguous()
    with torch.no_grad():  # an optimiser step changes the weight in place: the cache follows
        model.gru_in.weight.mul_(1.5)
        plain = model.core(stoch, deter, action)
        with fast.applied_to(model):
            torch.testing.assert_close(model.core(stoch, deter, action), plain, rtol=1e-13, atol=1e-13)


def test_fast_core_with_grad_is_the_plain_core():
    """With gradient the fast form hands over to the plain one: the same values and gradients (up
    to the NN-layout linear layers' rounding, which ``applied_to`` also puts in place)."""
    model, stoch, deter, action = _rssm()
    deter.requires_grad_(True)
    results = []
    for flag in (False, True):
        with fast.applied_to(model, flag):
            out = model.core(stoch, deter, action)
            results.append((out, torch.autograd.grad(out.square().sum(), [deter, *model.parameters()], allow_unused=True)))
    torch.testing.assert_close(results[1][0], results[0][0], rtol=1e-13, atol=1e-13)
    for a, b in zip(results[0][1], results[1][1]):
        assert (a is None) == (b is None)
        if a is not None:
            torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------- two-hot mean
def test_fast_twohot_mean_equals_plain_float64():
    torch.manual_seed(9)
    bins = distributions.symexp_bins(255).double()
    logits = torch.randn(6, 5, 255, dtype=torch.float64) * 4
    logits[0] = 0.0  # uniform: the mean is exactly 0 by symmetry; pairs must cancel first
    plain, symmetric = distributions.TwoHot(logits, bins), fast_twohot.SymmetricTwoHot(logits, bins)
    plain.logits = symmetric.logits = logits  # TwoHot casts to float32; keep float64 for the comparison
    fast_mean = symmetric.mean()
    torch.testing.assert_close(fast_mean, plain.mean(), rtol=1e-12, atol=1e-9)
    assert fast_mean[0].abs().max() < 1e-3 and plain.mean().abs().max() > 1.0


def test_fast_twohot_mean_float32_and_its_gradient():
    torch.manual_seed(10)
    bins = distributions.symexp_bins(255)
    logits = (torch.randn(4, 255) * 3).requires_grad_(True)
    runs = []
    for dist in (distributions.TwoHot(logits, bins), fast_twohot.SymmetricTwoHot(logits, bins)):
        mean = dist.mean()
        runs.append((mean, torch.autograd.grad(mean.sum(), logits)[0]))
    torch.testing.assert_close(runs[1][0], runs[0][0], rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(runs[1][1], runs[0][1], rtol=1e-5, atol=1e-3)


def test_fast_twohot_makers_give_the_fast_mean_only_for_symmetric_bins():
    """The fast ``WorldModel.reward_dist`` makes a ``SymmetricTwoHot`` over symmetric bins and the
    plain ``TwoHot`` otherwise, rechecked when the bins change in place."""
    import types
    logits = torch.randn(3, 9)
    bins = torch.linspace(-1.0, 3.0, 9)
    assert not fast_twohot.symmetric(bins) and fast_twohot.symmetric(distributions.symexp_bins(255))
    owner = types.SimpleNamespace(bins=bins, reward=lambda feat: logits)
    dist = fast_twohot.reward_dist(owner, None)
    assert type(dist) is distributions.TwoHot
    assert torch.equal(dist.mean(), distributions.TwoHot(logits, bins).mean())
    bins.copy_(torch.linspace(-2.0, 2.0, 9))  # symmetric now, the same tensor
    assert type(fast_twohot.reward_dist(owner, None)) is fast_twohot.SymmetricTwoHot


# ------------------------------------------------------------ DreamerPro's unshifted views
@pytest.mark.parametrize("shift", [0, 3])
def test_fast_dreamerpro_encodes_unshifted_views_once(shift):
    """With shift 0 (DreamerPro without augmentation) the fast forms encode the batch once with
    each encoder (the online one in the clean pass, the EMA one for the targets, B sequences)
    and give the plain forms' losses, gradients and random stream (float64); with a shift they
    are the plain forms. (The whole update: test_fast_update.py.)"""
    from test_agent import DEBUG, OBS, A, B, T, random_replay
    from agent import Agent
    from baselines import representation_term
    term = representation_term({"rep_loss": "dreamerpro", "shift_pad": shift})
    agent = Agent(OBS, A, model={**DEBUG, "representation": term}).double()
    wm = agent.world_model
    sample = random_replay(agent).sample(B, T)
    batch, *context = agent.split_sample({k: v.double() if v.is_floating_point() else v for k, v in sample.items()})
    results = {}
    for flag in (True, False):
        calls = {"online": [], "ema": []}
        hooks = [wm.encoder.register_forward_hook(lambda m, i, o: calls["online"].append(o.shape[0])),
                 wm.dreamerpro.ema_encoder.register_forward_hook(lambda m, i, o: calls["ema"].append(o.shape[0]))]
        with fast.applied_to(wm, flag):
            torch.manual_seed(1)
            losses, _, _ = wm.loss(batch, *context)
            after = torch.rand(())  # the random stream after the losses
        for hook in hooks:
            hook.remove()
        wm.zero_grad()
        sum(losses.values()).backward()
        grads = [p.grad.clone() for p in wm.parameters() if p.grad is not None]
        results[flag] = losses, grads, after, calls
    (fast_losses, fast_grads, fast_after, fast_calls), (plain_losses, plain_grads, plain_after, plain_calls) = \
        results[True], results[False]
    assert plain_calls == {"online": [B, 2 * B], "ema": [2 * B]}
    assert fast_calls == ({"online": [B], "ema": [B]} if shift == 0 else plain_calls)
    assert fast_losses.keys() == plain_losses.keys() and fast_after == plain_after
    for name in fast_losses:
        torch.testing.assert_close(fast_losses[name], plain_losses[name], rtol=1e-10, atol=1e-12)
    assert len(fast_grads) == len(plain_grads) and any(g.abs().sum() > 0 for g in fast_grads)
    for a, b in zip(fast_grads, plain_grads):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
