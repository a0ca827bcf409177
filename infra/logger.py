r"""What a run writes as it goes: metrics.jsonl, the dashboards (TensorBoard, optionally W&B), a progress bar.

``metrics.jsonl`` has one JSON object a line, ``{"step": <frames>, <name>: <value>, ...}`` with
namespaced names (``eval/return``, ``train/loss/r2``, ...). The console shows a tqdm bar with
the frames (whole numbers), frames/s, the update count, the ETA and the last evaluation. The time
an evaluation takes (from the bar's last move to the evaluation's record) is left out of the bar's
elapsed time and rate while the run goes on, so the ETA after the frame-0 evaluation counts the
frames of training, not the minutes of evaluating. The bar's last line, when the run ends, gives
the whole run's wall-clock time since the bar started (evaluations included) and its mean rate.
Every record also goes to the dashboards of ``infra/dashboards.py`` (same names, same steps):
``tensorboard --logdir runs`` shows every run.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from infra.checkpoint import CheckpointError
from infra.dashboards import open_dashboards


class Logger:
    """metrics.jsonl, the dashboards and the progress bar.

    A resumed run passes ``start`` (the checkpoint's frame): the bar's rate counts from there, and
    TensorBoard drops the events after it that the interrupted run had written. ``wandb_project``
    (``--wandb``) adds a W&B run with ``config`` as its settings.
    """

    def __init__(self, logdir: Path, total: int, start: int = 0, wandb_project: str = "",
                 config: dict | None = None):
        self.path = Path(logdir) / "metrics.jsonl"
        self.dashboards = open_dashboards(Path(logdir), start, wandb_project, config)
        # Redrawn at most once a second on a terminal, once a minute in a log file.
        self.bar = tqdm(total=total, initial=start, unit="frame", dynamic_ncols=True, file=sys.stderr,
                        mininterval=1.0 if sys.stderr.isatty() else 60.0, smoothing=0.05,
                        bar_format="{desc}{percentage:3.0f}%|{bar}| {n:,}/{total:,} frames "
                                   "[{elapsed}<{remaining}, {rate_fmt}{postfix}]")
        self.moved_at = None  # the bar's clock at the last progress() (None: none yet, the bar's start)
        self.paused = 0.0  # seconds of evaluations left out of the bar's elapsed time, restored at close()

    def write(self, step: int, metrics: dict) -> None:
        """Append one record; evaluations also show on the progress bar. A write that fails (a
        full disk) is one line (``CheckpointError``): the checkpoints are untouched, and a resume
        cuts a torn last record back to the checkpoint's."""
        try:
            with open(self.path, "a") as handle:
                handle.write(json.dumps({"step": step, **metrics}) + "\n")
        except OSError as exc:
            raise CheckpointError(f"could not append to {self.path}: {exc.strerror or exc}; the checkpoints are "
                                  "intact: free some space and run the same command again to resume") from None
        for dashboard in self.dashboards:
            dashboard.scalars(step, metrics)
        if "eval/return" in metrics:
            self.bar.set_postfix_str(f"eval {metrics['eval/return']:.1f}", refresh=False)
            self._leave_out_evaluation()

    def _leave_out_evaluation(self) -> None:
        """Move the bar's start and last print on by the time since its last move (the evaluation
        just recorded), so that neither its elapsed time nor its rate counts it. (tqdm's own
        ``unpause`` would leave out all the time since the bar last printed: with a print a minute
        at most in a log file, that is most of the training too.)"""
        now = self.bar._time()
        since = self.bar.start_t if self.moved_at is None else self.moved_at
        pause = max(0.0, now - since)
        self.bar.start_t += pause
        self.bar.last_print_t += pause
        self.paused += pause
        self.moved_at = now

    def video(self, name: str, frames, step: int, fps: int = 25) -> None:
        """Add a (T, H, W, 3) uint8 video to the dashboards as a preview: an animated GIF of every
        other frame at half the height and width (about 2 MB and 1 s for a 500-step DMC episode
        beside its 256-pixel render); the video file in the run folder is the record."""
        preview = np.ascontiguousarray(np.asarray(frames)[::2, ::2, ::2])
        for dashboard in self.dashboards:
            dashboard.video(name, preview, step, max(1, fps // 2))

    def progress(self, step: int, updates: int) -> None:
        """Move the bar to frame ``step`` (at most its total: tqdm drops the total, which the bar's
        format prints, once the count passes it, and a run may end a few frames past --steps)."""
        step = min(step, self.bar.total)
        if step > self.bar.n:
            self.bar.update(step - self.bar.n)
        self.bar.set_description(f"{updates} updates", refresh=False)
        self.moved_at = self.bar._time()

    def close(self) -> None:
        """The bar's last line, with the run's whole wall-clock time and mean rate, then the dashboards."""
        self.bar.start_t -= self.paused  # the evaluations count again: the line is the whole run's
        self.paused = 0.0
        self.bar.close()
        for dashboard in self.dashboards:
            dashboard.close()
