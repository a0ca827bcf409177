r"""Meta-World MT1 (paper §4): 50 manipulation tasks, metric the success rate.

Built as in the paper's runs, with metaworld 3.0.0 (later releases changed some rewards, e.g.
button-press-topdown-wall's gripper term 1 − obs[3] became max(obs[3], 0) in 3.1).
"""

from __future__ import annotations

import importlib.metadata
import warnings

import numpy as np

from suites import rendering
from suites import FLAGS, check_action, check_obs_args, check_size, import_suite

PAPER_VERSION = "3.0.0"  # the metaworld release of the paper's runs
METAWORLD_NAMES = [  # the 50 Meta-World MT1 tasks of the paper's runs
    "assembly", "basketball", "bin-picking", "box-close", "button-press-topdown",
    "button-press-topdown-wall", "button-press", "button-press-wall", "coffee-button",
    "coffee-pull", "coffee-push", "dial-turn", "disassemble", "door-close", "door-lock",
    "door-open", "door-unlock", "hand-insert", "drawer-close", "drawer-open", "faucet-open",
    "faucet-close", "hammer", "handle-press-side", "handle-press", "handle-pull-side",
    "handle-pull", "lever-pull", "pick-place-wall", "pick-out-of-hole", "pick-place",
    "plate-slide", "plate-slide-side", "plate-slide-back", "plate-slide-back-side",
    "peg-insert-side", "peg-unplug-side", "soccer", "stick-push", "stick-pull", "push",
    "push-wall", "push-back", "reach", "reach-wall", "shelf-place", "sweep-into", "sweep",
    "window-open", "window-close",
]


def _warn_on_other_version() -> None:
    """Warn once when the installed metaworld is not the paper's version (rewards differ)."""
    try:
        version = importlib.metadata.version("metaworld")
    except importlib.metadata.PackageNotFoundError:
        return
    if version != PAPER_VERSION:
        warnings.warn(f"metaworld {version} is installed; the paper's runs used "
                      f"{PAPER_VERSION}, and some rewards differ: pip install "
                      f"metaworld=={PAPER_VERSION}", stacklevel=3)


