"""What the optional suites' test files share: the markers of their env tests, one-hot actions,
hiding a package, the "importing envs imports no suite package" check and the requirements file."""

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def markers(missing: str | None):
    """(needs_extra, env_test) for a suite whose ``missing_extra()`` gave ``missing``: needs_extra
    skips with that reason without the extra; env_test also puts the test in the slow set."""
    needs_extra = pytest.mark.skipif(missing is not None, reason=f"optional extra not installed ({missing})")
    return needs_extra, lambda test: pytest.mark.slow(needs_extra(test))


def onehot(index: int, dim: int) -> np.ndarray:
    """The (dim,) float32 one-hot action of choice ``index``."""
    action = np.zeros(dim, np.float32)
    action[index] = 1.0
    return action


def hide_package(monkeypatch, module: str) -> None:
    """``module`` invisible to importlib.util.find_spec, whether or not it is installed."""
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *args: None if name == module else find_spec(name, *args))


def envs_imports(module: str) -> bool:
    """Whether ``import envs`` in a fresh interpreter imports ``module``."""
    code = f"import sys; sys.path.insert(0, {str(ROOT)!r}); import envs; print({module!r} in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout.split() == ["True"]


def requirement_pins(name: str, header_lines: int = 2) -> list:
    """The pins of requirements file ``name`` after checking its form: a comment first that gives
    its install command, then ``-r requirements.txt`` and exact (==) pins."""
    lines = (ROOT / name).read_text().splitlines()
    assert lines[0].startswith("#") and f"pip install -r {name}" in "\n".join(lines[:header_lines])
    pins = [line for line in lines if line and not line.startswith("#")]
    assert pins[0] == "-r requirements.txt" and all("==" in pin for pin in pins[1:])
    return pins
