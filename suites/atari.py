r"""Atari 100k through the Arcade Learning Environment: discrete actions (an optional extra).

The 26 games of the Atari 100k benchmark as ``atari_<game>`` (the official code's run script);
the game names are ale-py's ROM names (``jamesbond`` included), the ROMs come with its wheel.
Install: ``pip install -r requirements-atari.txt`` (docs/benchmarks.md).

The protocol is the official code's atari100k config (and Machado et al., 2018, for what the
settings mean): 64×64 colour frames resized with pillow's bilinear filter; action repeat 4, the
image the pixel-wise maximum of the last two frames of the repeat; 0 to 30 no-op frames at reset
(the count drawn by the env's seeded generator); no sticky actions; the game's minimal action
set; lives ignored (a life lost ends nothing); rewards unclipped; episodes cut at 108,000 frames
(27,000 agent steps at repeat 4, the no-op frames not counted). ``ale_py`` is imported only when
an env is built, so this module imports cheaply without it.
"""

from __future__ import annotations

import importlib.util

import numpy as np

from suites import FLAGS, check_obs_args, check_onehot, check_size

PREFIX = "atari_"
GAMES = (
    "alien", "amidar", "assault", "asterix", "bank_heist", "battle_zone", "boxing", "breakout",
    "chopper_command", "crazy_climber", "demon_attack", "freeway", "frostbite", "gopher", "hero",
    "jamesbond", "kangaroo", "krull", "kung_fu_master", "ms_pacman", "pong", "private_eye", "qbert",
    "road_runner", "seaquest", "up_n_down",
)
TASK_NAMES = [PREFIX + game for game in GAMES]
# (random, human) scores per game, the reference points of the human-normalised score
# (score − random) / (human − random) that Atari 100k results are reported in (Mnih et al., 2015).
REFERENCE_SCORES = {
    "alien": (227.8, 7127.7), "amidar": (5.8, 1719.5), "assault": (222.4, 742.0), "asterix": (210.0, 8503.3),
    "bank_heist": (14.2, 753.1), "battle_zone": (2360.0, 37187.5), "boxing": (0.1, 12.1), "breakout": (1.7, 30.5),
    "chopper_command": (811.0, 7387.8), "crazy_climber": (10780.5, 35829.4), "demon_attack": (152.1, 1971.0),
    "freeway": (0.0, 29.6), "frostbite": (65.2, 4334.7), "gopher": (257.6, 2412.5), "hero": (1027.0, 30826.4),
    "jamesbond": (29.0, 302.8), "kangaroo": (52.0, 3035.0), "krull": (1598.0, 2665.5),
    "kung_fu_master": (258.5, 22736.3), "ms_pacman": (307.3, 6951.6), "pong": (-20.7, 14.6),
    "private_eye": (24.9, 69571.3), "qbert": (163.9, 13455.0), "road_runner": (11.5, 7845.0),
    "seaquest": (68.4, 42054.7), "up_n_down": (533.4, 11693.2),
}


def human_normalised(task: str, score: float) -> float:
    """(score − random) / (human − random) of ``atari_<game>``: 0 plays like a random policy, 1 like
    the human tester of Mnih et al. (2015)."""
    random_score, human_score = REFERENCE_SCORES[task[len(PREFIX):]]
    return (float(score) - random_score) / (human_score - random_score)
INSTALL = "pip install -r requirements-atari.txt"

TIME_LIMIT = 108_000  # frames per episode (the emulator's frames; the no-op start not counted)
NOOP_MAX = 30  # at most this many no-op frames after each reset
ACTION_REPEAT = 4  # frames per agent step: the official code's atari100k config
POOLING = 2  # the image is the maximum over this many last frames of each action repeat


def missing_extra() -> str | None:
    """One line saying what to install when the extra is missing, else None (imports nothing)."""
    if importlib.util.find_spec("ale_py") is None:
        return f"Atari needs ale-py, not installed: {INSTALL} (docs/benchmarks.md)"
    return None


def make(task: str, seed: int, obs: str = "pixels", size=(64, 64), action_repeat: int = ACTION_REPEAT,
         **kwargs) -> "AtariEnv":
    """Build the ``atari_<game>`` env (keyword arguments: those of ``AtariEnv``)."""
    return AtariEnv(task, seed, obs=obs, size=size, action_repeat=action_repeat, **kwargs)


def resize(frame: np.ndarray, height: int, width: int) -> np.ndarray:
    """A (210, 160, 3) uint8 screen resized to (height, width, 3) with pillow's bilinear filter."""
    from PIL import Image

    if frame.shape[:2] == (height, width):
        return frame
    return np.asarray(Image.fromarray(frame).resize((width, height), Image.BILINEAR))


