r"""The Distracting Control Suite (Stone et al., 2021): DMC with colour, camera and background
distractions, an optional extra (``pip install -r requirements-distracting.txt``).

The paper's limitations leave it for future work: augmentation may still help under camera
jitter or strong visual distraction, where redundancy reduction alone has no pixel-level prior.
The tasks are ``dcs_<DMC task>`` (``envs.TASKS["distracting"]``: the paper's 20 DMC tasks); each is
``suites.dmc.DMCEnv`` (same physics, camera, action repeat, rewards and images) on the environment that
the suite's own package, ``distracting_control.suite.load``, builds: its distraction wrappers
change the model's colours, the camera pose in the physics data and the skybox texture before
each frame is rendered. What each difficulty changes, its cost and the DAVIS download:
docs/benchmarks.md.

Two fixes to the package, both applied where it is imported here (``import_package``), none to
its files (dm_control's quadruped also needs ``suites.patch_dm_control_numpy`` on numpy 2.4):

* MuJoCo 3 renamed ``mjModel.tex_rgb`` to ``tex_data``; the background wrapper reads and writes
  ``tex_rgb``, so dm_control's ``MjModel`` gets a ``tex_rgb`` property that is ``tex_data``.
* The package imports the old ``gym`` at import time, for one name, ``gym.envs.register``, with
  which it registers gym ids for its own gym interface (not used here). It is handed a stand-in
  module with a ``register`` that does nothing, for the length of its import: the unmaintained gym
  (which does not support numpy 2 and prints a deprecation notice in every process that imports
  it) is never loaded. pip still installs gym, as the package declares it.

Seeds. A training env seeded ``seed`` draws its distractions from ``training_seed(seed)`` (the
package's ``distraction_seed``), so they follow the run seed. Evaluation envs are built with
``Distraction.evaluation``: the distractions of evaluation episode k are drawn afresh from
``evaluation_seed(k)`` at its reset, whatever the run, its seed or its number of envs, so that
episode k of every evaluation of every agent sees the same distractions.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import importlib.util
import math
import os
import sys
import types

import numpy as np

from suites import rendering
from suites import import_suite, patch_dm_control_numpy

PREFIX = "dcs_"  # dcs_<DMC task>: the suite's task names
INSTALL = "pip install -r requirements-distracting.txt"
TYPES = ("background", "camera", "color")  # the package's distraction types
DIFFICULTIES = ("easy", "medium", "hard")
MIN_VIDEOS = {"easy": 4, "medium": 8, "hard": 1}  # the package's videos per difficulty (hard: all)
_MODULES = {"distracting_control": "distracting-control", "cv2": "opencv-python-headless",
            "PIL": "pillow"}  # what the package imports → what pip installs
_TRAINING, _EVALUATION = 0x44435354, 0x44435345  # mixed into the seeds: "DCST", "DCSE"


# ------------------------------------------------------------------------------ settings
@dataclasses.dataclass(frozen=True)
class Distraction:
    """What the suite changes in the images (train.py's ``--distraction*`` flags).

    Attributes:
        types: a subset of ``TYPES``; () distracts nothing (the clean DMC task, through the
            package).
        difficulty: "easy", "medium" or "hard" (the package's presets; docs/benchmarks.md).
        dynamic: distractions also change during an episode, not only at each reset.
        videos: folder of background videos as frame folders (``<video>/<frame>.jpg``, DAVIS
            2017's ``JPEGImages/480p``); needed by "background" only.
        evaluation: None for a training env; for an evaluation env ``(seed of env 0, envs,
            episodes per evaluation)``, from which each of its resets knows its episode index
            (see ``EpisodeSeeds``).
    """

    types: tuple = ("camera", "color")
    difficulty: str = "easy"
    dynamic: bool = False
    videos: str = ""
    evaluation: tuple | None = None


def parse_types(text: str) -> tuple:
    """``--distraction`` text → the sorted types ("color,camera" → ("camera", "color"); "none"
    → ()).

    Raises:
        ValueError: one line naming the unknown type and the known ones.
    """
    names = [name.strip() for name in str(text).split(",") if name.strip()]
    if names == ["none"]:
        return ()
    unknown = [name for name in names if name not in TYPES]
    if unknown or not names:
        raise ValueError(f"--distraction {text!r}: expects comma-separated types of "
                         f"{', '.join(TYPES)} (or none)")
    return tuple(sorted(set(names)))


def subfolders(folder: str) -> list:
    """The names of the folders in ``folder`` that hold a ``.jpg`` frame, sorted (the videos)."""
    def has_frames(path):
        return any(entry.is_file() and entry.name.lower().endswith(".jpg")
                   for entry in os.scandir(path))
    return sorted(entry.name for entry in os.scandir(folder)
                  if entry.is_dir() and has_frames(entry.path))


def video_folders(folder: str) -> list:
    """The background videos in ``folder``, as the package's ``dataset_videos``: DAVIS 2017's 60
    training videos in the package's order when the folder holds them all (the suite's own
    choice, its ``"train"``: easy takes the first 4, medium 8), else every subfolder, sorted."""
    from distracting_control.background import DAVIS17_TRAINING_VIDEOS  # after import_package()
    names = subfolders(folder)
    return list(DAVIS17_TRAINING_VIDEOS) if set(DAVIS17_TRAINING_VIDEOS) <= set(names) else names


def missing_extra() -> str | None:
    """One line saying what to install when the extra is missing, else None (imports nothing)."""
    missing = [pip for module, pip in _MODULES.items() if importlib.util.find_spec(module) is None]
    if not missing:
        return None
    return (f"the Distracting Control Suite needs {', '.join(missing)}, not installed: {INSTALL} "
            "(docs/benchmarks.md)")


def check(distraction: Distraction) -> None:
    """Raise ValueError with one line for settings that cannot work (before any env is built):
    an unknown type or difficulty, background without a folder of enough videos, a folder
    without background. The extra's presence is ``missing_extra``'s."""
    unknown = [name for name in distraction.types if name not in TYPES]
    if unknown:
        raise ValueError(f"unknown distraction type {unknown[0]!r}: use {', '.join(TYPES)}")
    if distraction.difficulty not in DIFFICULTIES:
        raise ValueError(f"--distraction-difficulty must be one of {', '.join(DIFFICULTIES)}, "
                         f"got {distraction.difficulty!r}")
    folder = distraction.videos
    if "background" not in distraction.types:
        if folder:
            raise ValueError("--distraction-videos is read by background distraction only: add "
                             "background to --distraction")
        return
    if not folder:
        raise ValueError("background distraction needs videos: download DAVIS 2017 (trainval, "
                         "480p; docs/benchmarks.md) and pass --distraction-videos "
                         "DAVIS/JPEGImages/480p")
    if not os.path.isdir(folder):
        raise ValueError(f"--distraction-videos {folder}: no such folder (give DAVIS 2017's "
                         "JPEGImages/480p, a folder of <video>/<frame>.jpg; docs/benchmarks.md)")
    found, needed = len(subfolders(folder)), MIN_VIDEOS[distraction.difficulty]
    if found < needed:
        raise ValueError(f"--distraction-videos {folder} holds {found} video folder(s); "
                         f"--distraction-difficulty {distraction.difficulty} needs at least "
                         f"{needed} (<video>/<frame>.jpg, as DAVIS 2017's JPEGImages/480p)")


FLAGS = {"distraction": "camera,color", "distraction_difficulty": "easy",  # config.Config's fields
         "distraction_dynamic": False, "distraction_videos": ""}  # of this suite, their defaults


def from_config(cfg, evaluation: tuple | None = None) -> Distraction:
    """The ``Distraction`` of config.Config (its ``--distraction*`` flags)."""
    return Distraction(types=parse_types(cfg.distraction), difficulty=cfg.distraction_difficulty,
                       dynamic=bool(cfg.distraction_dynamic), videos=cfg.distraction_videos,
                       evaluation=evaluation)


def check_config(cfg, suite: str) -> None:
    """Raise ValueError with one line when train.py's settings cannot work for this suite: the
    extra missing (what to install), a background without videos (what to download and where
    to point it), bad values, state observations, or distraction flags on another suite's task."""
    if suite != "distracting":
        changed = [name for name, default in FLAGS.items() if getattr(cfg, name) != default]
        if changed:
            flag = "--" + changed[0].replace("_", "-")
            raise ValueError(f"{flag} applies to the Distracting Control "
                             f"Suite's {PREFIX}<task> tasks only, not {cfg.task} (python train.py "
                             "--list-tasks)")
        return
    if cfg.obs != "pixels":
        raise ValueError(f"{cfg.task} distracts the images: use --obs pixels (its state is "
                         f"{cfg.task[len(PREFIX):]}'s, unchanged)")
    check(from_config(cfg))  # the command's own mistakes first, then the machine's
    problem = missing_extra()
    if problem:
        raise ValueError(problem)


# ------------------------------------------------------------------------------ seeds
def training_seed(seed: int) -> int:
    """The package's ``distraction_seed`` of a training env seeded ``seed`` (a stream apart
    from the task's own, which ``seed`` seeds)."""
    return int(np.random.SeedSequence([_TRAINING, int(seed) % 2**32]).generate_state(1)[0])


def evaluation_seed(episode: int) -> int:
    """The distraction seed of evaluation episode ``episode`` (0, 1, …): the same in every
    evaluation, run and agent."""
    return int(np.random.SeedSequence([_EVALUATION, int(episode)]).generate_state(1)[0])


def evaluation_episode(evaluation: tuple, seed: int, reset: int) -> int:
    r"""Index of the evaluation episode that the ``reset``-th reset (0, 1, …) of the evaluation
    env seeded ``seed`` starts.

    ``evaluation`` = (seed of env 0, n envs, E episodes). ``train.evaluate`` plays rounds of one
    episode per env, every env reset at each round's start (DMC episodes all end at the time
    limit, so no env resets in between): env i plays episodes i, n + i, 2n + i, … of its
    evaluation, ⌈E / n⌉ rounds, and an evaluation starts every ⌈E / n⌉ resets.
    """
    first, envs, episodes = (int(value) for value in evaluation)
    index, rounds = int(seed) - first, max(1, math.ceil(episodes / envs))
    if not 0 <= index < envs:
        raise ValueError(f"an evaluation env of seed {seed} is not one of the {envs} envs from "
                         f"seed {first}")
    return (reset % rounds) * envs + index


# ------------------------------------------------------------------------------ the package
@contextlib.contextmanager
def _gym_register_only():
    """During the package's import: ``gym`` and ``gym.envs`` are a stand-in whose ``register``
    does nothing, unless gym is imported already (then the real one is used). Removed again
    afterwards, so a later ``import gym`` finds the real package or none."""
    if "gym" in sys.modules:
        yield
        return
    gym, gym_envs = types.ModuleType("gym"), types.ModuleType("gym.envs")
    gym_envs.register = lambda *args, **kwargs: None  # the package's gym ids: not used here
    gym.envs = gym_envs
    sys.modules.update({"gym": gym, "gym.envs": gym_envs})
    try:
        yield
    finally:
        for name, module in (("gym", gym), ("gym.envs", gym_envs)):
            if sys.modules.get(name) is module:
                del sys.modules[name]


def _map_tex_rgb() -> None:
    """Give dm_control's MjModel a ``tex_rgb`` that is MuJoCo 3's ``tex_data`` (the same array, so
    the background wrapper's writes land in the model); a no-op where ``tex_rgb`` exists."""
    from dm_control.mujoco.wrapper import core
    if not hasattr(core.MjModel, "tex_rgb"):
        core.MjModel.tex_rgb = property(lambda self: self._model.tex_data,
                                        doc="MuJoCo 2's name of tex_data (distracting_control's)")


def import_package():
    """``distracting_control.suite``, imported after the GL backend is chosen, with the fixes of
    the module docstring (the tex_rgb name, gym) and dm_control's numpy fix.

    Raises:
        ImportError: one line naming the install command when the extra is missing.
    """
    problem = missing_extra()
    if problem:
        raise ImportError(problem)
    import_suite("dm_control.suite", "dm-control")  # the GL backend first, one-line errors
    patch_dm_control_numpy()
    _map_tex_rgb()
    with _gym_register_only():
        try:
            return importlib.import_module("distracting_control.suite")
        except ModuleNotFoundError as exc:
            if (exc.name or "").split(".")[0] in _MODULES:
                raise ImportError(f"the Distracting Control Suite needs {exc.name}: "
                                  f"{INSTALL}") from exc
            raise


# ------------------------------------------------------------------------------ environments
class EpisodeSeeds:
    r"""The package's environment whose distractions are drawn, at each reset, from a seed given
    per episode: ``seed_of(reset index)`` → seed, or None to keep drawing from the stream the
    environment was built with. Everything else is the package's environment (attributes pass
    through), so ``suites.dmc.DMCEnv`` uses it as it uses a dm_control environment.

    Reseeding sets the random state of each of the package's distraction wrappers to a fresh
    ``RandomState(seed)``: what ``suite.load(distraction_seed=seed)`` gives them, so episode k
    is distracted as the first episode of an environment built with that seed.
    """

    def __init__(self, env, seed_of):
        self._env, self._seed_of, self.resets = env, seed_of, 0
        self.episode_seed = None  # the current episode's distraction seed (None: the stream's)
        self._wrappers = []
        layer = env
        while type(layer).__module__.startswith("distracting_control."):  # color, camera, bg
            if not isinstance(vars(layer).get("_random_state"), np.random.RandomState):
                raise RuntimeError(f"distracting_control's {type(layer).__name__} keeps no "
                                   "_random_state: this version of the package is not supported "
                                   "(distracting-control==0.1.1rc3)")
            self._wrappers.append(layer)
            layer = vars(layer)["_env"]

    def reset(self):
        """Start an episode, its distractions drawn from ``seed_of(resets)`` when not None."""
        seed = self._seed_of(self.resets)
        self.resets += 1
        if seed is not None:
            for wrapper in self._wrappers:
                wrapper._random_state = np.random.RandomState(seed)
            self.episode_seed = seed
        return self._env.reset()

    def step(self, action):
        return self._env.step(action)

    def __getattr__(self, name):
        return getattr(self._env, name)


def load(domain: str, task: str, seed: int, distraction: Distraction, camera: int):
    """The package's ``suite.load`` of (domain, task) with the distraction settings, the task
    seeded ``seed`` and the distractions seeded as in the module docstring; no pixel wrapper
    (``suites.dmc.DMCEnv`` renders camera ``camera`` itself, after the distractions were applied).

    Raises:
        ImportError: the extra is not installed (one line).
        ValueError: settings that cannot work (``check``; one line).
    """
    check(distraction)
    suite = import_package()
    background = "background" in distraction.types
    if background:
        rendering.check_renderer()  # the background wrapper uploads a texture at the first reset
    videos = distraction.videos if background else None
    env = suite.load(domain, task, difficulty=distraction.difficulty, dynamic=distraction.dynamic,
                     distraction_types=tuple(distraction.types), task_kwargs={"random": seed},
                     background_dataset_path=videos,
                     background_dataset_videos=video_folders(videos) if background else None,
                     render_kwargs={"camera_id": camera}, from_pixels=False,
                     distraction_seed=training_seed(seed))
    channels = int(env.physics.model.tex_nchannel[0])
    if background and channels != 3:
        raise RuntimeError(f"{domain}'s skybox texture has {channels} channels; the background "
                           "distraction writes 3")
    if distraction.evaluation is None:
        return EpisodeSeeds(env, lambda reset: None)
    evaluation = tuple(distraction.evaluation)
    evaluation_episode(evaluation, seed, 0)  # checks that this env is one of them
    return EpisodeSeeds(env, lambda reset: evaluation_seed(
        evaluation_episode(evaluation, seed, reset)))
