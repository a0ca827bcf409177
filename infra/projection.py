r"""How long a run on a CPU will take, said once from its first updates.

The paper's recipe (the 12M model, 1.01M frames, about 252k updates) is a GPU's work: on a CPU
it runs for weeks. Such a run times its first updates and prints one line with the projected
time of its updates and the recipe made for a CPU (``--recipe cpu``, docs/results.md), then
goes on: the user decides. Nothing is printed for a recipe other than the paper's, for the
debug and small models, or on a GPU.
"""

from __future__ import annotations

import sys
import time

SMALL_SIZES = ("debug", "small")  # the models a CPU trains in hours (config.SIZES)


def wants_projection(cfg, device) -> bool:
    """Whether a run of ``cfg`` on ``device`` says its projected time: the paper's recipe at a paper
    size on a CPU."""
    return device.type == "cpu" and getattr(cfg, "recipe", "paper") == "paper" and cfg.size not in SMALL_SIZES


def duration(seconds: float) -> str:
    """``seconds`` as the largest unit that reads well: 40 minutes, 7.5 hours, 15 days."""
    if seconds < 5400:
        return f"{seconds / 60:.0f} minutes"
    if seconds < 2 * 86400:
        return f"{seconds / 3600:.1f} hours"
    return f"{seconds / 86400:.0f} days"


class UpdateClock:
    """Times ``timed`` updates after ``skip`` (the first updates pay one-off costs), then prints the
    projection for ``total`` updates once (``file``: stderr)."""

    def __init__(self, total: int, size: str, skip: int = 2, timed: int = 3, file=None):
        self.total, self.size, self.skip, self.timed = total, size, skip, timed
        self.file = file if file is not None else sys.stderr
        self.calls, self.start, self.done = 0, None, False

    def tick(self) -> None:
        """Call once after each update."""
        if self.done:
            return
        self.calls += 1
        if self.calls == self.skip:
            self.start = time.perf_counter()
        elif self.calls == self.skip + self.timed:
            per_update = (time.perf_counter() - self.start) / self.timed
            print(f"\nnote: on this CPU an update of the {self.size} model takes {per_update:.1f} s, so this run's "
                  f"{self.total:,} updates need about {duration(per_update * self.total)} (the updates alone); "
                  "the paper's recipe is a GPU's work, and --recipe cpu is the small model that learns on a "
                  "CPU (docs/results.md)", file=self.file)
            self.done = True