class AtariEnv:
    r"""One Atari game of the Atari 100k benchmark (ale-py), in the observation format of ``envs``.

    ``step`` applies the one-hot action for ``action_repeat`` frames and sums their rewards;
    the image is the pixel-wise maximum of the screens after the last two of those frames
    (Atari games draw some objects on alternate frames), resized to ``size``. At game over
    within the repeat the final screen is taken too, max-pooled with the screen taken before it.

    Seeding: one numpy Generator from ``seed`` draws the emulator's seed (first) and then, at
    each reset, the number of no-op frames (uniform in 0..``noops``); the same seed and actions
    give the same images and rewards.

    ``is_last`` at game over (``is_terminal`` too) or after ``time_limit // action_repeat`` agent
    steps (``is_terminal`` False there). Lives are not signalled.
    """

    discrete = True
    flags = FLAGS
    log_keys = ()

    def __init__(self, task: str, seed: int = 0, obs: str = "pixels", size=(64, 64),
                 action_repeat: int = ACTION_REPEAT, time_limit: int = TIME_LIMIT, noops: int = NOOP_MAX):
        """Create the game.

        Args:
            task: ``atari_<game>``, a name of ``TASK_NAMES``.
            seed: seed of the env's generator (the emulator's seed and the no-op counts).
            obs: "pixels" only (Atari has no state vector).
            size: (height, width) of the image.
            action_repeat: frames per agent step.
            time_limit: frames per episode; an episode ends after ``time_limit // action_repeat``
                agent steps.
            noops: the most no-op frames played after a reset (0: none).
        """
        check_obs_args(obs, action_repeat)
        if obs != "pixels":
            raise ValueError(f"Atari has image observations only: obs must be 'pixels', got {obs!r}")
        if task not in TASK_NAMES:
            raise ValueError(f"unknown Atari task {task!r}; the tasks are {PREFIX}<game> for the "
                             f"26 games of suites/atari.py")
        if int(time_limit) != time_limit or time_limit < action_repeat:
            raise ValueError(f"time_limit must be an int of at least action_repeat={action_repeat} "
                             f"frames, got {time_limit!r}")
        if int(noops) != noops or noops < 0:
            raise ValueError(f"noops must be a non-negative int, got {noops!r}")
        import ale_py
        import ale_py.roms

        self.game = task[len(PREFIX):]
        self._height, self._width = check_size(size)
        self._repeat = int(action_repeat)
        self._max_steps = int(time_limit) // self._repeat
        self._noops = int(noops)
        self._rng = np.random.default_rng(seed)
        ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)  # static: no banner on stderr
        self._ale = ale_py.ALEInterface()
        self._ale.setInt("random_seed", int(self._rng.integers(0, 2**31)))  # before loadROM
        self._ale.setFloat("repeat_action_probability", 0.0)  # no sticky actions
        self._ale.loadROM(ale_py.roms.get_rom_path(self.game))
        self._actions = list(self._ale.getMinimalActionSet())
        self._noop = ale_py.Action.NOOP
        self.action_dim = len(self._actions)
        self.obs_space = {"image": ((self._height, self._width, 3), np.dtype(np.uint8))}
        screen = self._ale.getScreenDims()  # (210, 160)
        self._screens = [np.zeros((*screen, 3), np.uint8) for _ in range(POOLING)]  # newest first
        self._steps = 0
        self.noop_count = 0  # no-op frames played after the last reset
        self._done = True

    # ------------------------------------------------------------------ screens
    def _grab(self) -> None:
        """Take the current screen as the newest of the pooled screens (reusing the buffers)."""
        self._screens.insert(0, self._screens.pop())
        self._ale.getScreenRGB(self._screens[0])

    def _render(self) -> np.ndarray:
        """The observation image: the pooled screens' maximum, resized (tools/bench.py times it)."""
        return resize(np.maximum(self._screens[0], self._screens[1]), self._height, self._width)

    def render(self, size: int | None = None) -> np.ndarray:
        """The current screen at ``size`` × ``size`` (default: the observation's H × W), no pooling."""
        if self._ale is None:
            raise RuntimeError("the env is closed")
        height, width = (self._height, self._width) if size is None else (int(size), int(size))
        return resize(self._ale.getScreenRGB(), height, width)

    # ------------------------------------------------------------------ episodes
    def _observation(self, reward: float, is_first: bool, is_last: bool, is_terminal: bool) -> dict:
        return {"image": self._render(), "reward": np.float32(reward), "is_first": is_first,
                "is_last": is_last, "is_terminal": is_terminal}

    def reset(self) -> dict:
        """Start a game, play 0..noops no-op frames, return the first observation."""
        if self._ale is None:
            raise RuntimeError("the env is closed")
        self._ale.reset_game()
        self.noop_count = int(self._rng.integers(self._noops + 1)) if self._noops else 0
        for _ in range(self.noop_count):
            self._ale.act(self._noop)
            if self._ale.game_over():
                self._ale.reset_game()
        self._grab()
        self._screens[1:] = [self._screens[0].copy() for _ in self._screens[1:]]  # all the first screen
        self._steps = 0
        self._done = False
        return self._observation(0.0, True, False, False)

    def step(self, action) -> dict:
        """Play the one-hot ``action`` for ``action_repeat`` frames; see the class docstring."""
        if self._done:
            raise RuntimeError("episode is over (or not started): call reset() before step()")
        index = check_onehot(action, self.action_dim)
        reward, game_over = 0.0, False
        for frame in range(self._repeat):
            reward += self._ale.act(self._actions[index])
            game_over = self._ale.game_over()
            if frame >= self._repeat - POOLING or game_over:
                self._grab()
            if game_over:
                break
        self._steps += 1
        self._done = game_over or self._steps >= self._max_steps
        return self._observation(reward, False, self._done, game_over)

    def close(self) -> None:
        """Release the emulator; safe to call twice."""
        self._ale = None
        self._done = True