class MetaWorldEnv:
    r"""A Meta-World MT1 task ("<name>-v3") in the observation-dict format of ``envs``.

    ``metaworld.MT1(name, seed=seed)``; the env is its train class with
    ``render_mode="rgb_array"`` and camera "corner2", set to the first train task; the rand-vec
    freeze flag is switched off so object and goal positions are re-randomised at every reset
    (drawn from the env's own generator seeded with ``seed``, so runs are reproducible); the
    corner2 camera is moved to (0.75, 0.075, 0.7) and frames are flipped vertically (upright);
    rewards are summed over the action repeat and ``success`` is True if the env's success
    flag was set on any sub-step. The native 500-sub-step limit gives is_last after
    ⌊500 / action_repeat⌋ agent steps (truncation); is_terminal = terminated (always False:
    success does not terminate).
    """

    action_dim = 4
    flags = FLAGS + ("success",)
    discrete = False
    log_keys = ()

    def __init__(self, task: str, seed: int = 0, obs: str = "pixels", size=(64, 64),
                 action_repeat: int = 2, fast_render: bool = False, shadow_size: int = 0):
        """Build the MT1 env.

        Args:
            task: ``mw_<name>``, e.g. ``mw_button-press-topdown``.
            seed: seed of the MT1 task sampling and of the reset randomisation.
            obs: "pixels" (``image``) or "state" (``state``: the 39-d vector, float32).
            size: (height, width) of the image.
            action_repeat: env steps per agent step.
            fast_render: switch off shadows, multisampling and reflections (changes images).
            shadow_size: texels per side of MuJoCo's shadow map (0: the model's own).
        """
        check_obs_args(obs, action_repeat)
        self._height, self._width = check_size(size)
        if not task.startswith("mw_") or task[3:] not in METAWORLD_NAMES:
            raise ValueError(f"{task!r} is not a Meta-World MT1 task (mw_<name>); run "
                             "`python train.py --list-tasks` for the full list")
        metaworld = import_suite("metaworld", f"metaworld=={PAPER_VERSION}")
        _warn_on_other_version()

        env_name = f"{task[3:]}-v3"
        benchmark = metaworld.MT1(env_name, seed=seed)
        env = benchmark.train_classes[env_name](render_mode="rgb_array", camera_name="corner2",
                                                width=self._width, height=self._height)
        env.set_task(benchmark.train_tasks[0])
        env._freeze_rand_vec = False  # re-randomise object/goal positions at every reset
        env.seeded_rand_vec = True  # ... from env.np_random (seeded below), not global np.random
        env.seed(seed)
        env.model.cam_pos[env.model.camera("corner2").id] = (0.75, 0.075, 0.7)
        if fast_render:
            rendering.apply_fast_render(env.model)
        rendering.set_shadow_size(env.model, shadow_size)
        self._env = env
        self.task = task
        self._obs = obs
        self._repeat = int(action_repeat)
        self._max_steps = max(1, int(env.max_path_length) // self._repeat)
        if obs == "pixels":
            self.obs_space = {"image": ((self._height, self._width, 3), np.dtype(np.uint8))}
        else:
            self.obs_space = {"state": ((int(env.observation_space.shape[0]),),
                                        np.dtype(np.float32))}
        self._rendered_once = False
        self._views = {}  # size → mujoco.Renderer of render(size), built at its first call
        self._closed = False
        self._steps = 0
        self._done = True

    def _render(self) -> np.ndarray:
        """Render corner2 and flip rows so the image is upright (table at the bottom)."""
        if not self._rendered_once:
            rendering.check_renderer()
            try:
                image = self._env.render()
            except Exception as exc:  # backend failures surface here, at the first render
                raise rendering.render_error(exc) from exc
            self._rendered_once = True
            rendering.close_at_exit(self)  # free the context before MuJoCo ends EGL at exit
        else:
            image = self._env.render()
        return np.ascontiguousarray(image[::-1])

    def render(self, size: int = 256) -> np.ndarray:
        """The current state seen by corner2 at ``size`` × ``size``, upright (for videos)."""
        import mujoco
        if size not in self._views:
            try:
                self._views[size] = mujoco.Renderer(self._env.model, size, size)
            except Exception as exc:
                raise rendering.render_error(exc) from exc
        view = self._views[size]
        view.update_scene(self._env.data, camera="corner2")
        return np.ascontiguousarray(view.render()[::-1])

    def _observation(self, state, reward: float, is_first: bool, is_last: bool,
                     is_terminal: bool, success: bool) -> dict:
        """Assemble the observation dict."""
        out = {}
        if self._obs == "pixels":
            out["image"] = self._render()
        else:
            out["state"] = np.asarray(state, np.float32)
        self._done = is_last
        out.update(reward=np.float32(reward), is_first=is_first, is_last=is_last,
                   is_terminal=is_terminal, success=success)
        return out

    def reset(self) -> dict:
        """Start a new episode with freshly randomised object and goal positions."""
        self._steps = 0
        state, _ = self._env.reset()
        return self._observation(state, 0.0, True, False, False, False)

    def step(self, action) -> dict:
        """Apply an action in [−1, 1]⁴ for ``action_repeat`` env steps, summing the rewards."""
        if self._done:
            raise RuntimeError("episode is over (or not started): call reset() before step()")
        action = check_action(action, self.action_dim).astype(np.float32)
        reward, success, terminated, truncated = 0.0, False, False, False
        for _ in range(self._repeat):
            state, sub_reward, terminated, truncated, info = self._env.step(action)
            reward += float(sub_reward)
            success = success or bool(info.get("success", 0.0))
            if terminated or truncated:
                break
        self._steps += 1
        is_last = bool(terminated or truncated or self._steps >= self._max_steps)
        return self._observation(state, reward, False, is_last, bool(terminated), success)

    def close(self) -> None:
        """Release the MuJoCo renderer and its GL context (safe to call twice)."""
        if not self._closed:
            self._closed = True
            for view in self._views.values():
                view.close()
            self._env.close()
