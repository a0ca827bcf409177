r"""The benchmarks of the paper (§4) behind one observation-dict interface.

Suites: DeepMind Control from pixels or state (any dm_control suite task; the paper uses 20),
DMC-Subtle (five DMC tasks whose task-critical object is shrunk), Meta-World MT1 (50
manipulation tasks, metric the success rate; ``suites/metaworld.py``), the Distracting Control
Suite (the 20 DMC tasks as ``dcs_<task>`` with colour, camera and background distractions, an
optional extra; ``suites/distracting.py``) and ``synthetic_dot``, a tiny numpy-only pixel task
for fast tests (``suites/synthetic.py``); any gymnasium env is a task as ``gym:<EnvId>`` or
``gym:<module>:<EnvId>`` (``suites/gym.py``; docs/own_env.md). This file holds the task
names, ``make_env`` and the observation format; DMC is ``suites/dmc.py`` (DMC-Subtle's edits of
its models are in ``suites/dmc_subtle.py``); the argument checks that all suites share are in
``suites/__init__.py``.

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
``VectorEnv`` (``suites/vector_env.py``) steps several in separate processes. ``env_kwargs`` turns a
run's ``config.Config`` into ``make_env``'s settings, the one way training, evaluation and the
tools rebuild a run's env; ``check_config`` says in one line when a Config cannot work for its task.

Rendering: ``make_env`` chooses MuJoCo's OpenGL backend (``suites.rendering.select_backend``)
before MuJoCo is imported; dm_control and metaworld are imported only when a task needs them,
so ``import envs`` is fast, has no side effects, and works without them.
"""

from __future__ import annotations

import difflib
import functools

from suites import check_obs_args, rendering, vector_env
from suites import atari, crafter, distracting, dmc, gym, memory_maze
from suites.dmc import DMCEnv  # noqa: F401  (part of this interface)
from suites.dmc_subtle import SUBTLE_TASKS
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
    lines.append(gym.LISTING)
    return "\n".join(lines)


def check_task(name: str) -> str:
    """Return the suite of a task name ("dmc", "dmc_subtle", "metaworld", "distracting",
    "atari", "crafter", "memorymaze", "synthetic", "gym").

    Raises:
        ValueError: one line naming the closest known tasks and the listing command.
    """
    if not isinstance(name, str):
        raise ValueError(f"task name must be a string, got {type(name).__name__}")
    if gym.is_name(name):  # gym:<EnvId> or gym:<module>:<EnvId>, any gymnasium env (suites/gym.py)
        gym.check_name(name)  # one line: a malformed name, a missing module, an unknown id
        return "gym"
    for suite_name, names in TASKS.items():
        if name in names:
            return suite_name
    if dmc.parse_name(name) is not None:
        return "dmc"
    prefix = distracting.PREFIX
    if name.startswith(prefix) and dmc.parse_name(name[len(prefix):]) is not None:
        return "distracting"
    known = [task for group in TASKS.values() for task in group]
    known += [f"{d}_{t}" for d, t in dmc.suite_tasks() if f"{d}_{t}" not in known]
    close = difflib.get_close_matches(name, known, n=3, cutoff=0.5)
    hint = f"did you mean {', '.join(close)}? " if close else gym.hint(name)
    raise ValueError(f"unknown task {name!r}; {hint}run `python train.py --list-tasks` "
                     "for the full list")


# ------------------------------------------------------------------------------ factory


def make_env(task: str, seed: int, obs: str = "pixels", size=(64, 64), action_repeat: int | None = None,
             fast_render: bool = False, distraction: distracting.Distraction | None = None,
             shadow_size: int = 0):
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
        shadow_size: MuJoCo tasks only: texels per side of the shadow map (0: the task's own,
            2048 on DMC; ``suites.rendering.set_shadow_size``).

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
    if suite_name == "gym":
        return gym.make(task, seed=seed, obs=obs, size=size, action_repeat=action_repeat, fast_render=fast_render,
                        shadow_size=shadow_size)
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
                            fast_render=fast_render, shadow_size=shadow_size)
    return DMCEnv(task, seed=seed, obs=obs, size=size, action_repeat=action_repeat,
                  fast_render=fast_render, distraction=distraction, shadow_size=shadow_size)


class VectorEnv(vector_env.VectorEnv):
    """``num_envs`` envs of ``task`` stepped together, each in its own process: env i is
    ``make_env(task, seed + i, **make_env_kwargs)`` (``suites/vector_env.py``: the reset
    semantics, the worker processes)."""

    def __init__(self, task: str, seed: int, num_envs: int = 1, context: str = "spawn", **make_env_kwargs):
        check_task(task)
        super().__init__(functools.partial(make_env, task, **make_env_kwargs), seed, num_envs, context)


# ------------------------------------------------------------------------------ a run's env


def env_kwargs(cfg, evaluation: tuple | None = None) -> dict:
    """``make_env``'s keyword arguments (all but task and seed) for a run's ``config.Config``: the
    observation, image size, action repeat, rendering and, on the Distracting Control Suite, the
    run's distraction (``evaluation``: the (seed of env 0, envs, episodes) of an evaluation's
    envs, ``suites.distracting.from_config``). Training, evaluation and every tool build a run's
    env from this, so they all build the same one."""
    kwargs = dict(obs=cfg.obs, size=(cfg.image_size, cfg.image_size), action_repeat=cfg.action_repeat,
                  fast_render=cfg.fast_render, shadow_size=cfg.shadow_size)
    if check_task(cfg.task) == "distracting":
        kwargs["distraction"] = distracting.from_config(cfg, evaluation)
    return kwargs


def check_config(cfg) -> None:
    """ValueError (one line) when a run's ``config.Config`` cannot work for its task: an unknown
    task name, or Distracting Control Suite settings that cannot work (its extra missing, a
    background without videos; ``suites.distracting.check_config``)."""
    distracting.check_config(cfg, check_task(cfg.task))


def check_installed(task: str) -> None:
    """ImportError (one line naming the install) when ``task``'s suite is an optional extra that
    is not installed here (Atari, Crafter, Memory Maze; the Distracting Control Suite's extra is
    checked by ``check_config``), so that a run says so before it starts anything."""
    extra = {"atari": atari, "crafter": crafter, "memorymaze": memory_maze}.get(check_task(task))
    if extra is not None and extra.missing_extra():
        raise ImportError(extra.missing_extra())
