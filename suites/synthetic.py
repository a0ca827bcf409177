r"""``synthetic_dot`` and ``synthetic_dot_discrete``: tiny numpy-only pixel tasks for fast
end-to-end tests of the agent (continuous and discrete actions).

Not a benchmark of the paper; it follows the observation format of ``envs`` so the agent, the
replay and the training loop can be tested in seconds without MuJoCo.
"""

from __future__ import annotations

import math

import numpy as np

from suites import FLAGS, check_action, check_obs_args, check_onehot, check_size


class SyntheticDot:
    r"""A red dot steered to a green target at the image centre; numpy only, for fast tests.

    Dynamics per frame: p ← clip(p + 0.1·clip(a, −1, 1), −1, 1), p ∈ [−1, 1]²; the episode
    starts with p ~ U([−1, 1]²) from the seeded generator and lasts ``episode_frames`` frames.
    Per-frame reward r = −‖p‖₂ / √2 ∈ [−1, 0], summed over the action repeat.

    Observations: ``image`` (H, W, 3) uint8 — black background, green disc (radius ≈ 4 px at
    64×64) at the centre, red disc for the agent drawn on top — or ``state`` = p (2,) float32;
    ``log_on_target``: the agent steps of the episode so far that ended with ‖p‖ ≤ the disc radius.
    """

    action_dim = 2
    discrete = False
    flags = FLAGS
    log_keys = ("log_on_target",)  # agent steps of this episode that ended on the target disc
    step_size = 0.1

    def __init__(self, seed: int = 0, obs: str = "pixels", size=(64, 64), action_repeat: int = 2,
                 episode_frames: int = 100):
        """Create the task.

        Args:
            seed: seed of the numpy Generator that draws the start positions.
            obs: "pixels" or "state".
            size: (height, width) of the image.
            action_repeat: frames per agent step.
            episode_frames: frames per episode (100 → 50 agent steps at repeat 2).
        """
        check_obs_args(obs, action_repeat)
        self._height, self._width = check_size(size)
        self._obs = obs
        self._repeat = int(action_repeat)
        self._max_steps = max(1, int(episode_frames) // self._repeat)
        self._rng = np.random.default_rng(seed)
        self._position = np.zeros(2)
        self._steps = 0
        self._on_target = 0
        self._done = True
        self._radius = 0.125  # disc radius in [-1, 1] units: 4 px at 64×64, scales with size
        if obs == "pixels":
            self.obs_space = {"image": ((self._height, self._width, 3), np.dtype(np.uint8))}
        else:
            self.obs_space = {"state": ((2,), np.dtype(np.float32))}

    def render(self, size: int | None = None) -> np.ndarray:
        """Draw the scene at ``size`` × ``size`` (default: the observation's H × W); (H, W, 3) uint8.

        Black background, the green target disc at the centre, the red agent disc on top.
        """
        height, width = (self._height, self._width) if size is None else (size, size)
        x = (np.arange(width) + 0.5) / width * 2 - 1  # pixel centres in [-1, 1], x right
        y = 1 - (np.arange(height) + 0.5) / height * 2  # y up
        image = np.zeros((height, width, 3), np.uint8)
        image[x[None, :] ** 2 + y[:, None] ** 2 <= self._radius ** 2] = (0, 255, 0)
        px, py = self._position
        image[(x[None, :] - px) ** 2 + (y[:, None] - py) ** 2 <= self._radius ** 2] = (255, 0, 0)
        return image

    def _render(self) -> np.ndarray:
        """The observation image (every env's observation render has this name; tools/bench.py times it)."""
        return self.render()

    def _observation(self, reward: float, is_first: bool, is_last: bool) -> dict:
        """Assemble the observation dict."""
        out = {}
        if self._obs == "pixels":
            out["image"] = self._render()
        else:
            out["state"] = self._position.astype(np.float32)
        out.update(reward=np.float32(reward), is_first=is_first, is_last=is_last,
                   is_terminal=False, log_on_target=np.float32(self._on_target))
        return out

    def reset(self) -> dict:
        """Start an episode at a uniformly random position; returns the first observation."""
        self._position = self._rng.uniform(-1.0, 1.0, size=2)
        self._steps = self._on_target = 0
        self._done = False
        return self._observation(0.0, True, False)

    def step(self, action) -> dict:
        """Apply the (clipped) action for ``action_repeat`` frames and return the observation."""
        if self._done:
            raise RuntimeError("episode is over (or not started): call reset() before step()")
        velocity = self._velocity(action)
        reward = 0.0
        for _ in range(self._repeat):
            self._position = np.clip(self._position + self.step_size * velocity, -1.0, 1.0)
            reward += -float(np.linalg.norm(self._position)) / math.sqrt(2.0)
        self._steps += 1
        self._on_target += int(np.linalg.norm(self._position) <= self._radius)
        self._done = self._steps >= self._max_steps
        return self._observation(reward, False, self._done)

    def _velocity(self, action) -> np.ndarray:
        """The action clipped to [−1, 1]²: the dot's velocity per frame in step_size units."""
        return np.clip(check_action(action, self.action_dim), -1.0, 1.0)

    def close(self) -> None:
        """Nothing to release."""



class SyntheticDotDiscrete(SyntheticDot):
    r"""``synthetic_dot_discrete``: the same task with five discrete actions, a one-hot (5,):
    stay, right, left, up, down (the dot moves step_size per frame along one axis); for the
    discrete-action agent's end-to-end tests."""

    action_dim = 5
    discrete = True
    MOVES = np.array([(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)], dtype=np.float64)

    def _velocity(self, action) -> np.ndarray:
        return self.MOVES[check_onehot(action, self.action_dim)]
