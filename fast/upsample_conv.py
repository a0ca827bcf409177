r"""Nearest 2× upsample then a 5×5 convolution, computed at the low resolution (sub-pixel form).

The fast form of ``baselines.decoder.ConvDecoder.upsample_conv``. Every output pixel
(2i + a, 2j + b) of a 5×5 "same" convolution of the upsampled map reads only the 3×3
low-resolution neighbourhood of (i, j), so the pair equals one 3×3 convolution with 4·C_out
channels, one per output phase (a, b):

    W₃[(a, b, o), c, p, q] = Σ_{d, e} A[a, p, d] A[b, q, e] W₅[o, c, d, e]
    y[n, 2i + a, 2j + b, o] = (W₃ ⋆ x)[n, i, j, (a, b, o)] + bias[o]

with A[a, p, d] = 1 where tap d (offset d − 2) at output phase a reads the low-resolution
sample at offset p − 1, p = ⌊(a + d − 2) / 2⌋ + 1; the zero padding of 2 at the high
resolution is the zero padding of 1 at the low one. It does 36/100 of the multiply-adds of the
upsample-then-convolve form and never builds the upsampled map; the parameters are still the
5×5 kernels W₅, and their gradient flows through the fold.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from baselines.decoder import ConvDecoder

_plain = ConvDecoder.upsample_conv  # the definition, for the kernels this form does not cover


def upsample_taps(device=None, dtype=torch.float32) -> torch.Tensor:
    r"""A[a, p, d] = 1 where p = ⌊(a + d − 2) / 2⌋ + 1, else 0. Shape (2, 3, 5)."""
    phase = torch.arange(2, device=device).view(2, 1, 1)
    low = torch.arange(3, device=device).view(1, 3, 1)
    tap = torch.arange(5, device=device).view(1, 1, 5)
    return (low == torch.div(phase + tap - 2, 2, rounding_mode="floor") + 1).to(dtype)


def subpixel_conv(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    r"""conv5(nearest_upsample_2×(x)) as 4 phases at the low resolution.

    Shapes: x (N, H, W, C_in) channels last, weight (C_out, C_in, 5, 5), bias (C_out,)
    → (N, H, W, 2, 2, C_out): phase (a, b) of pixel (i, j) at [n, i, j, a, b].
    """
    num, height, width, _ = x.shape
    cout = weight.shape[0]
    taps = upsample_taps(weight.device, weight.dtype)
    folded = torch.einsum("apd,bqe,ocde->abocpq", taps, taps, weight)
    folded = folded.reshape(4 * cout, *folded.shape[3:])  # (4·C_out, C_in, 3, 3), channels (a, b, o)
    y = F.conv2d(x.permute(0, 3, 1, 2), folded, bias.repeat(4), padding=1)  # NCHW view of NHWC memory
    return y.permute(0, 2, 3, 1).reshape(num, height, width, 2, 2, cout)


def interleave_phases(y: torch.Tensor) -> torch.Tensor:
    """(N, H, W, 2, 2, C) phases → the (N, 2H, 2W, C) image, pixel (2i + a, 2j + b) = y[:, i, j, a, b]."""
    num, height, width, _, _, channels = y.shape
    return y.permute(0, 1, 3, 2, 4, 5).reshape(num, 2 * height, 2 * width, channels)


def upsample_conv(self, x: torch.Tensor, conv: nn.Conv2d) -> torch.Tensor:
    r"""``ConvDecoder.upsample_conv``, fast form: (N, H, W, C) → (N, 2H, 2W, C'), the same values.
    Other kernels than 5×5 with "same" padding fall back to the plain form."""
    layout = (conv.kernel_size, conv.padding, conv.stride, conv.dilation, conv.groups, conv.bias is None)
    if layout != ((5, 5), (2, 2), (1, 1), (1, 1), 1, False):
        return _plain(self, x, conv)
    return interleave_phases(subpixel_conv(x, conv.weight, conv.bias))
