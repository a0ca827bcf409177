r"""Crafter (Hafner, 2021): an open-world survival game with 22 achievements, discrete actions
(an optional extra).

``crafter_reward`` (the official code's task). Install: ``pip install -r requirements-crafter.txt``
(docs/benchmarks.md).

The protocol is the official code's crafter config: ``crafter.Env(size, reward=True, seed)`` with
Crafter's own defaults otherwise (a 64×64 world, a 9×9 view of which 9×7 is the map and the rest
the inventory, episodes of at most 10,000 steps), 64×64 images, 17 actions as a one-hot, action
repeat 1, and a time limit of 1000 frames on top: an episode ends at the player's death
(``is_terminal``, discount 0) or after 1000 agent steps (``is_last`` only). The Crafter paper
evaluates episodes of up to 10,000 steps; the official code's time limit cuts them at 1000, and so
does this module by default (``time_limit``). The official Crafter env repeats no action (its
config's action repeat of 1 enters only the time limit, 1000 // 1, and the frame count); here an
``action_repeat`` above 1 repeats the action, rewards summed, which the protocol never uses.
World generation is seeded from the env seed: the
package seeds episode k's world with ``hash((seed, k))``, so a seed gives the same worlds in every
process.

Each observation carries ``log_achievement_<name>`` for the 22 achievements: how often the
achievement was unlocked so far in the episode (the package's ``info["achievements"]``), 0 at
reset. ``success_rates`` turns the final counts of a set of episodes into success rates in
percent, and ``crafter_score`` those into the Crafter score of the paper. Both need no package.

Package fixes, local to this module:

* ``crafter.env`` imports the unmaintained ``gym`` when it is installed (for its space classes
  only; without it the package uses named tuples of its own). ``gym`` is hidden for the length
  of the import so that it is not loaded (it prints a warning at import), unless something
  imported it already.
* The package's world generation uses ``np.bool``, which NumPy 1.24–1.26 lack; NumPy 2 defines it
  again (``np.bool is np.bool_``), so with the pinned NumPy 2.4 nothing is patched. On an older
  NumPy the alias ``np.bool = np.bool_`` is set before the import, as NumPy 2 itself has it.
* The package is not deterministic under a seed: each chunk's objects are kept in a ``set``,
  whose order follows the objects' memory addresses, and the creature to despawn is picked by a
  seeded index into that order, so the same seed and actions give different episodes in
  different runs (two processes parted after about 100 steps here). The env's world keeps them
  in insertion order instead (``_ordered_chunks``): the same choices by the same generator, in
  an order that is the same in every run.
* ``crafter`` 1.8.0 reads its data with ``ruamel.yaml``'s ``safe_load``, which ruamel.yaml 0.18
  removed: requirements-crafter.txt pins 0.17.40.
"""

from __future__ import annotations

import collections
import importlib.util
import math
import sys
import warnings
from typing import Iterable, Mapping, Sequence

import numpy as np

from suites import FLAGS, check_obs_args, check_onehot, check_size

TASK_NAMES = ["crafter_reward"]
INSTALL = "pip install -r requirements-crafter.txt"

# crafter.constants.achievements of crafter 1.8.0 (its data.yaml), in the package's order; the env
# checks that the installed package has the same list.
ACHIEVEMENTS = (
    "collect_coal", "collect_diamond", "collect_drink", "collect_iron", "collect_sapling",
    "collect_stone", "collect_wood", "defeat_skeleton", "defeat_zombie", "eat_cow", "eat_plant",
    "make_iron_pickaxe", "make_iron_sword", "make_stone_pickaxe", "make_stone_sword",
    "make_wood_pickaxe", "make_wood_sword", "place_furnace", "place_plant", "place_stone",
    "place_table", "wake_up",
)
LOG_PREFIX = "log_achievement_"
LOG_KEYS = tuple(LOG_PREFIX + name for name in ACHIEVEMENTS)
NUM_ACTIONS = 17  # len(crafter.constants.actions): noop, 4 moves, do, sleep, 4 places, 6 makes
TIME_LIMIT = 1000  # frames per episode at most: the official code's crafter config
ACTION_REPEAT = 1  # frames per agent step: the official crafter config


def missing_extra() -> str | None:
    """One line saying what to install when the extra is missing, else None (imports nothing)."""
    if importlib.util.find_spec("crafter") is None:
        return f"Crafter needs crafter, not installed: {INSTALL} (docs/benchmarks.md)"
    return None


