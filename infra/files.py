r"""Files that survive a crash: atomic writes, fsync, truncation.

Depends on the standard library only.
"""

from __future__ import annotations

import os
from pathlib import Path


def atomic_write(path: Path, write) -> None:
    """Call ``write(handle)`` on a temporary file, then flush, fsync and rename it to ``path``.

    A crash leaves either the old file or the new one, never a torn file (checkpoints, replay
    chunks, config.json).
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


def truncate(path: Path, length: int) -> None:
    """Cut ``path`` to its first ``length`` bytes, atomically (copy to a temporary file, rename)."""
    path = Path(path)
    with open(path, "rb") as source:
        head = source.read(length)
    atomic_write(path, lambda handle: handle.write(head))


def fsync_file(path: Path) -> int:
    """Make an appended-to file durable; returns its length in bytes (0 when it does not exist)."""
    try:
        with open(path, "rb+") as handle:
            os.fsync(handle.fileno())
            return os.fstat(handle.fileno()).st_size
    except FileNotFoundError:
        return 0
