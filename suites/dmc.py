r"""DeepMind Control (paper §4) in the observation-dict format of ``envs``: any dm_control
suite task from pixels or state, and the same physics for DMC-Subtle's edited models
(``suites/dmc_subtle.py``) and the Distracting Control Suite's distracted ones
(``suites/distracting.py``). ``envs.make_env`` builds ``DMCEnv`` for these tasks.
"""

from __future__ import annotations

import difflib

import numpy as np

from suites import rendering
from suites import FLAGS, check_action, check_obs_args, check_size, import_suite, patch_dm_control_numpy
from suites import distracting
from suites.dmc_subtle import SUBTLE_TASKS, load_subtle


def suite_tasks() -> list[tuple[str, str]]:
    """Return dm_control's (domain, task) pairs, or [] when dm_control is not installed."""
    try:
        return list(import_suite("dm_control.suite", "dm-control").ALL_TASKS)
    except ImportError:
        return []


def parse_name(name: str) -> tuple[str, str] | None:
    """Split ``domain_task`` with dm_control's own task list (``ball_in_cup_catch`` ->
    ``('ball_in_cup', 'catch')``, ``finger_turn_hard`` -> ``('finger', 'turn_hard')``);
    None when the name is not a dm_control suite task."""
    return next(((d, t) for d, t in suite_tasks() if name == f"{d}_{t}"), None)


def unknown_task(name: str) -> ValueError:
    """The one-line error for a name that is no dm_control suite task, with the closest ones."""
    close = difflib.get_close_matches(name, [f"{d}_{t}" for d, t in suite_tasks()], n=3, cutoff=0.5)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    return ValueError(f"{name!r} is not a dm_control suite task (<domain>_<task>){hint}")


CAMERAS = {"quadruped": 2, "fish": 3}  # the camera of these domains; camera 0 of the others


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
                 distraction: distracting.Distraction | None = None, shadow_size: int = 0):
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
            shadow_size: texels per side of MuJoCo's shadow map (0: the task's own, 2048).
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
            name = task[len(distracting.PREFIX):] if distracted else task
            parsed = parse_name(name)
            if parsed is None:
                raise unknown_task(name)
            domain, task_name = parsed
            if distracted:  # the same task through the Distracting Control Suite's package
                self._env = distracting.load(domain, task_name, seed,
                                             distraction or distracting.Distraction(),
                                             camera=CAMERAS.get(domain, 0))
            else:
                self._env = suite.load(domain, task_name, task_kwargs={"random": seed})
        if fast_render:
            rendering.apply_fast_render(self._env.physics.model)
        rendering.set_shadow_size(self._env.physics.model, shadow_size)
        self.task = task
        self._camera = CAMERAS.get(domain, 0)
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
