r"""N environments stepped together, each in its own process (``envs.VectorEnv`` binds ``envs.make_env``).

Built on gymnasium's vector envs with autoreset mode NEXT_STEP, which is Dreamer's reset
semantics: after env i returned is_last, the next ``step`` resets it and returns its reset
observation (is_first True, reward 0), ignoring that step's action for env i.
"""

from __future__ import annotations

import functools
import sys
from multiprocessing import resource_tracker

import numpy as np

from suites import rendering


def _make_gym_env(make_env, seed: int):
    """Build ``make_env(seed)`` wrapped as a gymnasium.Env.

    Module-level (not a lambda) so that it pickles into spawned worker processes.
    """
    import gymnasium

    class DictObsEnv(gymnasium.Env):
        """gymnasium view of an env of the observation-dict interface (``envs``); the observation
        is the whole obs dict.

        ``step`` returns terminated = is_terminal and truncated = is_last and not
        is_terminal, so gymnasium's NEXT_STEP autoreset resets the env on the call after an
        is_last observation (ignoring that call's action) and returns the reset observation.
        """

        metadata = {"render_modes": []}

        def __init__(self):
            """Build the wrapped env and its gymnasium spaces."""
            self.env = make_env(seed)
            spaces = gymnasium.spaces
            obs_spaces = {}
            for key, (shape, dtype) in self.env.obs_space.items():
                if dtype == np.uint8:
                    obs_spaces[key] = spaces.Box(0, 255, shape, np.uint8)
                else:
                    obs_spaces[key] = spaces.Box(-np.inf, np.inf, shape, dtype)
            obs_spaces["reward"] = spaces.Box(-np.inf, np.inf, (), np.float32)
            for key in self.env.flags:  # is_first, is_last, is_terminal (+ success)
                obs_spaces[key] = spaces.Box(0, 1, (), np.bool_)
            for key in self.env.log_keys:  # episode statistics (log_*), float32 scalars
                obs_spaces[key] = spaces.Box(-np.inf, np.inf, (), np.float32)
            self.observation_space = spaces.Dict(obs_spaces)
            self.action_space = spaces.Box(-1.0, 1.0, (self.env.action_dim,), np.float32)  # one-hot if discrete
            self.discrete = bool(self.env.discrete)

        def reset(self, *, seed=None, options=None):
            """Reset the wrapped env (it was seeded at construction; ``seed`` is ignored)."""
            return self.env.reset(), {}

        def step(self, action):
            """Step the wrapped env; gymnasium's flags are derived from the obs dict."""
            obs = self.env.step(action)
            terminated = bool(obs["is_terminal"])
            truncated = bool(obs["is_last"]) and not terminated
            return obs, float(obs["reward"]), terminated, truncated, {}

        def view(self, size: int):
            """A ``size`` × ``size`` render of the wrapped env's current state (for videos)."""
            return self.env.render(size)

        def close(self):
            """Close the wrapped env."""
            self.env.close()

    return DictObsEnv()


class _ParentPipe:
    """A worker's end of its pipe to the main process: once the main process is gone (killed, so
    the pipe is closed), a receive or send ends the worker quietly (SystemExit, which gymnasium's
    worker does not report) instead of with its EOFError/BrokenPipeError tracebacks."""

    def __init__(self, pipe):
        self._pipe = pipe

    def recv(self):
        try:
            return self._pipe.recv()
        except (EOFError, OSError):
            raise SystemExit(0) from None

    def send(self, obj):
        try:
            return self._pipe.send(obj)
        except OSError:  # BrokenPipeError, ConnectionResetError
            raise SystemExit(0) from None

    def __getattr__(self, name):
        return getattr(self._pipe, name)


def _worker(index, env_fn, pipe, parent_pipe, *args):
    """gymnasium's env worker (``AsyncVectorEnv(worker=...)``), quiet when the main process dies."""
    from gymnasium.vector.async_vector_env import _async_worker
    _async_worker(index, env_fn, _ParentPipe(pipe), parent_pipe, *args)


def _start_quiet_resource_tracker() -> None:
    """Start multiprocessing's resource tracker (it unlinks the workers' semaphores should the main
    process die) with its leak warning off: it starts with the interpreter's -W options, and after
    a kill -9 of the main process the leak it would report is the one it then cleans up."""
    option = "ignore::UserWarning:multiprocessing.resource_tracker"
    sys.warnoptions.append(option)
    try:
        resource_tracker.ensure_running()
    finally:
        sys.warnoptions.remove(option)


