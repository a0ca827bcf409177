r"""Memory Maze (Pasukonis et al., 2022): 3-D mazes that test long-term memory, discrete actions
(an optional extra).

The four mazes as ``memorymaze_9x9``, ``memorymaze_11x11``, ``memorymaze_13x13``,
``memorymaze_15x15`` (the official code's tasks). Install:
``pip install -r requirements-memory-maze.txt`` (docs/benchmarks.md).
"""

from __future__ import annotations

import importlib.util

MAZES = ("9x9", "11x11", "13x13", "15x15")
TASK_NAMES = [f"memorymaze_{maze}" for maze in MAZES]
INSTALL = "pip install -r requirements-memory-maze.txt"


def missing_extra() -> str | None:
    """One line saying what to install when the extra is missing, else None (imports nothing)."""
    if importlib.util.find_spec("memory_maze") is None:
        return f"Memory Maze needs memory-maze, not installed: {INSTALL} (docs/benchmarks.md)"
    return None
