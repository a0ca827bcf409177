r"""Evaluation videos: the agent's view beside a larger render of the same states, written as
an .mp4 (or a .gif where ffmpeg is missing)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def side_by_side(views: np.ndarray | None, renders: np.ndarray, gap: int = 4) -> np.ndarray:
    r"""Video frames: the agent's (T, h, w, 3) views, each pixel repeated to the renders' height,
    left of the (T, H, W, 3) renders of the same states, with a ``gap``-pixel white bar between.
    Without views (a state-observation run) the renders alone."""
    if views is None:
        return renders
    scale = max(1, renders.shape[1] // views.shape[1])
    views = views.repeat(scale, 1).repeat(scale, 2)
    height = max(views.shape[1], renders.shape[1])
    pad = lambda x: np.pad(x, ((0, 0), (0, height - x.shape[1]), (0, 0), (0, 0)))  # noqa: E731
    bar = np.full((len(renders), height, gap, 3), 255, np.uint8)
    return np.concatenate([pad(views), bar, pad(renders)], axis=2)


def write_video(stem: Path, frames: np.ndarray, fps: int = 25) -> Path:
    r"""Write (T, H, W, 3) uint8 frames as ``stem``.mp4 (imageio with its ffmpeg) or, where ffmpeg
    is missing, ``stem``.gif."""
    import imageio.v2 as imageio
    frames = np.asarray(frames)
    stem.parent.mkdir(parents=True, exist_ok=True)
    try:
        path = stem.with_suffix(".mp4")
        imageio.mimwrite(path, list(frames), fps=fps, macro_block_size=1)
    except Exception:  # no ffmpeg plugin or binary: an animated GIF needs only pillow
        path = stem.with_suffix(".gif")
        imageio.mimwrite(path, list(frames), duration=1 / fps, loop=0)
    return path
