r"""Network building blocks of R2-Dreamer (paper §2, SPEC §1–2, §4.3–4.4, §5.7–5.8).

* ``init_`` — truncated-normal init σ = 1.1368·√(1/fan_in) at ±2σ, zero bias (SPEC §1).
* ``MLP`` — hidden layers Linear → RMSNorm(eps 1e-4) → SiLU, then an optional output Linear
  whose weight is multiplied by ``outscale`` after init (reward/critic 0, actor 0.01).
* ``BlockLinear`` — G independent (I/G → O/G) matrices, the block-GRU's layers (SPEC §1).
* ``Linear`` and ``BlockLinear`` can hand their matmul to a ``weight_tape.WeightTape`` (speed
  only: the weight gradient of a layer applied at every step of a loop in one matmul); with no
  tape they are plain layers.
* ``ConvEncoder`` — 4 × [conv5 → maxpool2 → RMSNorm → SiLU] on 64×64 images → E = 1024.
* ``MLPEncoder`` — symlog then 3 hidden layers, for ``--obs state``.
* ``Projector`` — the bias-free linear map F → E of the R2 loss (SPEC §4.2).
* ``ConvDecoder`` — the DreamerV3 image decoder of the ``--rep-loss dreamer`` baseline (SPEC §12).

Shapes: N rows of a flattened batch, H×W×C an image (channels last), F feature, E embedding.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from distributions import symlog

RMS_EPS = 1e-4  # SPEC §1: every RMSNorm uses eps = 1e-4


class _RMSNormFunction(torch.autograd.Function):
    r"""y = x · r · g with r = 1/√(mean(x²) + ε) over the last dimension, and its gradient

        ∂L/∂g = Σ_rows ∂L/∂y ⊙ n,   n = x · r
        ∂L/∂x = r · (d − n · mean(d ⊙ n)),   d = ∂L/∂y ⊙ g

    written out so that the big tensors are touched a few times each: the statistics r and
    mean(d ⊙ n) are accumulated in float32, the per-element tensors stay in x's dtype (bfloat16
    under autocast: no float32 copy of an activation is ever made), and only x and r are saved.
    The autograd of the composite ``F.rms_norm`` on CPU makes about twice the passes.
    """

    @staticmethod
    def forward(ctx, x, weight, eps):
        width, acc = x.shape[-1], torch.promote_types(x.dtype, torch.float32)
        sum_sq = torch.linalg.vector_norm(x, 2, dim=-1, keepdim=True, dtype=acc).square_()
        rstd = torch.rsqrt(sum_sq.div_(width).add_(eps))  # (..., 1) float32 (float64 for float64)
        ctx.save_for_backward(x, weight, rstd)
        return (x * rstd.to(x.dtype)).mul_(weight.to(x.dtype))

    @staticmethod
    def backward(ctx, grad):
        x, weight, rstd = ctx.saved_tensors
        width, dtype = x.shape[-1], x.dtype
        acc = rstd.dtype
        normed = x * rstd.to(dtype)  # n
        grad_weight = None
        if ctx.needs_input_grad[1]:
            grad_weight = (grad * normed).reshape(-1, width).sum(0, dtype=acc).to(weight.dtype)
        d = grad * weight.to(dtype)
        proj = (d * normed).sum(-1, keepdim=True, dtype=acc).div_(width)  # mean(d ⊙ n)
        grad_x = d.sub_(normed.mul_(proj.to(dtype))).mul_(rstd.to(dtype))
        return grad_x, grad_weight, None


class RMSNorm(nn.RMSNorm):
    r"""RMSNorm over the last dimension, y = x / √(mean(x²) + ε) · g.

    ε = 1e-4, g initialised to 1, no bias (SPEC §1). The mean of squares is accumulated in
    float32 whatever the input dtype; the output has the input's dtype (bfloat16 under autocast,
    float64 in tests). Forward and backward are written out (``_RMSNormFunction``): the same
    function as ``torch.nn.functional.rms_norm``, in fewer passes over memory.
    """

    def __init__(self, dim: int, eps: float = RMS_EPS):
        super().__init__(dim, eps=eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _RMSNormFunction.apply(x, self.weight, self.eps)


def init_(weight: torch.Tensor, fan_in: int, outscale: float = 1.0) -> torch.Tensor:
    r"""Truncated-normal init in place: w ~ N(0, σ²) cut at ±2σ, σ = 1.1368·√(1/fan_in), times outscale.

    The factor 1.1368 restores the variance lost by truncating at two standard deviations
    (SPEC §1). ``outscale`` = 0 gives an all-zero layer (reward and critic outputs start at 0).
    """
    std = 1.1368 * math.sqrt(1.0 / fan_in)
    with torch.no_grad():
        nn.init.trunc_normal_(weight, 0.0, std, -2.0 * std, 2.0 * std)
        weight.mul_(outscale)
    return weight


class Linear(nn.Linear):
    r"""``nn.Linear`` that can sum its weight gradient over a loop in one matmul.

    ``tape`` is set only inside ``weight_tape.loop_weight_grads``; otherwise this is exactly
    ``nn.Linear`` (same parameters and state dict).
    """

    tape = None  # a weight_tape.WeightTape while a loop runs

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.tape is None:
            return super().forward(x)
        return self.tape.matmul(x, self.bias)


def linear(in_features: int, out_features: int, bias: bool = True, outscale: float = 1.0) -> Linear:
    """A ``Linear`` with the SPEC §1 initialisation (fan_in = in_features, zero bias)."""
    layer = Linear(in_features, out_features, bias=bias)
    init_(layer.weight, in_features, outscale)
    if bias:
        nn.init.zeros_(layer.bias)
    return layer


def hidden_layer(in_features: int, units: int) -> nn.Sequential:
    """Linear (with bias) → RMSNorm → SiLU, the hidden layer used everywhere (SPEC §1)."""
    return nn.Sequential(linear(in_features, units), RMSNorm(units), nn.SiLU())


class MLP(nn.Module):
    r"""``layers`` hidden layers of width ``units`` and an optional output layer (SPEC §1).

    Args:
        in_features: input width.
        units: hidden width U.
        layers: number of hidden layers.
        out_features: output width, or None for no output layer (the output is then U-wide).
        outscale: multiplies the output layer's initial weights.
    Shapes: (..., in_features) → (..., out_features or units).
    """

    def __init__(self, in_features: int, units: int, layers: int,
                 out_features: int | None = None, outscale: float = 1.0):
        super().__init__()
        dims = [in_features] + [units] * layers
        blocks = [hidden_layer(i, o) for i, o in zip(dims[:-1], dims[1:])]
        if out_features is not None:
            blocks.append(linear(dims[-1], out_features, outscale=outscale))
        self.net = nn.Sequential(*blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class BlockLinear(nn.Module):
    r"""Block-diagonal linear layer: G blocks, each its own (I/G → O/G) matrix (SPEC §1).

    y_g = x_g W_g for the g-th contiguous chunk x_g of the input, y = [y_1, …, y_G] + b.
    Initialised with fan_in = I (the full width, as the official code does, not I/G), or with
    ``fan_in`` where the layer is one part of a wider official layer (the block-GRU's input).

    Shapes: (..., I) → (..., O).
    """

    tape = None  # a weight_tape.WeightTape while a loop runs (see Linear)

    def __init__(self, in_features: int, out_features: int, blocks: int, fan_in: int | None = None):
        super().__init__()
        assert in_features % blocks == 0 and out_features % blocks == 0
        self.blocks = blocks
        self.weight = nn.Parameter(torch.empty(blocks, in_features // blocks, out_features // blocks))
        self.bias = nn.Parameter(torch.zeros(out_features))
        init_(self.weight, fan_in or in_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        x = x.reshape(-1, self.blocks, self.weight.shape[1]).transpose(0, 1)  # (G, N, I/G)
        if self.tape is None:
            y = torch.bmm(x, self.weight)  # (G, N, O/G); autocast casts the weight once per update
        else:
            y = self.tape.matmul(x)
        return y.transpose(0, 1).reshape(*lead, -1) + self.bias.to(y.dtype)


class ConvEncoder(nn.Module):
    r"""CNN encoder e_t = f_o(o_t) for 64×64×3 images (paper §2, SPEC §2).

    x = o/255 − 0.5, then 4 stages of conv(k5, stride 1, "same" padding) → maxpool 2×2 →
    RMSNorm over channels → SiLU with channels depth·(2, 3, 4, 4); 64 → 32 → 16 → 8 → 4.
    The 4×4×64 map is flattened (in H, W, C order) to E = 1024 with no dense layer after it.
    Convolutions run in channels-last memory layout, which is faster on CPUs and GPUs.

    Shapes: (..., H, W, 3) uint8 → (..., E) with E = 64·(H/16)·(W/16) for depth 16.
    """

    def __init__(self, depth: int = 16, mults=(2, 3, 4, 4), kernel: int = 5, image_size: int = 64):
        super().__init__()
        channels = [3] + [depth * m for m in mults]
        self.convs = nn.ModuleList()
        self.norms = nn.ModuleList()
        for cin, cout in zip(channels[:-1], channels[1:]):
            conv = nn.Conv2d(cin, cout, kernel, padding=kernel // 2)
            init_(conv.weight, cin * kernel * kernel)
            nn.init.zeros_(conv.bias)
            self.convs.append(conv)
            self.norms.append(RMSNorm(cout))
        final = image_size // 2 ** len(mults)
        self.out_features = channels[-1] * final * final

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        lead = image.shape[:-3]
        x = image.reshape(-1, *image.shape[-3:])  # (N, H, W, 3) uint8
        x = x.to(self.convs[0].weight.dtype) / 255.0 - 0.5
        # A (N, H, W, C) tensor permuted to NCHW is exactly the channels-last layout: no copy.
        x = x.permute(0, 3, 1, 2)
        for conv, norm in zip(self.convs, self.norms):
            x = F.max_pool2d(conv(x), 2)
            x = x.permute(0, 2, 3, 1)  # (N, H, W, C): normalise over channels at each pixel
            x = F.silu(norm(x))
            x = x.permute(0, 3, 1, 2)
        x = x.permute(0, 2, 3, 1).reshape(x.shape[0], -1)  # flatten in (H, W, C) order, (N, E)
        return x.reshape(*lead, -1)


class MLPEncoder(nn.Module):
    r"""State encoder: e_t = MLP(symlog(s_t)) with 3 hidden layers of U (SPEC §2).

    Shapes: (..., n) float → (..., U).
    """

    def __init__(self, in_features: int, units: int = 256, layers: int = 3):
        super().__init__()
        self.mlp = MLP(in_features, units, layers)
        self.out_features = units

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.mlp(symlog(state))


class Projector(nn.Module):
    r"""The R2 projector z_t = P f_t, one trainable bias-free Linear F → E (paper §2, SPEC §4.2).

    Shapes: (..., F) → (..., E).
    """

    def __init__(self, feat_size: int, embed_size: int):
        super().__init__()
        self.linear = linear(feat_size, embed_size, bias=False)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.linear(feat)


def _upsample_taps() -> torch.Tensor:
    r"""A[a, p, d] = 1 where tap d (offset d − 2) of a 5-tap filter on a 2× nearest-upsampled
    signal, at output phase a, reads the low-resolution sample at offset p − 1:
    p = ⌊(a + d − 2) / 2⌋ + 1. Shape (2, 3, 5)."""
    taps = torch.zeros(2, 3, 5)
    for a in range(2):
        for d in range(5):
            taps[a, (a + d - 2) // 2 + 1, d] = 1.0
    return taps


def upsample_conv(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:
    r"""conv5(nearest_upsample_2×(x)) computed at the low resolution, exactly (sub-pixel form).

    Every output pixel (2i + a, 2j + b) of a 5×5 "same" convolution of the upsampled map reads
    only the 3×3 low-resolution neighbourhood of (i, j), so the pair equals one 3×3 convolution
    with 4·C_out channels, one per output phase (a, b):

        W₃[(a, b, o), c, p, q] = Σ_{d, e} A[a, p, d] A[b, q, e] W₅[o, c, d, e]     (A: _upsample_taps)
        y[n, 2i + a, 2j + b, o] = (W₃ ⋆ x)[n, i, j, (a, b, o)] + bias[o]

    and the zero padding of 2 at the high resolution is the zero padding of 1 at the low one.
    It does 36/100 of the multiply-adds of the upsample-then-convolve form and never builds the
    upsampled map; the parameters are W₅ and their gradient flows through the fold.

    Shapes: x (N, H, W, C_in) channels last, weight (C_out, C_in, 5, 5), bias (C_out,)
    → (N, H, W, 2, 2, C_out): phase (a, b) of pixel (i, j) at [n, i, j, a, b]; a per-pixel
    operation (RMSNorm over channels) can run on this layout before ``interleave_phases``.
    """
    num, height, width, _ = x.shape
    cout = weight.shape[0]
    folded = torch.einsum("apd,bqe,ocde->abocpq", taps.to(weight.dtype), taps.to(weight.dtype), weight)
    folded = folded.reshape(4 * cout, *folded.shape[3:])  # (4·C_out, C_in, 3, 3), channels (a, b, o)
    y = F.conv2d(x.permute(0, 3, 1, 2), folded, bias.repeat(4), padding=1)  # NCHW view of NHWC memory
    return y.permute(0, 2, 3, 1).reshape(num, height, width, 2, 2, cout)


def interleave_phases(y: torch.Tensor) -> torch.Tensor:
    """(N, H, W, 2, 2, C) phases → the (N, 2H, 2W, C) image, pixel (2i + a, 2j + b) = y[:, i, j, a, b]."""
    num, height, width, _, _, channels = y.shape
    return y.permute(0, 1, 3, 2, 4, 5).reshape(num, 2 * height, 2 * width, channels)


class ConvDecoder(nn.Module):
    r"""DreamerV3's image decoder, for the decoder baseline (``--rep-loss dreamer``, SPEC §12).

        x = SiLU(RMSNorm(BlockLinear_G(h) + MLP_{2U}(z)))  as a 4×4×C map, C = 4·depth, where
            block g of the h path fills channels g·C/G … (g+1)·C/G − 1 at all 16 positions
        3 × [nearest 2× upsample → conv5 → RMSNorm → SiLU]   channels depth·(4, 3, 2)
        nearest 2× upsample → conv5 → 3 channels → sigmoid   (64×64×3 in [0, 1])

    Each "upsample → conv5" is computed in its exact sub-pixel form (``upsample_conv``): the
    same function and parameters (5×5 kernels) with 2.8× fewer multiply-adds. The z path is one
    hidden layer of 2U followed by a linear map (our reading of "MLP 2U").
    Shapes: stoch (..., S·K), deter (..., D) → (..., H, W, 3).
    """

    def __init__(self, stoch_size: int, deter: int, blocks: int, units: int, depth: int = 16,
                 mults=(2, 3, 4, 4), kernel: int = 5, image_size: int = 64):
        super().__init__()
        assert kernel == 5, "the sub-pixel form (upsample_conv) is written for 5×5 kernels"
        self.minres = image_size // 2 ** len(mults)  # 4 for 64×64
        channels = [depth * m for m in mults][::-1]  # 64, 64, 48, 32 at depth 16
        self.channels = channels[0]
        flat = self.minres ** 2 * self.channels
        self.from_deter = BlockLinear(deter, flat, blocks)
        self.from_stoch = nn.Sequential(hidden_layer(stoch_size, 2 * units), linear(2 * units, flat))
        self.in_norm = RMSNorm(self.channels)
        self.convs, self.norms = nn.ModuleList(), nn.ModuleList()
        for cin, cout in zip(channels, channels[1:] + [3]):
            conv = nn.Conv2d(cin, cout, kernel, padding=kernel // 2)
            init_(conv.weight, cin * kernel * kernel)
            nn.init.zeros_(conv.bias)
            self.convs.append(conv)
            if cout != 3:
                self.norms.append(RMSNorm(cout))
        self.register_buffer("taps", _upsample_taps(), persistent=False)

    def forward(self, stoch: torch.Tensor, deter: torch.Tensor) -> torch.Tensor:
        lead = deter.shape[:-1]
        res, channels, groups = self.minres, self.channels, self.from_deter.blocks
        # Block g (fed by chunk g of h) writes C/G channels at every one of the 4×4 positions.
        from_deter = self.from_deter(deter.reshape(-1, deter.shape[-1]))  # (N, G·4·4·C/G)
        from_deter = from_deter.reshape(-1, groups, res, res, channels // groups).permute(0, 2, 3, 1, 4)
        from_stoch = self.from_stoch(stoch.reshape(-1, stoch.shape[-1])).reshape(-1, res, res, channels)
        x = from_deter.reshape(-1, res, res, channels) + from_stoch  # (N, 4, 4, C) channels last
        x = F.silu(self.in_norm(x))
        for index, conv in enumerate(self.convs):
            y = upsample_conv(x, conv.weight, conv.bias, self.taps)  # (N, H, W, 2, 2, C')
            if index < len(self.norms):
                y = F.silu(self.norms[index](y))  # per pixel, so before the interleave
            x = interleave_phases(y)  # (N, 2H, 2W, C')
        image = torch.sigmoid(x)  # (N, H, W, 3)
        return image.reshape(*lead, *image.shape[1:])


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
