"""Tests of baselines/decoder.py: DreamerV3's image decoder against its recipe written out,
its first map in the official block layout, and its parameters (the names and shapes that
checkpoints hold). The sub-pixel form of its convolutions is tested in test_fast.py."""

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

import fast
from baselines.decoder import ConvDecoder


def rms_norm(x, scale, eps=1e-4):
    """RMSNorm over the last dimension, written out."""
    return x / torch.sqrt(x.square().mean(-1, keepdim=True) + eps) * scale


def decoder_input_map(decoder, stoch, deter):
    """The decoder's first (N, r, r, C) map, built position by position with a loop over the
    blocks of the h path: block g reads chunk g of h and its output, read as (r, r, C/G),
    fills channels g·C/G … (g+1)·C/G − 1 at every position (the official layout)."""
    groups, res, channels = decoder.from_deter.blocks, decoder.minres, decoder.channels
    per_block = channels // groups
    chunk = deter.shape[-1] // groups
    weight, bias = decoder.from_deter.weight, decoder.from_deter.bias  # (G, D/G, r·r·C/G), (G·r·r·C/G,)
    stoch_path = decoder.from_stoch(stoch)  # (N, r·r·C), read in (r, r, C) order
    out = torch.zeros(deter.shape[0], res, res, channels, dtype=deter.dtype)
    for g in range(groups):
        block = deter[:, g * chunk:(g + 1) * chunk] @ weight[g] + bias[g * weight.shape[2]:(g + 1) * weight.shape[2]]
        for i in range(res):
            for j in range(res):
                for c in range(per_block):
                    channel = g * per_block + c
                    out[:, i, j, channel] = (block[:, (i * res + j) * per_block + c]
                                             + stoch_path[:, (i * res + j) * channels + channel])
    return out


def test_conv_decoder_first_map_follows_the_official_block_layout():
    """Each block of the h path writes C/G channels at all r×r positions (not all C channels of
    a few positions): the decoder's map before its first norm equals the written-out loop."""
    torch.manual_seed(1)
    decoder = ConvDecoder(stoch_size=12, deter=32, blocks=4, units=8, depth=4, image_size=32).double()
    nn.init.normal_(decoder.from_deter.bias)
    captured = {}
    decoder.in_norm.register_forward_hook(lambda module, args, out: captured.setdefault("map", args[0]))
    stoch, deter = torch.randn(5, 12, dtype=torch.float64), torch.randn(5, 32, dtype=torch.float64)
    decoder(stoch, deter)
    torch.testing.assert_close(captured["map"], decoder_input_map(decoder, stoch, deter), rtol=0, atol=1e-12)


@pytest.mark.parametrize("fast_forms", [False, True])
def test_conv_decoder_matches_hand_written_upsample_conv_stages(fast_forms):
    """ConvDecoder against the DreamerV3 recipe written out: the input map, then 3 × [upsample →
    conv5 → RMSNorm → SiLU] and upsample → conv5 → sigmoid (paper §4), in its plain form and
    with the fast forms (the sub-pixel convolutions, the fast RMSNorm) in place."""
    torch.manual_seed(0)
    decoder = ConvDecoder(stoch_size=32, deter=64, blocks=8, units=16, depth=4, image_size=32).double()
    for conv in decoder.convs:  # non-zero biases, so a misplaced bias would show
        nn.init.normal_(conv.bias)
    stoch, deter = torch.randn(3, 32, dtype=torch.float64), torch.randn(3, 64, dtype=torch.float64)
    x = decoder_input_map(decoder, stoch, deter)
    x = F.silu(rms_norm(x, decoder.in_norm.weight)).permute(0, 3, 1, 2)
    for index, conv in enumerate(decoder.convs):
        x = F.conv2d(F.interpolate(x, scale_factor=2, mode="nearest"), conv.weight, conv.bias, padding=2)
        if index < 3:
            x = F.silu(rms_norm(x.permute(0, 2, 3, 1), decoder.norms[index].weight)).permute(0, 3, 1, 2)
    reference = torch.sigmoid(x.permute(0, 2, 3, 1))
    with fast.applied_to(decoder, fast_forms):
        out = decoder(stoch, deter)
    assert out.shape == (3, 32, 32, 3)
    torch.testing.assert_close(out, reference, rtol=0, atol=1e-12)


def test_conv_decoder_parameters_are_the_checkpointed_names_and_shapes():
    """The state dict (what checkpoints hold): the h path's (G, D/G, r·r·C/G) block weight, the
    z path's hidden layer and linear map, the norms, and four 5×5 convolutions; nothing else."""
    decoder = ConvDecoder(stoch_size=12, deter=32, blocks=4, units=8, depth=4, image_size=32)
    expected = {
        "from_deter.weight": (4, 8, 16), "from_deter.bias": (64,),
        "from_stoch.0.0.weight": (16, 12), "from_stoch.0.0.bias": (16,), "from_stoch.0.1.weight": (16,),
        "from_stoch.1.weight": (64, 16), "from_stoch.1.bias": (64,), "in_norm.weight": (16,),
        "convs.0.weight": (16, 16, 5, 5), "convs.0.bias": (16,), "convs.1.weight": (12, 16, 5, 5),
        "convs.1.bias": (12,), "convs.2.weight": (8, 12, 5, 5), "convs.2.bias": (8,),
        "convs.3.weight": (3, 8, 5, 5), "convs.3.bias": (3,),
        "norms.0.weight": (16,), "norms.1.weight": (12,), "norms.2.weight": (8,),
    }
    assert {name: tuple(value.shape) for name, value in decoder.state_dict().items()} == expected