class VectorEnv:
    """N environments stepped together; env i is ``make_env(seed + i)``.

    Uses gymnasium's ``AsyncVectorEnv`` (one process per env, "spawn" start method so no
    OpenGL or torch state is inherited) for num_envs > 1 and ``SyncVectorEnv`` in-process for
    num_envs = 1, both with autoreset mode NEXT_STEP (see the module docstring). A worker whose
    main process died (kill -9) exits quietly.

    ``reset()`` and ``step(actions)`` return a dict of arrays with leading dimension N.
    """

    def __init__(self, make_env, seed: int, num_envs: int = 1, context: str = "spawn"):
        """Start the envs.

        Args:
            make_env: callable(seed) → env of the observation-dict interface; it must pickle
                (a module-level function or a ``functools.partial`` of one) to reach the workers.
            seed: seed of env 0; env i gets seed + i.
            num_envs: number of envs N >= 1.
            context: multiprocessing start method for the workers ("spawn", "forkserver"
                or "fork"); spawn re-imports the main module, which must not have side
                effects at import.
        """
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        # Chosen here, before any worker starts: the workers inherit MUJOCO_GL.
        rendering.select_backend()
        import gymnasium
        from gymnasium.vector import AutoresetMode

        self.num_envs = int(num_envs)
        self._pending = None  # the actions of a step under way (step_async without its step_wait)
        env_fns = [functools.partial(_make_gym_env, make_env, seed + index) for index in range(self.num_envs)]
        if self.num_envs == 1:
            self._vec = gymnasium.vector.SyncVectorEnv(
                env_fns, autoreset_mode=AutoresetMode.NEXT_STEP)
        else:
            _start_quiet_resource_tracker()
            self._vec = gymnasium.vector.AsyncVectorEnv(
                env_fns, context=context, autoreset_mode=AutoresetMode.NEXT_STEP, worker=_worker)
        single = self._vec.single_observation_space
        self.obs_space = {key: (space.shape, space.dtype) for key, space in single.spaces.items()
                          if key in ("image", "state")}
        self.action_dim = int(self._vec.single_action_space.shape[0])
        self.discrete = bool(self._vec.get_attr("discrete")[0])  # actions one-hot over action_dim choices
        self.log_keys = tuple(key for key in single.spaces if key.startswith("log_"))

    @staticmethod
    def _stack(obs: dict) -> dict:
        """Return the vector env's observation as a plain dict of (N, ...) arrays."""
        return {key: np.asarray(value) for key, value in obs.items()}

    def reset(self) -> dict:
        """Reset all envs; returns a dict of arrays with leading dimension N."""
        obs, _ = self._vec.reset()
        return self._stack(obs)

    def step(self, actions) -> dict:
        """Step all envs with ``actions`` (N, A) (in [−1, 1], or one-hot where ``discrete``);
        returns stacked observations."""
        self.step_async(actions)
        return self.step_wait()

    def step_async(self, actions) -> None:
        """Send ``actions`` (as for ``step``) and return at once: the workers step while the caller
        computes (``tools/bench.py --overlap`` times updates run meanwhile); ``step_wait`` returns
        the observations.
        With one env (in-process) the step happens in ``step_wait``."""
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != (self.num_envs, self.action_dim):
            raise ValueError(f"actions must have shape ({self.num_envs}, {self.action_dim}), "
                             f"got {actions.shape}")
        if self._pending is not None:
            raise RuntimeError("a step is already under way: call step_wait() before the next step_async()")
        self._pending = actions
        if self.num_envs > 1:
            self._vec.step_async(actions)

    def step_wait(self) -> dict:
        """The observations of the step ``step_async`` started (stacked, as ``step`` returns them)."""
        if self._pending is None:
            raise RuntimeError("no step is under way: call step_async(actions) first")
        actions, self._pending = self._pending, None
        obs, *_ = self._vec.step(actions) if self.num_envs == 1 else self._vec.step_wait()
        return self._stack(obs)

    def render(self, size: int = 256) -> np.ndarray:
        """Every env's current state drawn at ``size`` × ``size``: (N, size, size, 3) uint8."""
        return np.stack(self._vec.call("view", size))

    def close(self) -> None:
        """Close all envs and their worker processes (a step under way is finished first)."""
        if self._pending is not None:
            self._pending = None
            if self.num_envs > 1:
                try:
                    self._vec.step_wait()
                except Exception:  # noqa: BLE001 - closing after an error: the step's result is not needed
                    pass
        self._vec.close()
