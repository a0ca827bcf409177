r"""Dashboards beside metrics.jsonl: TensorBoard (always, when installed) and W&B (``--wandb``).

metrics.jsonl stays the record the tools read; a dashboard mirrors it. Every scalar of a
metrics.jsonl record goes to the run folder's TensorBoard event file under the same name at the
same step (frames), so ``tensorboard --logdir runs`` shows every run. An evaluation's video goes
there too, as an animated GIF (encoded here with Pillow: TensorBoard's own ``add_video`` needs
moviepy). With ``--wandb PROJECT`` the same scalars go to a W&B run whose id is kept in the run
folder (``wandb_id``), so a resumed run continues its W&B run; W&B is an optional extra
(``pip install -r requirements-wandb.txt``), and its offline mode (``WANDB_MODE=offline``) works
without an account.
"""

from __future__ import annotations

import io
import sys
import uuid
from pathlib import Path

import numpy as np


def gif_bytes(frames: np.ndarray, fps: int) -> bytes:
    """(T, H, W, 3) uint8 frames → an animated GIF that loops, ``fps`` frames a second."""
    from PIL import Image
    images = [Image.fromarray(np.asarray(frame, dtype=np.uint8)) for frame in frames]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps),
                   loop=0)
    return buffer.getvalue()


class TensorBoard:
    """The run folder's TensorBoard event file. A resumed run passes ``start`` (the checkpoint's
    frame): the events an interrupted run wrote after it are dropped (``purge_step``)."""

    def __init__(self, logdir: Path, start: int = 0):
        from torch.utils.tensorboard import SummaryWriter  # needs the tensorboard package
        self.writer = SummaryWriter(str(logdir), purge_step=start + 1 if start else None)

    def scalars(self, step: int, metrics: dict) -> None:
        for name, value in metrics.items():
            self.writer.add_scalar(name, value, step)
        self.writer.flush()

    def video(self, name: str, frames: np.ndarray, step: int, fps: int) -> None:
        from tensorboard.compat.proto.summary_pb2 import Summary
        _, height, width, channels = frames.shape
        image = Summary.Image(height=height, width=width, colorspace=channels,
                              encoded_image_string=gif_bytes(frames, fps))
        self.writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=name, image=image)]), step)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class WandB:
    """A W&B run mirroring the scalars (and the videos, as GIFs) of this run folder."""

    def __init__(self, logdir: Path, project: str, config: dict):
        import wandb
        self.wandb = wandb
        id_file = Path(logdir) / "wandb_id"
        run_id = id_file.read_text().strip() if id_file.is_file() else uuid.uuid4().hex[:8]
        self.run = wandb.init(project=project, id=run_id, resume="allow", config=config, dir=str(logdir),
                              name=Path(logdir).name)
        if not id_file.is_file():
            id_file.write_text(run_id + "\n")

    def scalars(self, step: int, metrics: dict) -> None:
        self.run.log(dict(metrics), step=step)

    def video(self, name: str, frames: np.ndarray, step: int, fps: int) -> None:
        self.run.log({name: self.wandb.Video(io.BytesIO(gif_bytes(frames, fps)), format="gif")}, step=step)

    def close(self) -> None:
        self.run.finish()


def missing_wandb() -> str | None:
    """The one-line reason ``--wandb`` cannot work here, or None when wandb imports."""
    try:
        import wandb  # noqa: F401
    except ImportError:
        return "--wandb needs the wandb package: pip install -r requirements-wandb.txt (or leave --wandb out)"
    return None


def open_dashboards(logdir: Path, start: int = 0, wandb_project: str = "", config: dict | None = None) -> list:
    """The dashboards of a run: TensorBoard when it is installed (one line on stderr when it is
    not), W&B when ``wandb_project`` is given (checked beforehand with ``missing_wandb``)."""
    dashboards = []
    try:
        dashboards.append(TensorBoard(logdir, start))
    except ImportError:
        print("note: tensorboard is not installed, so only metrics.jsonl is written "
              "(pip install -r requirements.txt installs it)", file=sys.stderr)
    if wandb_project:
        dashboards.append(WandB(logdir, wandb_project, config or {}))
    return dashboards
