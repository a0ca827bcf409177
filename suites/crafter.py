r"""Crafter (Hafner, 2021): an open-world survival game with 22 achievements, discrete actions
(an optional extra).

``crafter_reward`` (the official code's task). Install: ``pip install -r requirements-crafter.txt``
(docs/benchmarks.md).
"""

from __future__ import annotations

import importlib.util

TASK_NAMES = ["crafter_reward"]
INSTALL = "pip install -r requirements-crafter.txt"


def missing_extra() -> str | None:
    """One line saying what to install when the extra is missing, else None (imports nothing)."""
    if importlib.util.find_spec("crafter") is None:
        return f"Crafter needs crafter, not installed: {INSTALL} (docs/benchmarks.md)"
    return None
