r"""The benchmarks of the paper (§4) behind one observation-dict interface.

Suites: DeepMind Control from pixels or state (any dm_control suite task; the paper uses 20),
DMC-Subtle (five DMC tasks whose task-critical object is shrunk), Meta-World MT1 (50
manipulation tasks, metric the success rate; ``suites/metaworld.py``), the Distracting Control
Suite (the 20 DMC tasks as ``dcs_<task>`` with colour, camera and background distractions, an
optional extra; ``suites/distracting.py``) and ``synthetic_dot``, a tiny numpy-only pixel task
for fast tests (``suites/synthetic.py``). This file holds the task
names, ``make_env``, the observation format and DMC (DMC-Subtle's edits of the DMC models are in
``suites/dmc_subtle.py``); the argument checks that all suites share are in ``suites/__init__.py``.

Every environment returns, from ``reset()`` and ``step(action)``, ONE dict of numpy values::

    image        (H, W, 3) uint8      when obs="pixels"
    state        (n,) float32         when obs="state"
    reward       np.float32           summed over the action repeat, 0 at reset
    is_first     bool                 True only on the reset observation
    is_last      bool                 True at the end of the episode (time limit or termination)
    is_terminal  bool                 True only when the task itself terminated (not time limits)
    success      bool                 Meta-World only: success reached on any sub-step of this step

    log_*        np.float32           the env's ``log_keys``: episode statistics so far (e.g. Crafter's
                                      achievements), logged at the episode's end, never replayed

Actions are float arrays of shape (A,): in [-1, 1] for continuous control, one-hot over A
choices where the env's ``discrete`` is True (Atari, Crafter, Memory Maze, synthetic_dot_discrete).
Each env exposes ``obs_space`` (key -> (shape, dtype) for the image/state keys), ``action_dim``,
``discrete``, ``flags`` (its bool keys), ``log_keys`` and ``close()``.
``VectorEnv`` (``infra/vector_env.py``) steps several in separate processes.

Rendering: ``make_env`` chooses MuJoCo's OpenGL backend (``infra.rendering.select_backend``)
before MuJoCo is imported; dm_control and metaworld are imported only when a task needs them,
so ``import envs`` is fast, has no side effects, and works without them.
"""

from __future__ import annotations

import difflib

import numpy as np

from infra import rendering
from infra.vector_env import VectorEnv  # noqa: F401  (part of this interface)
from suites import (FLAGS, check_action, check_obs_args, check_size, import_suite,
                    patch_dm_control_numpy)
from suites import atari, crafter, distracting, memory_maze
from suites.dmc_subtle import SUBTLE_TASKS, load_subtle
from suites.metaworld import METAWORLD_NAMES, MetaWorldEnv
from suites.synthetic import SyntheticDot, SyntheticDotDiscrete

# ------------------------------------------------------------------------------ task names

DMC_TASKS = [  # the 20 DMC tasks of the paper's runs
    "acrobot_swingup", "ball_in_cup_catch", "cartpole_balance", "cartpole_balance_sparse",
    "cartpole_swingup", "cartpole_swingup_sparse", "cheetah_run", "finger_spin",
    "finger_turn_easy", "finger_turn_hard", "hopper_hop", "hopper_stand", "pendulum_swingup",
    "quadruped_run", "quadruped_walk", "reacher_easy", "reacher_hard", "walker_run",
    "walker_stand", "walker_walk",
]
# DMC-Subtle's five tasks and their edits: suites/dmc_subtle.py.
TASKS: dict[str, list[str]] = {
    "dmc": list(DMC_TASKS),
    "dmc_subtle": list(SUBTLE_TASKS),
    "metaworld": [f"mw_{name}" for name in METAWORLD_NAMES],
    # The Distracting Control Suite on the 20 DMC tasks (an optional extra; suites/distracting.py).
    "distracting": [f"{distracting.PREFIX}{name}" for name in DMC_TASKS],
    # Discrete actions, optional extras (the official code's other suites): suites/atari.py,
    # suites/crafter.py, suites/memory_maze.py.
    "atari": list(atari.TASK_NAMES),
    "crafter": list(crafter.TASK_NAMES),
    "memorymaze": list(memory_maze.TASK_NAMES),
    "synthetic": ["synthetic_dot", "synthetic_dot_discrete"],
}


