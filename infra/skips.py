r"""Updates skipped for a NaN/Inf loss or gradient: counted, and too many in a row stop the run.

An update whose loss or gradient is not finite skips its optimiser step: the weights, LaProp's
state and the update count stay as they were (``agent.Agent.update``). ``max_skips`` of them in a row stop the run with the offending batch saved and a word on which
checkpoint to resume from. With the replay in host memory the flag of each update is read as it
comes (the write-back copies the latents there anyway); with the replay on the GPU the consecutive skips are
counted on the device and read only with the train metrics, so that no update waits on the host.
"""

from __future__ import annotations

import torch

from infra import checkpoint
from infra.files import atomic_write


class NonFiniteUpdates(RuntimeError):
    """Too many consecutive updates had a NaN/Inf loss or gradient; the run stopped."""


class SkipGuard:
    """The skip bookkeeping of one ``infra.run.Run`` (its progress, agent, logger, settings and
    checkpoint summaries)."""

    def __init__(self, run):
        self.run = run
        self._skip_counts = None  # on the device: (the run of skips now, the longest since the last read)

    def on_host(self, finite: bool, sample: dict) -> bool:
        """The skip count of a replay in host memory, as the host knows each update's flag."""
        p, agent = self.run.progress, self.run.agent
        if finite:
            p.skips_in_a_row = 0
            return True
        p.skips_in_a_row += 1
        self.run.logger.write(p.step, {"opt/skipped": int(agent.skipped), "opt/skips_in_a_row": p.skips_in_a_row})
        self.run.logger.progress(p.step, int(agent.updates))  # current at a stop too
        if p.skips_in_a_row >= self.run.cfg.max_skips:
            raise self.stop(sample)
        return False

    def on_device(self, finite, sample: dict, read: bool) -> int | None:
        """Consecutive skips on the device: the run now and the longest since the last read (both
        start from the checkpoint's count). ``read``: copy them to the host (one transfer), stop
        the run if the longest reached ``max_skips``, and return the run now."""
        if self._skip_counts is None:  # (run now, longest since the last read)
            self._skip_counts = torch.full((2,), self.run.progress.skips_in_a_row, dtype=torch.int64,
                                           device=finite.device)
        counts = self._skip_counts
        now = torch.where(finite, 0, counts[0] + 1)
        counts.copy_(torch.stack([now, torch.maximum(counts[1], now)]))
        if not read:
            return None
        in_a_row, longest = counts.tolist()
        counts[1] = in_a_row
        if longest >= self.run.cfg.max_skips:
            self.run.progress.skips_in_a_row = longest
            raise self.stop(sample)
        return in_a_row

    def stop(self, sample: dict) -> NonFiniteUpdates:
        """Save the offending batch for inspection and say which checkpoint to resume from: the last
        one, unless no update after it was finite (its weights may then be the cause) and the one
        before it is kept."""
        path = self.run.logdir / "nonfinite_batch.pt"
        atomic_write(path, lambda handle: torch.save({k: v.cpu() for k, v in sample.items()}, handle))
        p, updates = self.run.progress, int(self.run.agent.updates)
        last, previous = self.run.logdir / "checkpoint.pt", self.run.logdir / checkpoint.PREVIOUS
        frame = f"frame {self.run.current['step']}" if self.run.current else "none written"
        if self.run.current is None or updates > self.run.current["updates"]:
            advice = f"{last} ({frame}) is the last good checkpoint: resume from it with a lower --lr"
        elif self.run.previous is None:
            advice = f"{last} ({frame}) is the only checkpoint kept: resume from it with a lower --lr"
        else:
            advice = (f"no update since {last} ({frame}) was finite, so its weights may be the cause: resume "
                      f"from the checkpoint before it, {previous} (frame {self.run.previous['step']}), by renaming "
                      "that file to checkpoint.pt, with a lower --lr")
        return NonFiniteUpdates(
            f"{p.skips_in_a_row} consecutive updates had a non-finite loss or gradient (frame {p.step}, "
            f"after {updates} good updates): saved the last batch to {path}; {advice}")
