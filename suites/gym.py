r"""Any gymnasium env as a task, in the observation format of ``envs``: ``gym:<EnvId>``, or
``gym:<module>:<EnvId>`` to import ``<module>`` (the one whose import registers the env) first.
docs/own_env.md shows how to bring an env of your own.

Observations: a Box (H, W, 3) uint8 is an image, ``image`` at the run's size; any other Box is
``state``, flattened, float32, and a Discrete observation its one-hot; a Dict gives ``image``
from its one image entry and ``state`` from its other entries concatenated in sorted key order.
``obs="pixels"`` on an env without an image gives its ``rgb_array`` render as ``image``, alone
as DMC from pixels (a Dict's vector entries stay ``state``); ``obs="state"`` gives ``state``
alone. Images are resized by area averaging (pillow's box filter): each output pixel is the
mean of the source pixels it covers, for an integer factor exactly the block mean, so a large
render shrinks without aliasing into a frame anyone can recompute with numpy (pillow's bilinear
filter, Atari's, averages too but with triangular weights reaching into the neighbours).
gymnasium's MuJoCo envs render at the run's size directly (their ``width`` and ``height``).

Actions: a Box with finite bounds takes a ∈ [−1, 1]^A, clipped to [−1, 1] and mapped to
low + (a + 1)/2 · (high − low); a Discrete(n) takes a one-hot of shape (n,) (``discrete``,
``action_dim`` n; index i is the env's action start + i).

Episodes: ``terminated`` sets ``is_terminal`` and ``is_last``, ``truncated`` (gymnasium's
TimeLimit, from the registered ``max_episode_steps``) ``is_last`` only; the action repeat sums
rewards and stops at the episode's end; the seed goes to the first ``reset`` only, later resets
continue the env's own generator, as gymnasium intends.

Unknown ids, a missing module and spaces the format cannot hold (Tuple, MultiDiscrete,
MultiBinary, a Box action with infinite bounds, ...) are one-line ``ValueError``s. An env is
built from its name alone, so it builds alike in ``VectorEnv``'s worker processes: an env that
a module registers must be named ``gym:<module>:<EnvId>`` for the workers to import it.
"""

from __future__ import annotations

import difflib
import importlib

import numpy as np

from suites import FLAGS, check_action, check_obs_args, check_onehot, check_size, rendering

PREFIX = "gym:"
LISTING = ("Any gymnasium env also works as gym:<EnvId> (e.g. gym:CartPole-v1), or as "
           "gym:<module>:<EnvId> to import the module that registers it first (docs/own_env.md).")


def is_name(task) -> bool:
    """Whether ``task`` names a gymnasium env (starts with ``gym:``)."""
    return isinstance(task, str) and task.startswith(PREFIX)


def parse_name(task: str) -> tuple[str | None, str]:
    """(None, EnvId) of ``gym:<EnvId>``, (module, EnvId) of ``gym:<module>:<EnvId>``; else ValueError."""
    parts = task[len(PREFIX):].split(":") if is_name(task) else []
    if len(parts) not in (1, 2) or not all(part.strip() == part and part for part in parts):
        raise ValueError(f"a gymnasium task is gym:<EnvId> or gym:<module>:<EnvId>, got {task!r}")
    return (None, parts[0]) if len(parts) == 1 else (parts[0], parts[1])


def check_name(task: str):
    """The registered ``EnvSpec`` of ``task``, its module imported first; a one-line ValueError for
    a malformed name, a module that is not installed or an unknown id (with gymnasium's close matches)."""
    module, env_id = parse_name(task)
    import gymnasium

    if module is not None:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            missing = exc.name or module
            via = "" if missing == module else f" (imported by {module!r})"
            own = "" if via else (f", or for a module of your own put the folder that holds {missing}.py on the "
                                  f"path (PYTHONPATH=path/to/folder python train.py ...)")
            raise ValueError(f"{task}: module {missing!r}{via} is not installed: install the "
                             f"package that provides {missing!r}{own}") from None
    spec = gymnasium.registry.get(env_id)
    if spec is None:
        close = difflib.get_close_matches(env_id, list(gymnasium.registry), n=3, cutoff=0.6)
        hint = f"did you mean {', '.join(PREFIX + name for name in close)}? " if close else ""
        where = f"{module!r} registers no such env" if module else \
            "an env of your own is gym:<module>:<EnvId>, the module that registers it"
        raise ValueError(f"unknown gymnasium env {env_id!r}; {hint}({where}; "
                         "gymnasium.pprint_registry() lists the registered ones)")
    return spec