def list_tasks() -> str:
    """Return a printable listing of the named tasks, one suite per block."""
    lines = []
    for suite_name, names in TASKS.items():
        lines.append(f"{suite_name} ({len(names)} tasks):")
        lines += ["  " + "  ".join(names[start:start + 4]) for start in range(0, len(names), 4)]
    lines.append("Any other dm_control suite task also works as <domain>_<task>, "
                 "e.g. cartpole_two_poles.")
    return "\n".join(lines)


def _dmc_suite_tasks() -> list[tuple[str, str]]:
    """Return dm_control's (domain, task) pairs, or [] when dm_control is not installed."""
    try:
        return list(import_suite("dm_control.suite", "dm-control").ALL_TASKS)
    except ImportError:
        return []


def _parse_dmc_name(name: str) -> tuple[str, str] | None:
    """Split ``domain_task`` with dm_control's own task list (``ball_in_cup_catch`` ->
    ``('ball_in_cup', 'catch')``, ``finger_turn_hard`` -> ``('finger', 'turn_hard')``);
    None when the name is not a dm_control suite task."""
    return next(((d, t) for d, t in _dmc_suite_tasks() if name == f"{d}_{t}"), None)


def check_task(name: str) -> str:
    """Return the suite of a task name ("dmc", "dmc_subtle", "metaworld", "distracting",
    "atari", "crafter", "memorymaze", "synthetic").

    Raises:
        ValueError: one line naming the closest known tasks and the listing command.
    """
    if not isinstance(name, str):
        raise ValueError(f"task name must be a string, got {type(name).__name__}")
    for suite_name, names in TASKS.items():
        if name in names:
            return suite_name
    if _parse_dmc_name(name) is not None:
        return "dmc"
    prefix = distracting.PREFIX
    if name.startswith(prefix) and _parse_dmc_name(name[len(prefix):]) is not None:
        return "distracting"
    known = [task for group in TASKS.values() for task in group]
    known += [f"{d}_{t}" for d, t in _dmc_suite_tasks() if f"{d}_{t}" not in known]
    close = difflib.get_close_matches(name, known, n=3, cutoff=0.5)
    hint = f"did you mean {', '.join(close)}? " if close else ""
    raise ValueError(f"unknown task {name!r}; {hint}run `python train.py --list-tasks` "
                     "for the full list")


# ------------------------------------------------------------------------------ DMC, DMC-Subtle
_CAMERAS = {"quadruped": 2, "fish": 3}  # the camera of these domains; camera 0 of the others


