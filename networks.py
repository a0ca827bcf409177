r"""Network building blocks of R2-Dreamer (paper §2: DreamerV3's architecture, RMSNorm and SiLU).

* ``init_`` — truncated-normal init σ = 1.1368·√(1/fan_in) at ±2σ, zero bias.
* ``RMSNorm`` — y = x / √(mean(x²) + ε) · g with ε = 1e-4, statistics in float32.
* ``MLP`` — hidden layers Linear → RMSNorm → SiLU, then an optional output Linear whose
  weight is multiplied by ``outscale`` after init (reward/critic 0, actor 0.01).
* ``BlockLinear`` — G independent (I/G → O/G) matrices, the block-GRU's layers.
* ``ConvEncoder`` — 4 × [conv5 → maxpool2 → RMSNorm → SiLU] on 64×64 images → E = 1024.
* ``MLPEncoder`` — symlog then 3 hidden layers, for ``--obs state``.
* ``Projector`` — the bias-free linear map F → E of the R2 loss (paper §2).

Every layer here is the plain definition; ``fast/`` holds tested drop-in replacements that
``fast.apply(agent)`` puts on one agent's layers (``fast/rmsnorm.py`` for ``RMSNorm.forward``). The decoder of
the DreamerV3 baseline is ``baselines/decoder.py``.

Shapes: N rows of a flattened batch, H×W×C an image (channels last), F feature, E embedding.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from distributions import symlog

RMS_EPS = 1e-4  # every RMSNorm uses ε = 1e-4 (the official code's value)


class RMSNorm(nn.RMSNorm):
    r"""RMSNorm over the last dimension (paper §2):

        y = x / √(mean(x²) + ε) · g,    ε = 1e-4, g initialised to 1, no bias.

    Computed in float32 whatever the input dtype (float64 stays float64), so that the mean of
    squares of a bfloat16 activation is accumulated in float32; the output has the input's
    dtype (bfloat16 under autocast, float64 in tests). The cast back is explicit: CUDA's
    autocast lists ``rms_norm`` among its float32 ops and would return float32.

    Shapes: (..., dim) → (..., dim).
    """

    def __init__(self, dim: int, eps: float = RMS_EPS):
        super().__init__(dim, eps=eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        acc = torch.promote_types(x.dtype, torch.float32)
        y = F.rms_norm(x.to(acc), self.normalized_shape, self.weight.to(acc), self.eps)
        return y.to(x.dtype)


def init_(weight: torch.Tensor, fan_in: int, outscale: float = 1.0) -> torch.Tensor:
    r"""Truncated-normal init in place: w ~ N(0, σ²) cut at ±2σ, σ = 1.1368·√(1/fan_in), times outscale.

    The factor 1.1368 restores the variance lost by truncating at two standard deviations (the
    official code's initialiser). ``outscale`` = 0 gives an all-zero layer (reward and critic
    outputs start at 0).
    """
    std = 1.1368 * math.sqrt(1.0 / fan_in)
    with torch.no_grad():
        nn.init.trunc_normal_(weight, 0.0, std, -2.0 * std, 2.0 * std)
        weight.mul_(outscale)
    return weight


def linear(in_features: int, out_features: int, bias: bool = True, outscale: float = 1.0) -> nn.Linear:
    """An ``nn.Linear`` with the ``init_`` initialisation (fan_in = in_features, zero bias)."""
    layer = nn.Linear(in_features, out_features, bias=bias)
    init_(layer.weight, in_features, outscale)
    if bias:
        nn.init.zeros_(layer.bias)
    return layer


def hidden_layer(in_features: int, units: int) -> nn.Sequential:
    """Linear (with bias) → RMSNorm → SiLU, the hidden layer used everywhere (paper §2)."""
    return nn.Sequential(linear(in_features, units), RMSNorm(units), nn.SiLU())


class MLP(nn.Module):
    r"""``layers`` hidden layers of width ``units`` and an optional output layer (paper §2).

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
    r"""Block-diagonal linear layer: G blocks, each its own (I/G → O/G) matrix (paper §2).

    y_g = x_g W_g for the g-th contiguous chunk x_g of the input, y = [y_1, …, y_G] + b.
    Initialised with fan_in = I (the full width, as the official code does, not I/G).

    Shapes: (..., I) → (..., O).
    """

    def __init__(self, in_features: int, out_features: int, blocks: int):
        super().__init__()
        assert in_features % blocks == 0 and out_features % blocks == 0
        self.blocks = blocks
        self.weight = nn.Parameter(torch.empty(blocks, in_features // blocks, out_features // blocks))
        self.bias = nn.Parameter(torch.zeros(out_features))
        init_(self.weight, in_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        x = x.reshape(-1, self.blocks, self.weight.shape[1]).transpose(0, 1)  # (G, N, I/G)
        y = torch.bmm(x, self.weight)  # (G, N, O/G): y_g = x_g W_g for every block at once
        return y.transpose(0, 1).reshape(*lead, -1) + self.bias.to(y.dtype)


class ConvEncoder(nn.Module):
    r"""CNN encoder e_t = f_o(o_t) for 64×64×3 images (paper §2).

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
    r"""State encoder: e_t = MLP(symlog(s_t)) with 3 hidden layers of U (paper §2).

    Shapes: (..., n) float → (..., U).
    """

    def __init__(self, in_features: int, units: int = 256, layers: int = 3):
        super().__init__()
        self.mlp = MLP(in_features, units, layers)
        self.out_features = units

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.mlp(symlog(state))


class Projector(nn.Module):
    r"""The R2 projector P: f_t → P f_t, one trainable bias-free Linear F → E (paper §2).

    Shapes: (..., F) → (..., E).
    """

    def __init__(self, feat_size: int, embed_size: int):
        super().__init__()
        self.linear = linear(feat_size, embed_size, bias=False)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.linear(feat)


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