# ------------------------------------------------------------------------------ the score
def success_rates(episodes: Sequence[Mapping[str, float]], keys: Iterable[str] | None = None) -> dict[str, float]:
    r"""Per achievement, the percentage of ``episodes`` in which it was unlocked at least once.

    Args:
        episodes: one mapping per episode from a key (e.g. ``log_achievement_collect_wood``) to
            the episode's final count of that achievement.
        keys: the keys to rate (default: those of the first episode, in its order); every
            episode must have them.

    Returns:
        {key: 100 · (episodes with count > 0) / len(episodes)}, floats in [0, 100].
    """
    episodes = list(episodes)
    if not episodes:
        raise ValueError("success_rates needs at least one episode")
    keys = list(episodes[0]) if keys is None else list(keys)
    for index, episode in enumerate(episodes):
        missing = [key for key in keys if key not in episode]
        if missing:
            raise KeyError(f"episode {index} has no count for {missing[0]!r}")
    return {key: 100.0 * sum(float(episode[key]) > 0 for episode in episodes) / len(episodes) for key in keys}


def crafter_score(rates: Mapping[str, float] | Iterable[float]) -> float:
    r"""The Crafter score of Hafner (2021): S = exp(mean_i ln(1 + s_i)) − 1, with s_i ∈ [0, 100]
    the success rate of achievement i in percent (a geometric mean of 1 + s_i, less 1, so that
    rare achievements weigh as much as common ones). 0 when nothing was ever unlocked, 100 when
    everything was unlocked in every episode.

    Args:
        rates: the success rates in percent, as a mapping (e.g. from ``success_rates``; its
            values are used) or a sequence; the paper's score averages over all 22 achievements.
    """
    values = list(rates.values() if isinstance(rates, Mapping) else rates)
    if not values:
        raise ValueError("crafter_score needs at least one success rate")
    for value in values:
        if not 0.0 <= float(value) <= 100.0:
            raise ValueError(f"success rates are percentages in [0, 100], got {value!r}")
    return math.exp(sum(math.log1p(float(value)) for value in values) / len(values)) - 1.0


# ------------------------------------------------------------------------------ the env
def import_package():
    """``crafter``, imported with ``gym`` hidden (see the module docstring) and the NumPy alias."""
    if "crafter" in sys.modules:
        return sys.modules["crafter"]
    if not hasattr(np, "bool"):  # NumPy 1.24–1.26 only; NumPy 2 has np.bool again
        np.bool = np.bool_
    hide_gym = sys.modules.get("gym") is None  # not imported yet (or blocked already)
    before = sys.modules.get("gym", ...)
    if hide_gym:
        sys.modules["gym"] = None  # `import gym` raises ImportError: crafter uses its own space tuples
    try:
        with warnings.catch_warnings():  # ruamel.yaml 0.17's notice that safe_load will go
            warnings.simplefilter("ignore", PendingDeprecationWarning)
            import crafter
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] == "crafter":
            raise ImportError(missing_extra() or f"crafter cannot be imported: {exc}") from exc
        raise
    finally:
        if hide_gym:
            if before is ...:
                del sys.modules["gym"]
            else:
                sys.modules["gym"] = before
    return crafter


class _ObjectSet(dict):
    """A set of objects in insertion order (a dict's keys): what the package's world keeps per
    chunk, instead of a ``set``, whose order follows the objects' memory addresses."""

    def add(self, obj) -> None:
        self[obj] = None

    def remove(self, obj) -> None:
        del self[obj]


def _ordered_chunks(world) -> None:
    """Make ``world`` (a ``crafter.engine.World``) keep each chunk's objects in insertion order,
    now and after every ``world.reset``: the package picks the creature to despawn by an index
    drawn from the seeded generator into the list of the chunk's creatures, so with ``set`` the
    same seed and actions give different episodes in different runs."""
    reset = world.reset

    def ordered_reset(seed=None):
        reset(seed)
        world._chunks = collections.defaultdict(_ObjectSet)

    world.reset = ordered_reset
    world._chunks = collections.defaultdict(_ObjectSet)