def hint(task: str) -> str:
    """``"did you mean gym:<task>? "`` when a task name without the prefix is a gymnasium id or
    reads as ``<module>:<EnvId>``, else "" (for the unknown-task error of ``envs.check_task``)."""
    import gymnasium

    if task in gymnasium.registry:
        return f"did you mean {PREFIX}{task}? "
    if task.count(":") == 1 and all(task.split(":")):  # <module>:<EnvId>, the prefix left out
        return f"did you mean {PREFIX}{task} (gym:<module>:<EnvId>)? "
    return ""


def make(task: str, seed: int, obs: str = "pixels", size=(64, 64), action_repeat: int = 2,
         **kwargs) -> "GymEnv":
    """Build the env of ``gym:[<module>:]<EnvId>`` (keyword arguments: those of ``GymEnv``)."""
    return GymEnv(task, seed, obs=obs, size=size, action_repeat=action_repeat, **kwargs)


def resize(frame: np.ndarray, height: int, width: int) -> np.ndarray:
    """An (h, w, 3) uint8 frame at (height, width) with pillow's box filter (area averaging)."""
    from PIL import Image

    frame = np.ascontiguousarray(frame, dtype=np.uint8)
    if frame.shape[:2] == (height, width):
        return frame
    return np.asarray(Image.fromarray(frame).resize((width, height), Image.BOX))


def _vector_size(space, where: str) -> int:
    """Size of ``space`` as part of ``state`` (Box: flattened; Discrete: its one-hot), or raise."""
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        return int(space.n)
    if isinstance(space, spaces.Box) and len(space.shape) != 3:
        return int(np.prod(space.shape, dtype=np.int64))
    shape = f" of shape {space.shape} and dtype {space.dtype}" if isinstance(space, spaces.Box) else ""
    raise ValueError(f"{where}: observation space {type(space).__name__}{shape} is not supported "
                     "(images are (H, W, 3) uint8 Boxes, vectors other Boxes or Discrete, and a Dict holds these; "
                     "docs/own_env.md shows a wrapper that turns a Tuple into a Dict)")


