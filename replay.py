r"""Sequence replay with stored latents and latent write-back (paper §3).

Storage is a ring of L = capacity / num_envs time steps for each of the num_envs parallel
environments: every field is one tensor of shape (L, num_envs, ...). Per environment step t it
holds the observation o_t, the reward r_t that arrived with it, is_first/is_last/is_terminal,
the action a_t chosen *after* seeing o_t, and the agent's filtering posterior (z_t, h_t).

``sample`` draws B slices of T + 1 consecutive steps (an env column uniformly, then a start
uniformly among the slices that fit), which may cross episode boundaries (the RSSM resets at
is_first). Position 0 of a slice provides only the context latent; positions 1 … T are the
training data, and the action fed to the RSSM with o_t is the stored a_{t−1}. After each update
``write_latents`` stores the fresh posteriors of positions 1 … T, so later slices that start there
get a better context latent (as the official code does).

Persistence (so that a resumed run keeps its data). With a ``directory``, every step is
also written to disk as it is collected: each ``chunk_steps`` steps of all envs become one
compressed ``chunk-<first>-<end>.npz`` (global step indices, end exclusive) of the fields that
never change after ``add`` (observations, action, reward, flags). The latents (z, h), which the
write-back keeps changing, are written whole by ``save_latents`` at each checkpoint. Every file is
written to a temporary name, flushed, fsync'ed and renamed, so a crash never leaves a partial file
under a real name; ``load`` rebuilds the ring as it was at the checkpoint from the chunks (skipping
what is missing or unreadable, with a warning) and ``prune`` removes files the ring no longer needs.

Depends on numpy and torch only.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

LATENT_FIELDS = ("stoch", "deter")  # rewritten after each update; the rest never changes after add
CHUNK_BYTES = 32 << 20  # default chunk size: about 32 MB of step data per file


class Replay:
    r"""Uniform sequence replay.

    Args:
        capacity: total transitions over all envs (5e5 in the official configs).
        num_envs: parallel environments; each owns a FIFO column of capacity // num_envs steps.
        spec: field name → (shape, torch dtype) of one step, e.g.
            {"image": ((64, 64, 3), torch.uint8), "action": ((6,), torch.float32), ...}.
        device: where the storage lives (the training device on CUDA, the CPU otherwise).
        seed: seed of the sampling generator.
        directory: where to write the steps as they are collected (None: memory only).
        chunk_steps: steps per env in one chunk file (default: about ``CHUNK_BYTES`` per file).
    """

    def __init__(self, capacity: int, num_envs: int, spec: dict, device="cpu", seed: int = 0,
                 directory=None, chunk_steps: int | None = None):
        self.length = capacity // num_envs  # L, steps per env column
        if self.length < 2:
            raise ValueError(f"replay capacity {capacity} is too small for {num_envs} envs")
        self.num_envs, self.device = num_envs, torch.device(device)
        # Uninitialised storage (torch.empty touches no page; torch.zeros writes every one): memory
        # grows as the ring fills. Only filled slots are ever read (``sample``, ``flush``,
        # ``save_latents`` stay within ``size``; ``load`` zeroes the latents it cannot restore).
        self.data = {name: torch.empty((self.length, num_envs, *shape), dtype=dtype, device=self.device)
                     for name, (shape, dtype) in spec.items()}
        self.pos = 0  # next write index; always added % length
        self.size = 0  # filled steps per column
        self.added = 0  # steps added per column since the run began: global index of the next step
        self.rng = np.random.default_rng(seed)
        self.directory = Path(directory) if directory is not None else None
        self.saved = 0  # global index up to which the steps are in chunk files
        if chunk_steps is None:
            fixed = {name: value for name, value in spec.items() if name not in LATENT_FIELDS}
            chunk_steps = CHUNK_BYTES // max(1, num_envs * self.bytes_per_step(fixed))
        self.chunk_steps = max(1, min(int(chunk_steps), self.length))

    @staticmethod
    def bytes_per_step(spec: dict) -> int:
        """Bytes one transition takes (e.g. ~22 KB at the default size: image, h, z)."""
        return sum(int(np.prod(shape)) * torch.empty((), dtype=dtype).element_size()
                   for shape, dtype in spec.values())

    def __len__(self) -> int:
        return self.size * self.num_envs

    def add(self, step: dict):
        """Store one step of every env: each value has a leading num_envs dimension."""
        for name, store in self.data.items():
            store[self.pos] = torch.as_tensor(step[name]).to(self.device, store.dtype)
        self.pos = (self.pos + 1) % self.length
        self.size = min(self.size + 1, self.length)
        self.added += 1
        if self.directory is not None and self.added - self.saved >= self.chunk_steps:
            self.flush()

    def can_sample(self, length: int) -> bool:
        return self.size >= length + 1

    def sample(self, batch: int, length: int) -> dict:
        r"""B slices of T + 1 steps: every field (B, T+1, ...), plus the indices for write-back.

        Returns:
            dict of fields (B, T+1, ...), "time_index" (B, T+1) and "env_index" (B,) (int64).
        """
        assert self.can_sample(length), f"need {length + 1} steps per env, have {self.size}"
        env = self.rng.integers(0, self.num_envs, batch)
        start = self.rng.integers(0, self.size - length, batch)  # slices that fit in the ring
        oldest = (self.pos - self.size) % self.length
        time = (oldest + start[:, None] + np.arange(length + 1)) % self.length  # (B, T+1)
        time = torch.as_tensor(time, device=self.device)
        env = torch.as_tensor(env, device=self.device)
        out = {name: store[time, env[:, None]] for name, store in self.data.items()}
        out["time_index"], out["env_index"] = time, env
        return out

    def write_latents(self, sample: dict, stoch: torch.Tensor, deter: torch.Tensor):
        r"""Overwrite the stored (z, h) of positions 1 … T of ``sample`` with fresh posteriors.

        Args:
            sample: the dict returned by ``sample``.
            stoch: (B, T, S, K); deter: (B, T, D) — detached posteriors of the update.
        """
        time, env = sample["time_index"][:, 1:], sample["env_index"][:, None]
        self.data["stoch"][time, env] = stoch.detach().to(self.device, self.data["stoch"].dtype)
        self.data["deter"][time, env] = deter.detach().to(self.device, self.data["deter"].dtype)

    def state_dict(self) -> dict:
        """Ring position, fill, steps added and the sampling generator (the data is on disk)."""
        return {"pos": self.pos, "size": self.size, "added": self.added, "rng": self.rng.bit_generator.state}

    # ---------------------------------------------------------------------------- persistence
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


def atomic_write(path: Path, write) -> None:
    """Call ``write(handle)`` on a temporary file, then flush, fsync and rename it to ``path``.

    A crash leaves either the old file or the new one, never a torn file. Also used by
    checkpoint.py (this module imports nothing of the project, so the helper lives here).
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
    except BaseException:
        tmp.unlink(missing_ok=True)  # a failed write leaves the old file and no temporary one
        raise
    os.replace(tmp, path)


def available_memory(device) -> int | None:
    """Bytes that can still be allocated on ``device``: free GPU memory on CUDA; on the CPU,
    MemAvailable of /proc/meminfo (else free pages from os.sysconf); None when unknown."""
    device = torch.device(device)
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None
