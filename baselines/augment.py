r"""Random shift of image sequences: DreamerPro's augmentation (Deng et al., 2022; paper §4).

DreamerPro needs it to avoid collapse; the paper's augmentation ablation (§4) adds the same
shift to R2-Dreamer. Every sequence b of the batch gets one integer offset, kept for all of its
T frames, and each frame is shifted by it with its border pixels repeated (edge padding):

    x̃_{b,t}[i, j] = x_{b,t}[clamp(i + δy_b, 0, H − 1), clamp(j + δx_b, 0, W − 1)]
    δy_b, δx_b ~ Uniform{−p, …, p}   independently,  p = 3 px

This is "pad every frame by p pixels with replicate padding, then crop an H × W window at a
random position". The official code writes it as bilinear ``grid_sample`` of the
replicate-padded frame at the pixel centres moved by a random integer in {0, …, 2p} (its
``random_translate`` with ``max_delta`` 3, ``same_across_time`` and ``bilinear`` on): at integer
offsets bilinear interpolation returns the pixels themselves, so the crop below is the same
function, computed exactly (uint8 in, uint8 out) with an index instead of an interpolation.

Shapes: images (B, T, H, W, C) channels last, uint8 or float.
"""

from __future__ import annotations

import torch


def translate(images: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    r"""Shift every sequence by its own integer offset, repeating the edge pixels.

        out[b, t, i, j] = images[b, t, clamp(i + δy_b, 0, H − 1), clamp(j + δx_b, 0, W − 1)]

    A positive δy moves the content up (row i shows what was at row i + δy), a positive δx moves
    it left.

    Args:
        images: (B, T, H, W, C), any dtype.
        offsets: (B, 2) integers (δy, δx) per sequence.
    Returns:
        (B, T, H, W, C), the same dtype; every value is one of the input's pixels.
    """
    assert images.ndim == 5, f"expected (B, T, H, W, C) images, got {tuple(images.shape)}"
    batch, time, height, width, _ = images.shape
    assert offsets.shape == (batch, 2), f"expected ({batch}, 2) offsets, got {tuple(offsets.shape)}"
    device = images.device
    offsets = offsets.to(device=device, dtype=torch.long)
    rows = (torch.arange(height, device=device) + offsets[:, :1]).clamp(0, height - 1)  # (B, H)
    cols = (torch.arange(width, device=device) + offsets[:, 1:]).clamp(0, width - 1)  # (B, W)
    seq = torch.arange(batch, device=device)[:, None, None, None]  # (B, 1, 1, 1)
    step = torch.arange(time, device=device)[None, :, None, None]  # (1, T, 1, 1)
    return images[seq, step, rows[:, None, :, None], cols[:, None, None, :]]  # (B, T, H, W, C)


def random_shift(images: torch.Tensor, pad: int = 3, generator: torch.Generator | None = None) -> torch.Tensor:
    r"""Shift each sequence by a random integer offset in {−pad, …, pad}², the same for all of
    its frames, with edge padding (``translate``).

    Args:
        images: (B, T, H, W, C) uint8 or float.
        pad: p, the largest shift in pixels (3, as the official DreamerPro setting).
        generator: optional ``torch.Generator`` for the offsets (drawn on its device and moved
            to the images' device); by default the global generator of the images' device.
    Returns:
        (B, T, H, W, C), the same dtype; ``pad`` = 0 returns a copy of the input.
    """
    assert pad >= 0, f"pad must be non-negative, got {pad}"
    device = generator.device if generator is not None else images.device
    offsets = torch.randint(-pad, pad + 1, (images.shape[0], 2), generator=generator, device=device)  # (B, 2)
    return translate(images, offsets)


def shift_batch(batch: dict, pad: int = 3, generator: torch.Generator | None = None) -> dict:
    r"""The training batch with its images shifted (``random_shift``, one offset per sequence):
    the paper's augmentation ablation (``--augment shift``), applied by ``Agent.split_sample``.

    Args:
        batch: dict of (B, T, ...) tensors; ``image`` (B, T, H, W, C) if the agent sees pixels.
        pad: p, the largest shift in pixels.
    Returns:
        a new dict, ``image`` replaced by its shifted copy (a batch without images: the same entries).
    """
    if "image" not in batch:
        return dict(batch)
    return {**batch, "image": random_shift(batch["image"], pad, generator)}
