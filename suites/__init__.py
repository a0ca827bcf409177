r"""The benchmark suites behind ``envs.make_env``, and what every suite shares.

``suites/dmc.py`` holds DeepMind Control (paper §4), ``suites/dmc_subtle.py`` the edits that
make DMC-Subtle from DMC, ``suites/metaworld.py`` Meta-World MT1, ``suites/synthetic.py`` the
synthetic test task (the other suites name themselves). Beside them, the env plumbing the
suites share: ``suites/rendering.py`` (MuJoCo's OpenGL backend) and ``suites/vector_env.py``
(several envs stepped in worker processes). They import nothing of the project above them
(``envs``, ``infra/``, ``train``). Shared here: the bool keys of the observation format
(documented in ``envs``), the checks of the arguments every env takes, the import of a MuJoCo
suite after the GL backend is chosen, and a numpy fix for dm_control.
"""

from __future__ import annotations

import importlib

import numpy as np

from suites import rendering

FLAGS = ("is_first", "is_last", "is_terminal")  # the bool keys of every observation


def check_action(action, action_dim: int) -> np.ndarray:
    """Convert an action to a float64 array of shape (action_dim,), with a one-line error."""
    array = np.asarray(action, dtype=np.float64)
    if array.shape != (action_dim,):
        raise ValueError(f"action must have shape ({action_dim},), got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError("action contains NaN or inf")
    return array


def check_onehot(action, num_actions: int) -> int:
    """The index of a one-hot action of shape (num_actions,) (a discrete env's action), with a
    one-line error for anything else (the official OneHotAction wrapper's check)."""
    array = check_action(action, num_actions)
    index = int(np.argmax(array))
    reference = np.zeros(num_actions)
    reference[index] = 1.0
    if not np.allclose(array, reference):
        raise ValueError(f"a discrete action must be one-hot of shape ({num_actions},), got {np.round(array, 3).tolist()}")
    return index


def check_size(size) -> tuple[int, int]:
    """Validate ``size`` = (height, width) and return it as a tuple of ints."""
    try:
        height, width = (int(s) for s in size)
        valid = height > 0 and width > 0 and (height, width) == tuple(size)
    except (TypeError, ValueError):
        valid = False
    if not valid:
        raise ValueError(f"size must be (height, width) of positive ints, got {size!r}")
    return height, width


def check_obs_args(obs: str, action_repeat: int) -> None:
    """Validate the ``obs`` and ``action_repeat`` arguments shared by all envs."""
    if obs not in ("pixels", "state"):
        raise ValueError(f"obs must be 'pixels' or 'state', got {obs!r}")
    if int(action_repeat) != action_repeat or action_repeat < 1:
        raise ValueError(f"action_repeat must be a positive int, got {action_repeat!r}")


def import_suite(module: str, pip_name: str):
    """Import a MuJoCo suite's ``module`` after choosing the GL backend, with one-line errors
    for a missing package and for a GL backend that fails to load (MuJoCo and PyOpenGL load
    the ``MUJOCO_GL`` backend at import, e.g. ``MUJOCO_GL=osmesa`` without libOSMesa)."""
    rendering.select_backend()
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        package = module.split(".")[0]
        if (exc.name or "").split(".")[0] == package:
            raise ImportError(f"{package} is not installed: pip install {pip_name}") from exc
        raise
    except Exception as exc:  # e.g. AttributeError from PyOpenGL without a GL library
        raise rendering.render_error(exc) from exc


def patch_dm_control_numpy() -> None:
    """Make dm_control 1.0.28's quadruped work with numpy >= 2.4, where ``np.in1d`` is gone:
    ``quadruped.Physics._get_sensor_names`` gets the same code with ``np.isin`` (identical for
    1-d inputs). A no-op on numpy versions with in1d."""
    from dm_control.suite import quadruped

    if hasattr(np, "in1d") or getattr(quadruped.Physics._get_sensor_names, "_patched", False):
        return

    def _get_sensor_names(self, *sensor_types):
        """Names of the sensors of the given MuJoCo sensor types (cached per physics)."""
        if sensor_types not in self._sensor_types_to_names:
            [sensor_ids] = np.where(np.isin(self.model.sensor_type, sensor_types))
            self._sensor_types_to_names[sensor_types] = [
                self.model.id2name(s_id, "sensor") for s_id in sensor_ids]
        return self._sensor_types_to_names[sensor_types]

    _get_sensor_names._patched = True
    quadruped.Physics._get_sensor_names = _get_sensor_names
