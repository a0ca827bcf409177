r"""DreamerV3's image decoder: the reconstruction baseline the paper compares against (paper §4).

R2-Dreamer removes this decoder (paper §2); ``--rep-loss dreamer`` puts it back, and the world
model's loss then reconstructs the image from the latent state instead of L_R2. The decoder is
written in the plain form the paper's DreamerV3 uses, nearest 2× upsampling then a 5×5
convolution; ``fast.apply(agent)`` computes each such pair in its exact sub-pixel form
(fast/upsample_conv.py: the same function and parameters, 36 % of the multiply-adds).

Shapes: N rows of a flattened batch, H×W×C an image (channels last), S·K flat stoch, D deter.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from networks import BlockLinear, RMSNorm, hidden_layer, init_, linear


class ConvDecoder(nn.Module):
    r"""DreamerV3's image decoder x̂_t = dec(z_t, h_t), for the decoder baseline (paper §4).

        x = SiLU(RMSNorm(BlockLinear_G(h) + MLP_{2U}(z)))  as a 4×4×C map, C = 4·depth, where
            block g of the h path fills channels g·C/G … (g+1)·C/G − 1 at all 16 positions
        3 × [nearest 2× upsample → conv5 → RMSNorm → SiLU]   channels depth·(4, 3, 2)
        nearest 2× upsample → conv5 → 3 channels → sigmoid   (64×64×3 in [0, 1])

    The z path is one hidden layer of 2U followed by a linear map (our reading of "MLP 2U");
    the h path is G-block-diagonal, as in the official code.

    Shapes: stoch (..., S·K), deter (..., D) → (..., H, W, 3).
    """

    def __init__(self, stoch_size: int, deter: int, blocks: int, units: int, depth: int = 16,
                 mults=(2, 3, 4, 4), kernel: int = 5, image_size: int = 64):
        super().__init__()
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

    def upsample_conv(self, x: torch.Tensor, conv: nn.Conv2d) -> torch.Tensor:
        r"""y = conv5(nearest_upsample_2×(x)), "same" padding: every pixel repeated 2×2, then
        convolved. Shapes: (N, H, W, C) channels last → (N, 2H, 2W, C')."""
        upsampled = F.interpolate(x.permute(0, 3, 1, 2), scale_factor=2, mode="nearest")  # (N, C, 2H, 2W)
        return conv(upsampled).permute(0, 2, 3, 1)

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
            x = self.upsample_conv(x, conv)  # (N, 2H, 2W, C')
            if index < len(self.norms):
                x = F.silu(self.norms[index](x))  # RMSNorm over channels at every pixel
        image = torch.sigmoid(x)  # (N, H, W, 3)
        return image.reshape(*lead, *image.shape[1:])
