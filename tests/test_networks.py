"""Tests of networks.py: the initialisation, RMSNorm, BlockLinear, the MLP and the encoders,
each compared with a hand-written reference. (The exact parameter counts of the default
model are checked in test_agent.py, where ``Agent.parameter_counts`` lives; the decoder
baseline in test_decoder.py; the fast RMSNorm in test_fast.py.)"""

import math

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from distributions import symlog
from networks import MLP, BlockLinear, ConvEncoder, MLPEncoder, Projector, RMSNorm, count_parameters, init_, linear


def rms_norm(x, scale, eps=1e-4):
    """RMSNorm over the last dimension, written out."""
    return x / torch.sqrt(x.square().mean(-1, keepdim=True) + eps) * scale


# ------------------------------------------------------------------------------------ init
@pytest.mark.parametrize("fan_in", [256, 4096])
def test_init_truncated_normal_std_and_bound(fan_in):
    torch.manual_seed(0)
    weight = init_(torch.empty(512, fan_in), fan_in)
    sigma = 1.1368 / math.sqrt(fan_in)
    # 1.1368 compensates the truncation at ±2σ: the empirical std is ≈ 1/√fan_in
    assert weight.std().item() == pytest.approx(1 / math.sqrt(fan_in), rel=0.02)
    assert abs(weight.mean().item()) < 0.01 / math.sqrt(fan_in)
    assert weight.abs().max().item() <= 2 * sigma * (1 + 1e-6)
    assert weight.abs().max().item() > 1.95 * sigma  # really truncated at 2σ, not narrower


def test_linear_conv_blocklinear_fan_in_and_zero_bias():
    torch.manual_seed(1)
    layer = linear(1024, 300)
    assert layer.weight.std().item() == pytest.approx(1 / 32, rel=0.03)
    assert torch.equal(layer.bias, torch.zeros(300))
    # Conv fan_in = in_ch · k · k
    conv_encoder = ConvEncoder(depth=16)
    conv = conv_encoder.convs[2]  # 48 → 64 channels, k = 5
    assert conv.weight.std().item() == pytest.approx(1 / math.sqrt(48 * 25), rel=0.05)
    assert torch.equal(conv.bias, torch.zeros_like(conv.bias))
    # BlockLinear fan_in = the full input width I, not I/G
    block = BlockLinear(2048, 1024, 8)
    assert block.weight.shape == (8, 256, 128)
    assert block.weight.std().item() == pytest.approx(1 / math.sqrt(2048), rel=0.03)
    assert block.weight.abs().max().item() <= 2 * 1.1368 / math.sqrt(2048) * (1 + 1e-6)
    assert torch.equal(block.bias, torch.zeros(1024))


def test_outscale_zero_gives_zero_weights_and_small_outscale_scales():
    torch.manual_seed(2)
    zero = MLP(64, 32, 2, 255, outscale=0.0)
    out = zero.net[-1]
    assert torch.equal(out.weight, torch.zeros_like(out.weight)) and torch.equal(out.bias, torch.zeros(255))
    assert torch.equal(zero(torch.randn(5, 64)), torch.zeros(5, 255))
    small = MLP(64, 256, 1, 4000, outscale=0.01)
    assert small.net[-1].weight.std().item() == pytest.approx(0.01 / math.sqrt(256), rel=0.03)
    # hidden layers are untouched by outscale
    assert small.net[0][0].weight.std().item() == pytest.approx(1 / 8, rel=0.05)


# -------------------------------------------------------------------------------- RMSNorm
def test_rmsnorm_is_the_written_out_formula_with_eps_1e_4():
    """y = x / √(mean(x²) + 1e-4) · g over the last dimension, float64 kept float64; rows with
    a small mean square show the ε (it is not 1e-5 or 1e-6)."""
    torch.manual_seed(7)
    norm = RMSNorm(6).double()
    assert norm.eps == 1e-4 and torch.equal(norm.weight, torch.ones(6, dtype=torch.float64))
    nn.init.uniform_(norm.weight, 0.5, 1.5)
    x = torch.randn(4, 3, 6, dtype=torch.float64)
    x[0] *= 1e-2  # mean(x²) ~ 1e-4: the ε changes the result by a factor of about √2
    out = norm(x)
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, rms_norm(x, norm.weight), rtol=1e-12, atol=1e-14)
    assert not torch.allclose(out[0], rms_norm(x, norm.weight, eps=1e-6)[0], rtol=1e-3)


def test_rmsnorm_under_bf16_autocast_returns_bf16_with_float32_statistics():
    """Under autocast the input is bfloat16 (a linear layer's output) and so is the output; the
    result is the float64 formula applied to that bfloat16 input, to the output's rounding."""
    torch.manual_seed(8)
    layer, norm = nn.Linear(16, 512), RMSNorm(512)
    nn.init.uniform_(norm.weight, 0.5, 1.5)
    x = torch.randn(8, 16) * 4
    with torch.autocast("cpu", dtype=torch.bfloat16):
        hidden = layer(x)
        out = norm(hidden)
    assert hidden.dtype == out.dtype == torch.bfloat16
    expected = rms_norm(hidden.double(), norm.weight.double())
    torch.testing.assert_close(out.double(), expected, rtol=2 ** -8, atol=1e-6)
    assert norm(layer(x)).dtype == torch.float32  # without autocast float32 stays float32