class GymEnv:
    r"""A gymnasium env in the observation-dict format of ``envs`` (see the module docstring).

    ``gymnasium.make(EnvId, render_mode="rgb_array")`` when the env can render so (``render``
    draws videos with it), MuJoCo envs at the run's (H, W); ``obs_space``, ``action_dim`` and
    ``discrete`` come from the env's spaces. ``log_keys``: the names an env lists in its
    ``metadata["log_keys"]`` (each ``log_<name>``), read from each step's ``info`` (0 where absent).
    """

    flags = FLAGS

    def __init__(self, task: str, seed: int = 0, obs: str = "pixels", size=(64, 64),
                 action_repeat: int = 2, time_limit: int | None = None, fast_render: bool = False,
                 shadow_size: int = 0):
        """Make the env.

        Args:
            task: ``gym:<EnvId>`` or ``gym:<module>:<EnvId>``.
            seed: passed to the first ``reset`` only.
            obs: "pixels" (``image``) or "state" (``state``); see the module docstring.
            size: (height, width) of ``image``.
            action_repeat: env steps per agent step.
            time_limit: env steps per episode (gymnasium's TimeLimit); None: the registered one.
            fast_render: MuJoCo envs only: no shadows, multisampling or reflections (faster).
            shadow_size: MuJoCo envs only: texels per side of the shadow map (0: the model's own).
        """
        check_obs_args(obs, action_repeat)
        self._height, self._width = check_size(size)
        if time_limit is not None and (int(time_limit) != time_limit or time_limit < 1):
            raise ValueError(f"time_limit must be a positive int or None, got {time_limit!r}")
        spec = check_name(task)
        self.task, self._obs, self._repeat, self._seed = task, obs, int(action_repeat), int(seed)
        rendering.select_backend()  # before gymnasium's MuJoCo envs import MuJoCo
        import gymnasium
        from gymnasium.envs.registration import load_env_creator

        creator = spec.entry_point if callable(spec.entry_point) else load_env_creator(spec.entry_point)
        self._mujoco = any(base.__name__ == "MujocoEnv" for base in getattr(creator, "__mro__", ()))
        modes = getattr(creator, "metadata", {}).get("render_modes", []) or []
        options = {"render_mode": "rgb_array"} if "rgb_array" in modes else {}
        if options and self._mujoco:
            options.update(width=self._width, height=self._height)
        if time_limit is not None:
            options["max_episode_steps"] = int(time_limit)
        self._env = gymnasium.make(spec.id, **options)
        self._can_render = bool(options.get("render_mode"))
        if fast_render and self._mujoco:  # before the first render creates the GL context
            rendering.apply_fast_render(self._env.unwrapped.model)
        if self._mujoco:
            rendering.set_shadow_size(self._env.unwrapped.model, shadow_size)
        self._rendered_once, self._done, self._first_reset, self._closed = False, True, True, False
        try:
            self._layout(self._env.observation_space, self._env.action_space)
            self.log_keys = tuple(self._env.unwrapped.metadata.get("log_keys", ()))
            bad = [key for key in self.log_keys if not (isinstance(key, str) and key.startswith("log_"))]
            if bad:
                raise ValueError(f"{task}: metadata['log_keys'] must name keys log_<name>, got {bad[0]!r}")
        except ValueError:
            self.close()
            raise

    # ------------------------------------------------------------------ spaces
    def _layout(self, observation_space, action_space) -> None:
        """Decide where ``image`` and ``state`` come from, and how actions map, or raise."""
        from gymnasium import spaces

        where = self.task
        entries = (dict(observation_space.spaces) if isinstance(observation_space, spaces.Dict)
                   else {None: observation_space})
        images = sorted(key for key, space in entries.items() if isinstance(space, spaces.Box)
                        and len(space.shape) == 3 and space.shape[-1] == 3 and space.dtype == np.uint8)
        if len(images) > 1:
            raise ValueError(f"{where}: a Dict observation with {len(images)} images ({', '.join(images)}) "
                             "is not supported (one (H, W, 3) uint8 entry at most)")
        vectors = sorted((key for key in entries if key not in images), key=lambda key: "" if key is None else key)
        # (key, start of a Discrete's one-hot or None for a Box, size in state)
        self._vectors = [(key, int(entries[key].start) if isinstance(entries[key], spaces.Discrete) else None,
                          _vector_size(entries[key], where)) for key in vectors]
        self._image_key = images[0] if images else None
        self._image_from = None  # where image comes from: "obs" (the observation), "render", or None
        if self._obs == "pixels":
            if images:
                self._image_from = "obs"
            elif not self._can_render:
                raise ValueError(f"{where} has no image observation and cannot render rgb_array frames: use --obs state")
            else:
                self._image_from = "render"
                if self._image_key is None and None in entries:
                    self._vectors = []  # a plain vector env from pixels: the image alone, as DMC
        elif not self._vectors:
            raise ValueError(f"{where} has image observations only: use --obs pixels")
        self.obs_space = {}
        if self._image_from:
            self.obs_space["image"] = ((self._height, self._width, 3), np.dtype(np.uint8))
        if self._vectors:
            self.obs_space["state"] = ((sum(n for *_, n in self._vectors),), np.dtype(np.float32))
        if isinstance(action_space, spaces.Discrete):
            self.discrete, self.action_dim, self._start = True, int(action_space.n), int(action_space.start)
        elif isinstance(action_space, spaces.Box):
            low, high = (np.asarray(bound, np.float64) for bound in (action_space.low, action_space.high))
            if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
                raise ValueError(f"{where}: a Box action space with infinite bounds cannot be rescaled "
                                 f"from [-1, 1] (low {low.tolist()}, high {high.tolist()})")
            self.discrete, self.action_dim = False, int(low.size)
            self._low, self._high, self._action_space = low.reshape(-1), high.reshape(-1), action_space
        else:
            raise ValueError(f"{where}: action space {type(action_space).__name__} is not supported "
                             "(a Box with finite bounds or a Discrete)")

    # ------------------------------------------------------------------ observations
    def _render(self) -> np.ndarray:
        """The env's ``rgb_array`` frame (tools/bench.py times every env's ``_render``)."""
        from gymnasium.error import DependencyNotInstalled
        if not self._can_render:
            raise RuntimeError(f"{self.task} cannot render rgb_array frames")
        if self._mujoco and not self._rendered_once:
            rendering.check_renderer()
        try:
            frame = self._env.render()
        except (ImportError, DependencyNotInstalled) as exc:  # e.g. classic control's pygame
            raise ImportError(f"{self.task} renders with a package that is not installed: "
                              f"{(str(exc).strip().splitlines() or [type(exc).__name__])[0]}") from None
        except Exception as exc:
            if self._mujoco and not self._rendered_once:  # backend failures surface at the first render
                raise rendering.render_error(exc) from exc
            raise
        if not self._rendered_once and self._mujoco:
            rendering.close_at_exit(self)  # free the context before MuJoCo ends EGL at exit
        self._rendered_once = True
        return np.asarray(frame)

    def render(self, size: int | None = None) -> np.ndarray:
        """The env's current frame at ``size`` × ``size`` (default: the observation's H × W)."""
        height, width = (self._height, self._width) if size is None else (int(size), int(size))
        return resize(self._render(), height, width)

    def _observation(self, raw, info, reward: float, is_first: bool, is_last: bool, is_terminal: bool) -> dict:
        """Assemble the observation dict from the env's observation and info."""
        out = {}
        if self._image_from == "obs":
            frame = raw if self._image_key is None else raw[self._image_key]
            out["image"] = resize(np.asarray(frame), self._height, self._width)
        elif self._image_from == "render":
            out["image"] = self.render()
        if self._vectors:
            parts = []
            for key, start, n in self._vectors:
                value = raw if key is None else raw[key]
                if start is not None:  # a Discrete observation: its one-hot
                    value = np.eye(n, dtype=np.float32)[int(value) - start]
                parts.append(np.asarray(value, np.float32).reshape(-1))
            out["state"] = np.concatenate(parts)
        out.update(reward=np.float32(reward), is_first=is_first, is_last=is_last, is_terminal=is_terminal)
        out.update({key: np.float32(info.get(key, 0.0)) for key in self.log_keys})
        return out

    # ------------------------------------------------------------------ episodes
    def reset(self) -> dict:
        """Start an episode (the seed on the first reset only); returns the first observation."""
        if self._closed:
            raise RuntimeError("the env is closed")
        raw, info = self._env.reset(seed=self._seed) if self._first_reset else self._env.reset()
        self._first_reset, self._done = False, False
        return self._observation(raw, info, 0.0, True, False, False)

    def step(self, action) -> dict:
        """Apply ``action`` (in [−1, 1], or one-hot) for ``action_repeat`` env steps."""
        if self._done:
            raise RuntimeError("episode is over (or not started): call reset() before step()")
        if self.discrete:
            env_action = self._start + check_onehot(action, self.action_dim)
        else:
            unit = np.clip(check_action(action, self.action_dim), -1.0, 1.0)
            scaled = self._low + (unit + 1.0) * 0.5 * (self._high - self._low)
            env_action = scaled.reshape(self._action_space.shape).astype(self._action_space.dtype)
        reward, terminated, truncated = 0.0, False, False
        for _ in range(self._repeat):
            raw, step_reward, terminated, truncated, info = self._env.step(env_action)
            reward += float(step_reward)
            if terminated or truncated:
                break
        self._done = bool(terminated or truncated)
        return self._observation(raw, info, reward, False, self._done, bool(terminated))

    def close(self) -> None:
        """Close the env (its renderer and GL context); safe to call twice."""
        if not self._closed:
            self._closed = self._done = True
            self._env.close()
