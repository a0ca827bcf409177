"""Shared pytest setup: import the modules from the repository root; keep torch to 2 threads.

Run from the repository root with ``python -m pytest tests``.
"""

import os
import sys

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

# Two intra-op threads: the unit tests are small, and more threads only add contention.
torch.set_num_threads(min(2, torch.get_num_threads()))
