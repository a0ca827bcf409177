r"""Memory Maze (Pasukonis et al., 2022): 3-D mazes that test long-term memory, discrete actions
(an optional extra).

The four mazes as ``memorymaze_9x9``, ``memorymaze_11x11``, ``memorymaze_13x13``,
``memorymaze_15x15`` (the official code's tasks). Install:
``pip install -r requirements-memory-maze.txt`` (docs/benchmarks.md).

The env is the package's own standard task, ``MemoryMaze-<maze>-v0``: ``memory_maze.tasks.
memory_maze_<maze>(image_only_obs=True, seed=seed)`` — a 64×64 egocentric image whose border has
the colour of the current target, 6 discrete actions (noop, forward, left, right, forward + left,
forward + right) at the package's 4 Hz control, reward 1 for each target reached. Nothing in the
task terminates an episode (``is_terminal`` is always False); it ends at a time limit only.

Action repeat and episode lengths, as in the official run (its memorymaze config: action_repeat 2,
time_limit 4000; its run script changes only the task):

* **No action is repeated.** The official Memory Maze env takes no action repeat: one agent step is
  one step of the package (¼ s of the game; the package's 4 Hz control already stands for about 5
  native control steps). The action repeat of 2 enters only the frame count (the training loop
  counts 2 frames per agent step, so the 100.1M frames of the official budget are about 50M
  package steps) and the time limit. ``action_repeat`` here means the same: frames counted per agent step.
* **Episode lengths.** The package ends episodes at 250, 500, 750 and 1000 s of game time, i.e.
  1000, 2000, 3000 and 4000 steps for 9x9, 11x11, 13x13 and 15x15 (the paper's episode lengths).
  The official code adds a time limit of time_limit // action_repeat = 4000 // 2 = 2000 agent steps
  for every maze. The episodes of the official run therefore last 1000 steps (9x9), 2000 (11x11)
  and 2000 (13x13 and 15x15: cut at two thirds and at half of the paper's episodes). This module
  does the same by default: ``is_last`` at the package's end or after ``time_limit //
  action_repeat`` agent steps, whichever comes first (``episode_steps`` computes it);
  ``is_terminal`` False at both. Pass ``time_limit=8000`` for the paper's full episodes at
  repeat 2.

Package fixes, local to this module: ``memory_maze/__init__.py`` imports the unmaintained ``gym``
to register gym ids (and fails without it), and ``memory_maze.gym_wrappers`` subclasses
``gym.Env``; neither is used here. For the length of the import the package is handed a stand-in
``gym`` (``Env`` and ``Space`` classes, a ``spaces`` module and a ``register`` that does
nothing), unless a real gym is imported already, so gym is neither needed nor loaded. MuJoCo's
GL backend is chosen (``suites.rendering.select_backend``) before the package imports dm_control
(the package itself would set ``MUJOCO_GL=egl``). Below 64 px the package's target-colour border
covers the whole image, so sizes under 64 are refused.
"""

from __future__ import annotations

import contextlib
import importlib.util
import sys
import types

import numpy as np

from suites import FLAGS, check_obs_args, check_onehot, check_size, import_suite

MAZES = ("9x9", "11x11", "13x13", "15x15")
TASK_NAMES = [f"memorymaze_{maze}" for maze in MAZES]
INSTALL = "pip install -r requirements-memory-maze.txt"
# The package's own episode lengths in steps (memory_maze.tasks: 250, 500, 750, 1000 s at 4 Hz).
PACKAGE_STEPS = {"9x9": 1000, "11x11": 2000, "13x13": 3000, "15x15": 4000}
TIME_LIMIT = 4000  # frames: the official code's memorymaze config (2000 agent steps at repeat 2)
ACTION_REPEAT = 2  # frames counted per agent step in the official config (no action is repeated)
NUM_ACTIONS = 6


def missing_extra() -> str | None:
    """One line saying what to install when the extra is missing, else None (imports nothing)."""
    if importlib.util.find_spec("memory_maze") is None:
        return f"Memory Maze needs memory-maze, not installed: {INSTALL} (docs/benchmarks.md)"
    return None


def maze_of(task: str) -> str:
    """``memorymaze_9x9`` → ``9x9``, with a one-line error for other names."""
    if task not in TASK_NAMES:
        raise ValueError(f"unknown Memory Maze task {task!r}; the tasks are {', '.join(TASK_NAMES)}")
    return task[len("memorymaze_"):]


