"""Tests of baselines/augment.py: the random shift against a hand-written edge-padded roll and
against the bilinear grid-sampling form of the official code."""

import pytest
import torch
import torch.nn.functional as F

from baselines.augment import random_shift, translate


def naive_shift(frame, dy, dx):
    """out[i][j] = frame[min(max(i + dy, 0), H − 1)][min(max(j + dx, 0), W − 1)], by loops: a roll
    by (−dy, −dx) whose wrapped-around rows and columns are replaced by the edge pixels."""
    height, width = frame.shape[0], frame.shape[1]
    out = torch.empty_like(frame)
    for i in range(height):
        for j in range(width):
            out[i, j] = frame[min(max(i + dy, 0), height - 1), min(max(j + dx, 0), width - 1)]
    return out


def bilinear_grid_shift(frame, sy, sx, pad):
    """The official formulation: replicate-pad by ``pad``, then bilinear grid_sample at the first
    H × W pixel centres of the padded frame moved by (sy, sx) ∈ {0, …, 2·pad}² pixels."""
    height, width, _ = frame.shape
    x = F.pad(frame.permute(2, 0, 1)[None].double(), (pad, pad, pad, pad), mode="replicate")
    hp, wp = height + 2 * pad, width + 2 * pad
    ys = torch.linspace(-1 + 1 / hp, 1 - 1 / hp, hp, dtype=torch.float64)[:height] + sy * 2.0 / hp
    xs = torch.linspace(-1 + 1 / wp, 1 - 1 / wp, wp, dtype=torch.float64)[:width] + sx * 2.0 / wp
    grid = torch.stack([xs[None, :].expand(height, width), ys[:, None].expand(height, width)], -1)[None]
    out = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out[0].permute(1, 2, 0)


def unique_images(batch, time, height=8, width=8, channels=3):
    """uint8 frames whose every pixel (per frame and channel) has a distinct value (mod 256),
    so a shift can be read back from the output."""
    index = torch.arange(batch * time * height * width * channels)
    return (index % 251).to(torch.uint8).reshape(batch, time, height, width, channels)


def test_translate_equals_edge_padded_roll():
    images = unique_images(3, 2, 7, 9)
    offsets = torch.tensor([[2, -1], [-3, 3], [0, 0]])
    out = translate(images, offsets)
    assert out.shape == images.shape and out.dtype == torch.uint8
    for b in range(3):
        for t in range(2):
            expected = naive_shift(images[b, t], int(offsets[b, 0]), int(offsets[b, 1]))
            assert torch.equal(out[b, t], expected), (b, t)
    # A shift of 2 rows moves the content up: output row 0 shows input row 2; the last rows repeat the edge.
    assert torch.equal(out[0, 0, 0, 1:], images[0, 0, 2, :-1])
    assert torch.equal(out[0, 0, -1], out[0, 0, -2]) and torch.equal(out[0, 0, -2], out[0, 0, -3])


def test_translate_equals_official_bilinear_grid_sample():
    """Bilinear sampling at integer offsets is exact: the crop is the official function."""
    pad = 3
    frame = torch.rand(10, 12, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    for sy in range(2 * pad + 1):
        for sx in range(2 * pad + 1):
            expected = bilinear_grid_shift(frame, sy, sx, pad)
            out = translate(frame[None, None], torch.tensor([[sy - pad, sx - pad]]))[0, 0]
            torch.testing.assert_close(out, expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
def test_random_shift_shape_dtype_range(dtype):
    gen = torch.Generator().manual_seed(1)
    images = torch.randint(10, 200, (4, 5, 16, 16, 3), generator=gen).to(dtype)
    out = random_shift(images, 3, generator=gen)
    assert out.shape == images.shape and out.dtype == dtype
    assert out.min() >= images.min() and out.max() <= images.max()
    for b in range(4):  # every output value is a pixel of the same sequence
        assert set(out[b].flatten().tolist()) <= set(images[b].flatten().tolist())


def test_random_shift_zero_pad_is_identity():
    images = unique_images(3, 4)
    out = random_shift(images, 0, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out, images)


def recover_offset(out_frame, frame, pad):
    """(dy, dx) read back from where output pixel (pad, pad) came from (the values are unique),
    then checked against the whole hand-written shifted frame."""
    where = (frame[:, :, 0] == out_frame[pad, pad, 0]).nonzero()
    assert where.shape[0] == 1
    dy, dx = int(where[0, 0]) - pad, int(where[0, 1]) - pad
    assert -pad <= dy <= pad and -pad <= dx <= pad
    assert torch.equal(out_frame, naive_shift(frame, dy, dx))
    return dy, dx


def test_random_shift_one_offset_per_sequence_uniform_range():
    batch, time, pad = 40, 3, 3
    images = unique_images(batch, time)
    out = random_shift(images, pad, generator=torch.Generator().manual_seed(2))
    offsets = []
    for b in range(batch):
        per_frame = {recover_offset(out[b, t], images[b, t], pad) for t in range(time)}
        assert len(per_frame) == 1, f"sequence {b} got several shifts {per_frame}"
        offsets.append(per_frame.pop())
    assert len(set(offsets)) > 10  # different sequences, different shifts
    # Many draws cover the whole range {−3, …, 3} in both directions, and never beyond it.
    many = random_shift(unique_images(300, 1), pad, generator=torch.Generator().manual_seed(3))
    drawn = [recover_offset(many[b, 0], unique_images(300, 1)[b, 0], pad) for b in range(300)]
    assert {dy for dy, _ in drawn} == set(range(-pad, pad + 1))
    assert {dx for _, dx in drawn} == set(range(-pad, pad + 1))


def test_random_shift_generator_reproducible():
    images = unique_images(6, 2)
    first = random_shift(images, 3, generator=torch.Generator().manual_seed(5))
    second = random_shift(images, 3, generator=torch.Generator().manual_seed(5))
    other = random_shift(images, 3, generator=torch.Generator().manual_seed(6))
    assert torch.equal(first, second) and not torch.equal(first, other)
