r"""The run folder's lock: one train.py per run folder, taken before anything in it is read, and
what taking it created removed again when the run gives up before writing there (docs/runs.md).

The lock is the operating system's, through ``filelock.lock_descriptor`` on our own open file:
``flock`` on Linux and macOS, ``LockFileEx`` on Windows (no ``fcntl`` there). Either is released
when the file is closed, and by the OS when the process ends, a crash or kill -9 included."""

from __future__ import annotations

import os
from pathlib import Path

from filelock import lock_descriptor

from infra.cli import ConfigError

# POSIX removes an open file (so the lock file goes while it is still locked, and a run that opened
# it meanwhile sees it gone); Windows refuses to remove a file some process holds open, so there the
# file is closed (unlocked) first, and the removal fails, leaving it, while another run has it open.
REMOVES_OPEN_FILES = os.name != "nt"


class LogdirLock:
    """An exclusive lock on ``logdir``/.lock for the life of the run, taken before anything in the
    folder is read: a second train.py on the same folder stops with one line (a ConfigError)
    instead of resuming from a checkpoint the first one is about to replace, or writing over its
    files. Taking it creates the folder and the (empty) lock file if they are missing;
    ``release`` removes what it created unless ``keep`` was called (the run wrote there)."""

    def __init__(self, logdir: Path):
        self.path, self.created, self.kept = logdir / ".lock", [], False
        for _ in range(10):  # again if a run that gave up removed the lock file meanwhile
            missing, probe = [], logdir.absolute()
            while not probe.exists() and probe != probe.parent:
                missing.append(probe)
                probe = probe.parent
            logdir.mkdir(parents=True, exist_ok=True)
            self.created += [folder for folder in reversed(missing) if folder not in self.created]  # outer first
            fresh = not self.path.exists()
            try:
                self.handle = open(self.path, "a")  # "a": an existing lock file stays as it is
            except FileNotFoundError:
                continue
            except OSError as exc:  # a folder named .lock, say
                self.release()
                raise ConfigError(f"cannot open the lock file {self.path} ({exc.strerror}): move it away, or use "
                                  "another --logdir") from None
            if fresh and self.path not in self.created:
                self.created.append(self.path)
            try:
                locked = lock_descriptor(self.handle.fileno(), blocking=False)
            except OSError as exc:  # no file locks on this file system: nothing is removed
                self.handle.close()
                raise ConfigError(f"cannot lock {self.path} ({exc.strerror or exc}): put the run folder on a "
                                  "file system with file locks (--logdir)") from None
            if not locked:  # the lock file is the other run's now: nothing is removed
                self.handle.close()
                raise ConfigError(f"another train.py is running in {logdir}: wait for it, or use another "
                                  "--logdir")
            try:
                if os.stat(self.path).st_ino == os.fstat(self.handle.fileno()).st_ino:
                    return  # locked, and the file still has this name
            except FileNotFoundError:
                pass
            self.handle.close()
        raise ConfigError(f"could not lock {self.path}: its lock file keeps disappearing")

    def keep(self) -> None:
        """The run writes into the folder from now on: ``release`` removes nothing."""
        self.kept = True

    def release(self) -> None:
        """Unlock; remove what taking the lock created (the lock file, then new folders, innermost
        first) unless ``keep`` was called."""
        handle = getattr(self, "handle", None)
        if handle is not None and not REMOVES_OPEN_FILES:
            handle.close()
        if not self.kept:
            for path in reversed(self.created):
                try:
                    path.rmdir() if path.is_dir() else path.unlink()
                except OSError:  # a folder something else has written into meanwhile stays
                    pass
        if handle is not None:
            handle.close()