def episode_steps(task: str, action_repeat: int = ACTION_REPEAT, time_limit: int = TIME_LIMIT) -> int:
    """Agent steps per episode: the package's length or time_limit // action_repeat, the shorter
    (defaults, the official run: 1000, 2000, 2000, 2000 for 9x9, 11x11, 13x13, 15x15)."""
    return min(PACKAGE_STEPS[maze_of(task)], int(time_limit) // int(action_repeat))


@contextlib.contextmanager
def _gym_stand_in():
    """During the package's import: ``gym``, ``gym.spaces``, ``gym.envs`` and
    ``gym.envs.registration`` are stand-ins (unless a real gym is imported already); removed
    again afterwards, so a later ``import gym`` finds the real package or none."""
    if sys.modules.get("gym") is not None:
        yield
        return
    names = ("gym", "gym.spaces", "gym.envs", "gym.envs.registration")
    before = {name: sys.modules[name] for name in names if name in sys.modules}
    gym = types.ModuleType("gym", "a stand-in for the package's import (suites/memory_maze.py)")
    gym.Env = type("Env", (), {})  # the base class of memory_maze.gym_wrappers.GymWrapper (unused)
    gym.Space = type("Space", (), {})  # an annotation there, evaluated at import
    gym.spaces = types.ModuleType("gym.spaces")
    gym.envs = types.ModuleType("gym.envs")
    gym.envs.registration = types.ModuleType("gym.envs.registration")
    gym.envs.registration.register = lambda *args, **kwargs: None  # the package's gym ids: unused
    sys.modules.update({"gym": gym, "gym.spaces": gym.spaces, "gym.envs": gym.envs,
                        "gym.envs.registration": gym.envs.registration})
    try:
        yield
    finally:
        for name in names:
            if name in before:
                sys.modules[name] = before[name]
            else:
                sys.modules.pop(name, None)


def import_tasks():
    """``memory_maze.tasks``, imported after the GL backend is chosen, with the gym stand-in."""
    if "memory_maze.tasks" in sys.modules:
        return sys.modules["memory_maze.tasks"]
    with _gym_stand_in():
        return import_suite("memory_maze.tasks", "-r requirements-memory-maze.txt")


class MemoryMazeEnv:
    r"""A Memory Maze task in the observation-dict format of ``envs`` (see the module docstring).

    ``step`` takes a one-hot (6,) and plays it for ONE package step; the reward is the package's
    (1 when the target is reached). ``is_last`` at the package's episode end or after
    ``time_limit // action_repeat`` agent steps; ``is_terminal`` never.
    """

    discrete = True
    flags = FLAGS
    log_keys = ()
    action_dim = NUM_ACTIONS

    def __init__(self, task: str, seed: int = 0, obs: str = "pixels", size=(64, 64),
                 action_repeat: int = ACTION_REPEAT, time_limit: int = TIME_LIMIT):
        """Build the maze.

        Args:
            task: ``memorymaze_<maze>``, maze one of 9x9, 11x11, 13x13, 15x15.
            seed: the package's seed (mazes, targets, start positions of all episodes).
            obs: "pixels" only.
            size: (height, width) of the image, square and at least 64 (the package's camera
                resolution; 64 in the package's standard task and the official run).
            action_repeat: frames counted per agent step (the official run: 2); NOT a repeat of
                the action: it divides the time limit only.
            time_limit: frames per episode at most (the official run: 4000); the episode is cut
                after ``time_limit // action_repeat`` agent steps unless the package ends it first.
        """
        maze = maze_of(task)
        check_obs_args(obs, action_repeat)
        if obs != "pixels":
            raise ValueError("Memory Maze has image observations only: obs='state' is not supported")
        height, width = check_size(size)
        if height != width or height < 64:
            # Below 64 the package's target-colour border (2·sqrt(H // 64) px) covers the whole image.
            raise ValueError(f"Memory Maze renders square images of 64 px or more only, got size {size!r}")
        if int(time_limit) != time_limit or time_limit < action_repeat:
            raise ValueError(f"time_limit must be an int of at least action_repeat frames, got {time_limit!r}")
        self._max_steps = episode_steps(task, action_repeat, time_limit)
        tasks = import_tasks()
        self._env = getattr(tasks, f"memory_maze_{maze}")(image_only_obs=True, seed=int(seed),
                                                         camera_resolution=height)
        if self._env.action_spec().num_values != NUM_ACTIONS:
            raise RuntimeError(f"the installed memory-maze has other actions than memory-maze 1.0.3: {INSTALL}")
        self.obs_space = {"image": ((height, width, 3), np.dtype(np.uint8))}
        self._size = height
        self._steps = 0
        self._image = None
        self._done = True

    def _observation(self, time_step, reward: float, is_first: bool, is_last: bool) -> dict:
        """Assemble the observation dict from a dm_env TimeStep."""
        self._image = np.array(time_step.observation, dtype=np.uint8)  # a copy: buffers are reused
        is_terminal = bool(time_step.last() and time_step.discount == 0)  # never, in this task
        return dict(image=self._image, reward=np.float32(reward), is_first=is_first, is_last=is_last,
                    is_terminal=is_terminal)

    def reset(self) -> dict:
        """Start the next episode (a new maze); returns the first observation."""
        if self._env is None:
            raise RuntimeError("the env is closed")
        self._steps = 0
        self._done = False
        return self._observation(self._env.reset(), 0.0, True, False)

    def step(self, action) -> dict:
        """Play the one-hot ``action`` for one package step; returns the observation."""
        index = check_onehot(action, self.action_dim)  # a bad action: a one-line ValueError first
        if self._done:
            raise RuntimeError("episode is over (or not started): call reset() before step()")
        time_step = self._env.step(index)
        self._steps += 1
        self._done = bool(time_step.last()) or self._steps >= self._max_steps
        return self._observation(time_step, float(time_step.reward or 0.0), False, self._done)

    def render(self, size: int | None = None) -> np.ndarray:
        """The current observation at ``size`` × ``size`` (default: the observation's size),
        enlarged by nearest neighbour: what the agent sees, target-colour border included."""
        if self._image is None:
            raise RuntimeError("render() needs a reset() env")
        if size is None or int(size) == self._size:
            return self._image.copy()
        index = (np.arange(int(size)) * self._size) // int(size)
        return self._image[index][:, index]

    def close(self) -> None:
        """Release the physics and its GL context (safe to call twice)."""
        env, self._env = self._env, None
        self._done = True
        if env is not None:
            env.close()


def make(task: str, seed: int = 0, obs: str = "pixels", size=(64, 64), action_repeat: int = ACTION_REPEAT,
         time_limit: int = TIME_LIMIT) -> MemoryMazeEnv:
    """The Memory Maze env of ``task`` (see ``MemoryMazeEnv``); ``envs.make_env`` calls this."""
    return MemoryMazeEnv(task, seed=seed, obs=obs, size=size, action_repeat=action_repeat, time_limit=time_limit)