# ---------------------------------------------------------------------------- BlockLinear
def test_blocklinear_equals_block_diagonal_dense_matmul():
    torch.manual_seed(3)
    in_features, out_features, blocks = 12, 8, 4
    layer = BlockLinear(in_features, out_features, blocks)
    with torch.no_grad():
        layer.bias.normal_()
    dense = torch.zeros(in_features, out_features)
    width_in, width_out = in_features // blocks, out_features // blocks
    for g in range(blocks):
        for i in range(width_in):
            for o in range(width_out):
                dense[g * width_in + i, g * width_out + o] = layer.weight[g, i, o]
    x = torch.randn(2, 3, in_features)
    torch.testing.assert_close(layer(x), x @ dense + layer.bias)


# ------------------------------------------------------------------------------------- MLP
def test_mlp_hidden_layers_linear_rmsnorm_silu():
    torch.manual_seed(4)
    mlp = MLP(10, 16, 2, 3)
    with torch.no_grad():
        for module in mlp.modules():
            if isinstance(module, nn.RMSNorm):
                assert module.eps == 1e-4 and torch.equal(module.weight, torch.ones_like(module.weight))
                module.weight.uniform_(0.5, 1.5)
            if isinstance(module, nn.Linear):
                module.bias.normal_()
    x = torch.randn(4, 10)
    h = x
    for block in mlp.net[:2]:
        lin, norm = block[0], block[1]
        h = h @ lin.weight.T + lin.bias
        h = rms_norm(h, norm.weight)
        h = h * torch.sigmoid(h)
    out = h @ mlp.net[2].weight.T + mlp.net[2].bias
    torch.testing.assert_close(mlp(x), out)
    assert MLP(10, 16, 2)(x).shape == (4, 16)  # no output layer


def test_mlp_encoder_applies_symlog():
    torch.manual_seed(5)
    encoder = MLPEncoder(7, units=32)
    state = torch.randn(3, 7) * 100
    torch.testing.assert_close(encoder(state), encoder.mlp(symlog(state)))
    assert encoder(state).shape == (3, 32) and encoder.out_features == 32


def test_projector_is_one_bias_free_linear():
    projector = Projector(40, 24)
    assert count_parameters(projector) == 40 * 24
    feat = torch.randn(5, 40)
    torch.testing.assert_close(projector(feat), feat @ projector.linear.weight.T)


# ------------------------------------------------------------------------------ ConvEncoder
def test_conv_encoder_output_size_1024_for_64x64():
    encoder = ConvEncoder(depth=16)
    assert encoder.out_features == 1024
    image = torch.randint(0, 256, (2, 3, 64, 64, 3), dtype=torch.uint8)
    with torch.no_grad():
        assert encoder(image).shape == (2, 3, 1024)


def test_conv_encoder_input_scaling():
    encoder = ConvEncoder(depth=4, image_size=32)
    seen = {}
    encoder.convs[0].register_forward_pre_hook(lambda module, args: seen.setdefault("x", args[0].clone()))
    image = torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8)
    image[0, 0, 0] = torch.tensor([0, 255, 51], dtype=torch.uint8)
    with torch.no_grad():
        encoder(image)
    expected = image.float().permute(0, 3, 1, 2) / 255.0 - 0.5
    torch.testing.assert_close(seen["x"], expected)
    assert seen["x"].min() >= -0.5 and seen["x"].max() <= 0.5
    torch.testing.assert_close(seen["x"][0, :, 0, 0], torch.tensor([-0.5, 0.5, 0.2 - 0.5]))


def test_conv_encoder_matches_hand_written_stages():
    torch.manual_seed(6)
    encoder = ConvEncoder(depth=4, image_size=32)
    with torch.no_grad():
        for norm in encoder.norms:
            norm.weight.uniform_(0.5, 1.5)
        for conv in encoder.convs:
            conv.bias.normal_(0, 0.1)
    assert [c.out_channels for c in encoder.convs] == [8, 12, 16, 16]
    image = torch.randint(0, 256, (3, 32, 32, 3), dtype=torch.uint8)
    x = image.float() / 255 - 0.5  # (N, H, W, C)
    for conv, norm in zip(encoder.convs, encoder.norms):
        y = F.conv2d(x.permute(0, 3, 1, 2), conv.weight, conv.bias, stride=1, padding=2)  # "same" for k5
        y = F.max_pool2d(y, 2, 2).permute(0, 2, 3, 1)  # (N, H/2, W/2, C)
        y = rms_norm(y, norm.weight)  # over channels at every pixel
        x = y * torch.sigmoid(y)
    expected = x.reshape(3, -1)  # flattened in (H, W, C) order: 2·2·16 = 64
    with torch.no_grad():
        out = encoder(image)
    assert encoder.out_features == 64
    torch.testing.assert_close(out, expected, rtol=1e-4, atol=1e-5)
