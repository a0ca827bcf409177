"""Shared pytest setup: import the modules from the repository root; keep torch to 2 threads.

Run from the repository root with ``python -m pytest tests``.
"""

import os
import sys

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

# The default run spreads the tests over one pytest-xdist worker per core (pytest.ini's ``-n auto``):
# each worker, and each train.py it starts, gets the cores divided among the workers (at most two:
# the unit tests are small and more threads only add contention). Two workers that each let torch
# use both cores of a 2-core machine would make OpenMP's threads busy-wait on each other.
WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
THREADS = max(1, min(2, (os.cpu_count() or 1) // WORKERS))
os.environ["OMP_NUM_THREADS"] = str(THREADS)  # inherited by the subprocesses the tests start
torch.set_num_threads(THREADS)


def pytest_collection_modifyitems(config, items):
    """The end-to-end learning tests (minutes each) first. pytest.ini's ``--dist loadgroup`` hands
    each worker one test at a time in this order (``--dist load`` would send the first worker a
    chunk holding both), so they run side by side from the start, not one after the other."""
    items.sort(key=lambda item: item.get_closest_marker("learning") is None)
