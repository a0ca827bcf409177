r"""The replay on disk, so that a resumed run keeps its data (``PersistentReplay``).

``PersistentReplay`` is ``replay.Replay`` plus files: every step is also written to disk as it is
collected. Each ``chunk_steps`` steps of all envs become one compressed
``chunk-<first>-<end>.npz`` (global step indices, end exclusive) of the fields that never change
after ``add`` (observations, action, reward, flags). The latents (z, h), which the write-back
keeps changing, are written whole by ``save_latents`` at each checkpoint. Every file is written to
a temporary name, flushed, fsync'ed and renamed (``infra.files.atomic_write``), so a crash never
leaves a partial file under a real name; ``load`` rebuilds the ring as it was at the checkpoint
from the chunks (skipping what is missing or unreadable, with a warning) and ``prune`` removes
files the ring no longer needs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from infra.files import atomic_write
from replay import LATENT_FIELDS, Replay

CHUNK_BYTES = 32 << 20  # default chunk size: about 32 MB of step data per file


class PersistentReplay(Replay):
    r"""``Replay`` that also keeps its steps in chunk files under ``directory``.

    Args:
        capacity, num_envs, spec, device, seed: as ``Replay``.
        directory: where to write the steps as they are collected.
        chunk_steps: steps per env in one chunk file (default: about ``CHUNK_BYTES`` per file).
    """

    def __init__(self, capacity: int, num_envs: int, spec: dict, device="cpu", seed: int = 0,
                 directory=None, chunk_steps: int | None = None):
        super().__init__(capacity, num_envs, spec, device, seed)
        self.directory = Path(directory) if directory is not None else None
        self.saved = 0  # global index up to which the steps are in chunk files
        if chunk_steps is None:
            fixed = {name: value for name, value in spec.items() if name not in LATENT_FIELDS}
            chunk_steps = CHUNK_BYTES // max(1, num_envs * self.bytes_per_step(fixed))
        self.chunk_steps = max(1, min(int(chunk_steps), self.length))

    def add(self, step: dict):
        """``Replay.add``, then a chunk file once ``chunk_steps`` new steps are in."""
        super().add(step)
        if self.directory is not None and self.added - self.saved >= self.chunk_steps:
            self.flush()

    def state_dict(self) -> dict:
        """Ring position, fill, steps added and the sampling generator (the data is on disk)."""
        return {"pos": self.pos, "size": self.size, "added": self.added, "rng": self.rng.bit_generator.state}

    def _slots(self, first: int, end: int) -> torch.Tensor:
        """Ring indices of the global steps first … end − 1."""
        return torch.arange(first, end, device=self.device) % self.length

    def flush(self) -> None:
        """Write the steps added since the last flush to chunk files (at most ``chunk_steps`` each)."""
        if self.directory is None:
            return
        self.directory.mkdir(parents=True, exist_ok=True)
        while self.saved < self.added:
            first, end = self.saved, min(self.added, self.saved + self.chunk_steps)
            slots = self._slots(first, end)
            arrays = {name: store[slots].cpu().numpy() for name, store in self.data.items()
                      if name not in LATENT_FIELDS}  # each (n, num_envs, ...)
            atomic_write(self.directory / f"chunk-{first:012d}-{end:012d}.npz",
                         lambda handle: np.savez_compressed(handle, **arrays))
            self.saved = end

    def save_latents(self) -> str:
        """Write the stored (z, h) of the ring, oldest step first; returns the files' prefix.

        Called at each checkpoint, after ``flush``. The prefix names the global step the snapshot
        ends at, so a crash between writing it and writing the checkpoint leaves the previous
        snapshot (still named by the previous checkpoint) intact.
        """
        prefix = f"latents-{self.added:012d}"
        self.directory.mkdir(parents=True, exist_ok=True)
        slots = self._slots(self.added - self.size, self.added)
        for name in LATENT_FIELDS:
            atomic_write(self.directory / f"{prefix}-{name}.npy",
                         lambda handle: _write_npy(handle, self.data[name], slots))
        return prefix

    def load(self, state: dict, latents: str | None) -> list[str]:
        r"""Rebuild the ring as it was when ``state`` (a ``state_dict``) was saved; returns warnings.

        Reads the chunk files of the last min(size, length) global steps before ``state["added"]``,
        newest first, and stops at the first one that is missing or unreadable: the ring then
        holds fewer (but contiguous) steps. The latents come from the snapshot ``latents``; if it
        cannot be read they stay zero. Reads only; ``prune`` cleans up afterwards.
        """
        warnings = []
        added = int(state["added"])
        lowest = added - min(int(state["size"]), self.length)
        chunks = {end: (first, path) for first, end, path in self._chunk_files() if end <= added}
        cursor = added
        while cursor > lowest:  # walk back from the newest step
            if cursor not in chunks:
                warnings.append(f"replay: no chunk file ends at step {cursor}; keeping {added - cursor} steps per env")
                break
            first, path = chunks[cursor]
            try:
                with np.load(path) as arrays:
                    part = {name: arrays[name] for name in self.data if name not in LATENT_FIELDS}
                take = max(first, lowest)
                for name, array in part.items():
                    expected = (cursor - first, *self.data[name].shape[1:])
                    if array.shape != expected:
                        raise ValueError(f"{name} has shape {array.shape}, expected {expected}")
                    self.data[name][self._slots(take, cursor)] = torch.as_tensor(
                        array[take - first:]).to(self.device, self.data[name].dtype)
            except Exception as exc:  # a damaged or foreign file: keep what is readable
                warnings.append(f"replay: skipping unreadable {path.name} ({type(exc).__name__}: {exc}); "
                                f"keeping {added - cursor} steps per env")
                break
            cursor = take
        self.added = self.saved = added
        self.pos, self.size = added % self.length, added - cursor
        self.rng.bit_generator.state = state["rng"]
        for name in LATENT_FIELDS:  # zero unless the snapshot below restores them
            self.data[name][self._slots(cursor, added)] = 0
        if latents is not None and self.size:
            saved_first = added - int(state["size"])  # the snapshot holds steps saved_first … added − 1
            try:
                for name in LATENT_FIELDS:
                    array = np.load(self.directory / f"{latents}-{name}.npy", mmap_mode="r")
                    if array.shape != (int(state["size"]), *self.data[name].shape[1:]):
                        raise ValueError(f"shape {array.shape}")
                    rows = np.array(array[cursor - saved_first:])  # a writable copy of the memmap
                    self.data[name][self._slots(cursor, added)] = torch.as_tensor(rows).to(
                        self.device, self.data[name].dtype)
            except Exception as exc:
                warnings.append(f"replay: latents snapshot {latents} unreadable ({type(exc).__name__}: {exc}); "
                                "the stored latents restart from zero")
        return warnings

    def prune(self, keep_latents: str | None = None) -> None:
        """Delete files the ring does not need: chunks wholly before the ring or after ``added``,
        latents snapshots other than ``keep_latents``, and temporary files left by a crash."""
        if self.directory is None or not self.directory.is_dir():
            return
        oldest = self.added - self.size
        for first, end, path in self._chunk_files():
            if end <= oldest or end > self.added:
                path.unlink()
        for path in self.directory.iterdir():
            stale_latents = path.name.startswith("latents-") and not (
                keep_latents and path.name.startswith(keep_latents + "-"))
            if stale_latents or path.name.endswith(".tmp"):
                path.unlink()

    def _chunk_files(self) -> list:
        """(first, end, path) of every chunk file in the directory (names that do not parse are ignored)."""
        found = []
        if self.directory is not None and self.directory.is_dir():
            for path in self.directory.glob("chunk-*-*.npz"):
                try:
                    first, end = (int(part) for part in path.stem.split("-")[1:])
                except ValueError:
                    continue
                if first < end:
                    found.append((first, end, path))
        return found


def _write_npy(handle, store: torch.Tensor, slots: torch.Tensor, rows: int = 4096) -> None:
    """Write store[slots] as one .npy array, a few thousand rows at a time (bounded host memory)."""
    shape = (len(slots), *store.shape[1:])
    dtype = np.dtype(str(store.dtype).replace("torch.", ""))
    np.lib.format.write_array_header_1_0(handle, {"descr": np.lib.format.dtype_to_descr(dtype),
                                                 "fortran_order": False, "shape": shape})
    for start in range(0, len(slots), rows):
        handle.write(store[slots[start:start + rows]].cpu().numpy().tobytes())