class CrafterEnv:
    r"""``crafter_reward`` in the observation-dict format of ``envs``.

    ``reset`` starts the package's next world (seeded from ``seed`` and the episode index); ``step``
    takes a one-hot (17,), plays it for ``action_repeat`` frames (rewards summed, stopping early
    at death), and returns the rendered view. ``is_last`` at death or after
    ``time_limit // action_repeat`` agent steps; ``is_terminal`` only at death (the package's
    discount 0). Reward (``reward=True``): +1 for each achievement unlocked for the first time in
    the episode, plus the change in health / 10.
    """

    discrete = True
    flags = FLAGS
    log_keys = LOG_KEYS
    action_dim = NUM_ACTIONS

    def __init__(self, task: str = "crafter_reward", seed: int = 0, obs: str = "pixels", size=(64, 64),
                 action_repeat: int = ACTION_REPEAT, time_limit: int = TIME_LIMIT):
        """Create the game.

        Args:
            task: ``crafter_reward``.
            seed: the package's seed (the worlds of all episodes follow from it).
            obs: "pixels" only.
            size: (height, width) of the image.
            action_repeat: frames per agent step (the official protocol: 1).
            time_limit: frames per episode at most (the official protocol: 1000); the episode is
                cut after ``time_limit // action_repeat`` agent steps.
        """
        if task not in TASK_NAMES:
            raise ValueError(f"unknown Crafter task {task!r}; the tasks are {', '.join(TASK_NAMES)}")
        check_obs_args(obs, action_repeat)
        if obs != "pixels":
            raise ValueError("Crafter has image observations only: obs='state' is not supported")
        self._height, self._width = check_size(size)
        if int(time_limit) != time_limit or time_limit < action_repeat:
            raise ValueError(f"time_limit must be an int of at least action_repeat frames, got {time_limit!r}")
        self._repeat = int(action_repeat)
        self._max_steps = int(time_limit) // self._repeat
        crafter = import_package()
        if tuple(crafter.constants.achievements) != ACHIEVEMENTS or len(crafter.constants.actions) != NUM_ACTIONS:
            raise RuntimeError("the installed crafter has other achievements or actions than crafter 1.8.0: "
                               f"{INSTALL}")
        self._env = crafter.Env(size=(self._width, self._height), reward=(task == "crafter_reward"),
                                seed=int(seed))
        _ordered_chunks(self._env._world)
        self.obs_space = {"image": ((self._height, self._width, 3), np.dtype(np.uint8))}
        self._steps = 0
        self._counts = dict.fromkeys(ACHIEVEMENTS, 0)
        self._image = None
        self._done = True

    def _observation(self, image, reward: float, is_first: bool, is_last: bool, is_terminal: bool) -> dict:
        """Assemble the observation dict."""
        self._image = image
        out = dict(image=image, reward=np.float32(reward), is_first=is_first, is_last=is_last,
                   is_terminal=is_terminal)
        out.update({LOG_PREFIX + name: np.float32(self._counts[name]) for name in ACHIEVEMENTS})
        return out

    def reset(self) -> dict:
        """Generate the next world; returns the first observation (counts 0, reward 0)."""
        if self._env is None:
            raise RuntimeError("the env is closed")
        image = self._env.reset()
        self._steps = 0
        self._counts = dict.fromkeys(ACHIEVEMENTS, 0)
        self._done = False
        return self._observation(image, 0.0, True, False, False)

    def step(self, action) -> dict:
        """Play the one-hot ``action`` for ``action_repeat`` frames; returns the observation."""
        index = check_onehot(action, self.action_dim)  # a bad action: a one-line ValueError first
        if self._done:
            raise RuntimeError("episode is over (or not started): call reset() before step()")
        reward, dead = 0.0, False
        for _ in range(self._repeat):
            image, frame_reward, done, info = self._env.step(index)
            reward += float(frame_reward)
            self._counts.update({name: int(info["achievements"][name]) for name in ACHIEVEMENTS})
            dead = info["discount"] == 0
            if done:
                break
        self._steps += 1
        self._done = bool(done) or self._steps >= self._max_steps
        return self._observation(image, reward, False, self._done, bool(dead))

    def _render(self) -> np.ndarray:
        """The observation image of the current state (the package's view at (H, W))."""
        return self._env.render()

    def render(self, size: int | None = None) -> np.ndarray:
        """The current view at ``size`` × ``size`` (default: the observation's H × W), uint8.

        The package draws night-time noise from the world's random generator; it is saved and
        restored around this render, so a video does not change the episode.
        """
        if self._env is None or self._env._player is None:
            raise RuntimeError("render() needs a reset() env")
        if size is None:
            return self._image.copy()
        random = self._env._world.random
        state = random.get_state()
        try:
            return self._env.render((int(size), int(size)))
        finally:
            random.set_state(state)

    def close(self) -> None:
        """Release the game (safe to call twice)."""
        self._env = None
        self._done = True


def make(task: str, seed: int = 0, obs: str = "pixels", size=(64, 64), action_repeat: int = ACTION_REPEAT,
         time_limit: int = TIME_LIMIT) -> CrafterEnv:
    """The Crafter env of ``task`` (see ``CrafterEnv``); ``envs.make_env`` calls this."""
    return CrafterEnv(task, seed=seed, obs=obs, size=size, action_repeat=action_repeat, time_limit=time_limit)