class DMCEnv:
    r"""A dm_control suite task (or a DMC-Subtle or Distracting Control Suite variant) in the
    observation-dict format.

    ``suite.load`` with ``task_kwargs={"random": seed}``; images rendered by the physics at
    (H, W) with camera 2 for quadruped, 3 for fish and 0 otherwise; the action repeat sums
    rewards and stops early at the episode end; the image is rendered after the last physics
    step; actions a ∈ [−1, 1] map linearly onto the action-spec bounds, low + (a + 1)/2 ·
    (high − low), and are not clipped (MuJoCo clamps controls); is_terminal = (discount == 0)
    at a last step, is_last at the episode end (1000 frames).
    """

    flags = FLAGS
    discrete = False
    log_keys = ()

    def __init__(self, task: str, seed: int = 0, obs: str = "pixels", size=(64, 64),
                 action_repeat: int = 2, fast_render: bool = False, episode_frames: int = 1000,
                 distraction: distracting.Distraction | None = None):
        """Load the task.

        Args:
            task: a dm_control name ``<domain>_<task>`` or a key of ``SUBTLE_TASKS``.
            seed: task random seed (initial states, targets).
            obs: "pixels" (``image``) or "state" (``state``: all observation arrays flattened
                and concatenated in the suite's key order, float32).
            size: (height, width) of the image.
            action_repeat: physics control steps per agent step.
            fast_render: switch off shadows, multisampling and reflections (changes images).
            episode_frames: frames per episode (1000 → 500 agent steps at repeat 2).
            distraction: ``dcs_<task>`` only: the Distracting Control Suite's settings
                (``suites/distracting.py``; default ``distracting.Distraction()``).
        """
        check_obs_args(obs, action_repeat)
        self._height, self._width = check_size(size)
        distracted = task.startswith(distracting.PREFIX)
        if distraction is not None and not distracted:
            raise ValueError(f"distraction settings apply to the Distracting Control Suite's "
                             f"{distracting.PREFIX}<task> tasks only, not {task!r}")
        suite = import_suite("dm_control.suite", "dm-control")
        patch_dm_control_numpy()
        if task in SUBTLE_TASKS:
            self._env, domain = load_subtle(suite, task, seed)
        else:
            parsed = _parse_dmc_name(task[len(distracting.PREFIX):] if distracted else task)
            if parsed is None:
                check_task(task)  # raises the one-line error with close matches
                raise ValueError(f"{task!r} is not a dm_control task")
            domain, task_name = parsed
            if distracted:  # the same task through the Distracting Control Suite's package
                self._env = distracting.load(domain, task_name, seed,
                                             distraction or distracting.Distraction(),
                                             camera=_CAMERAS.get(domain, 0))
            else:
                self._env = suite.load(domain, task_name, task_kwargs={"random": seed})
        if fast_render:
            rendering.apply_fast_render(self._env.physics.model)
        self.task = task
        self._camera = _CAMERAS.get(domain, 0)
        self._obs = obs
        self._repeat = int(action_repeat)
        self._max_steps = max(1, int(episode_frames) // self._repeat)
        spec = self._env.action_spec()
        self._low = np.asarray(spec.minimum, np.float64) * np.ones(spec.shape)
        self._high = np.asarray(spec.maximum, np.float64) * np.ones(spec.shape)
        self.action_dim = int(np.prod(spec.shape))
        if obs == "pixels":
            self.obs_space = {"image": ((self._height, self._width, 3), np.dtype(np.uint8))}
        else:
            state_dim = sum(int(np.prod(s.shape)) for s in self._env.observation_spec().values())
            self.obs_space = {"state": ((state_dim,), np.dtype(np.float32))}
        self._camera_view = None  # built at the first render
        self._closed = False
        self._steps = 0
        self._done = True

    @property
    def physics(self):
        """The dm_control Physics (for tests and inspection)."""
        return self._env.physics

    def _render(self) -> np.ndarray:
        """Render the current physics state as (H, W, 3) uint8.

        The same image as ``physics.render(H, W, camera_id)``, which builds and frees a camera
        and its scene (about 1 ms here) on every call: this env keeps one for its lifetime.
        """
        if self._camera_view is None:
            rendering.check_renderer()
            from dm_control.mujoco import Camera
            try:
                self._camera_view = Camera(self.physics, self._height, self._width, self._camera)
                image = self._camera_view.render()
            except Exception as exc:  # backend failures surface here, at the first render
                self._camera_view = None
                raise rendering.render_error(exc) from exc
            rendering.close_at_exit(self)  # free the context before any library ends EGL
            return np.ascontiguousarray(image)
        # A copy: the kept camera renders into one buffer (the image is a flipped view of it),
        # which the next render overwrites.
        return np.ascontiguousarray(self._camera_view.render())

    def render(self, size: int = 256) -> np.ndarray:
        """The current state seen by the agent's camera at ``size`` × ``size`` (for videos)."""
        try:
            return self.physics.render(size, size, camera_id=self._camera)
        except Exception as exc:
            raise rendering.render_error(exc) from exc

    def _observation(self, time_step, reward: float, is_first: bool) -> dict:
        """Assemble the observation dict from a dm_env TimeStep."""
        out = {}
        if self._obs == "pixels":
            out["image"] = self._render()
        else:
            out["state"] = np.concatenate([np.asarray(v, np.float32).reshape(-1)
                                           for v in time_step.observation.values()])
        is_terminal = bool(time_step.last() and time_step.discount == 0)
        is_last = bool(time_step.last() or self._steps >= self._max_steps)
        self._done = is_last
        out.update(reward=np.float32(reward), is_first=is_first, is_last=is_last,
                   is_terminal=is_terminal)
        return out

    def reset(self) -> dict:
        """Start a new episode; returns the first observation (reward 0, is_first True)."""
        self._steps = 0
        return self._observation(self._env.reset(), 0.0, True)

    def step(self, action) -> dict:
        """Apply an action in [−1, 1] for ``action_repeat`` control steps (stops at the end)."""
        if self._done:
            raise RuntimeError("episode is over (or not started): call reset() before step()")
        action = check_action(action, self.action_dim)
        scaled = self._low + (action + 1.0) * 0.5 * (self._high - self._low)  # no clipping
        reward = 0.0
        for _ in range(self._repeat):
            time_step = self._env.step(scaled)
            reward += float(time_step.reward or 0.0)
            if time_step.last():
                break
        self._steps += 1
        return self._observation(time_step, reward, False)

    def close(self) -> None:
        """Free the camera's scene, the physics and its GL context (safe to call twice).

        dm_control's ``Environment.close`` frees nothing, so the physics is freed here: a
        context left to dm_control's exit handler can outlive the EGL display it lives on.
        """
        if self._closed:
            return
        self._closed = True
        if self._camera_view is not None:
            self._camera_view._scene.free()  # as physics.render does after each call
            self._camera_view = None
        self._env.physics.free()


# ------------------------------------------------------------------------------ factory


def make_env(task: str, seed: int, obs: str = "pixels", size=(64, 64), action_repeat: int | None = None,
             fast_render: bool = False, distraction: distracting.Distraction | None = None):
    """Build one environment by name.

    Args:
        task: a name of ``TASKS`` (see ``list_tasks()``) or any dm_control suite task
            ``<domain>_<task>``.
        seed: environment seed (use run seed + env index).
        obs: "pixels" for ``image`` (H, W, 3) uint8, "state" for a float32 ``state`` vector.
        size: (height, width) of rendered images.
        action_repeat: frames per agent step; rewards are summed over them. None: the suite's
            protocol (4 for Atari, 1 for Crafter, 2 for the others).
        fast_render: MuJoCo tasks only: no shadows, multisampling or reflections (faster,
            but the images differ from the paper's).
        distraction: ``dcs_<task>`` only: what the Distracting Control Suite distracts
            (``suites.distracting.Distraction``; default: its defaults).

    Returns:
        An env with ``reset()``, ``step(action)``, ``obs_space``, ``action_dim``, ``discrete``,
        ``flags``, ``log_keys`` and ``close()``.

    Raises:
        ValueError: unknown task (one line with the closest names) or bad arguments.
        ImportError: a suite's package is not installed (one line naming the install).
    """
    suite_name = check_task(task)
    discrete_suites = {"atari": atari, "crafter": crafter, "memorymaze": memory_maze}
    if action_repeat is None:  # the suite's protocol
        action_repeat = discrete_suites[suite_name].ACTION_REPEAT if suite_name in discrete_suites else 2
    check_obs_args(obs, action_repeat)
    if distraction is not None and suite_name != "distracting":
        raise ValueError(f"distraction settings apply to the Distracting Control Suite's "
                         f"{distracting.PREFIX}<task> tasks only, not {task!r}")
    if suite_name == "synthetic":
        synthetic = SyntheticDotDiscrete if task == "synthetic_dot_discrete" else SyntheticDot
        return synthetic(seed=seed, obs=obs, size=size, action_repeat=action_repeat)
    if suite_name in discrete_suites:
        module = discrete_suites[suite_name]
        missing = module.missing_extra()
        if missing:
            raise ImportError(missing)
        return module.make(task, seed=seed, obs=obs, size=size, action_repeat=action_repeat)
    rendering.select_backend()  # before MuJoCo is imported
    if suite_name == "metaworld":
        return MetaWorldEnv(task, seed=seed, obs=obs, size=size, action_repeat=action_repeat,
                            fast_render=fast_render)
    return DMCEnv(task, seed=seed, obs=obs, size=size, action_repeat=action_repeat,
                  fast_render=fast_render, distraction=distraction)

