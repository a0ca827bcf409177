"""Benchmark environments of the paper (§4) behind one observation-dict interface.

Suites (SPEC.md §10): DeepMind Control from pixels or state (any dm_control suite task, the paper
uses 20), DMC-Subtle (five DMC tasks whose task-critical object is shrunk), Meta-World MT1 (50
manipulation tasks, metric: success rate) and ``synthetic_dot``, a tiny numpy-only pixel task for
fast end-to-end tests of the agent.

Every environment returns, from ``reset()`` and ``step(action)``, ONE dict of numpy values::

    image        (H, W, 3) uint8      when obs="pixels"
    state        (n,) float32         when obs="state"
    reward       np.float32           summed over the action repeat, 0 at reset
    is_first     bool                 True only on the reset observation
    is_last      bool                 True at the end of the episode (time limit or termination)
    is_terminal  bool                 True only when the task itself terminated (not time limits)
    success      bool                 Meta-World only: success reached on any sub-step of this step

Actions are float arrays of shape (A,) in [-1, 1]. Each env exposes ``obs_space`` (key -> (shape,
dtype) for the image/state keys), ``action_dim`` and ``close()``.

``make_env(task, seed, ...)`` builds one env, ``VectorEnv`` steps several in separate processes
(gymnasium's AsyncVectorEnv, with Dreamer's reset-on-next-step semantics).

Rendering: MuJoCo needs an OpenGL backend. At import, before any MuJoCo library is imported, a
headless backend is chosen when the user has not set ``MUJOCO_GL`` and there is no display: EGL
when it initialises, else OSMesa. dm_control and metaworld are imported lazily, so
``import envs`` is fast and works without them.
"""

from __future__ import annotations

import atexit
import ctypes
import ctypes.util
import difflib
import functools
import math
import os
import weakref

import numpy as np

# --------------------------------------------------------------------------------------------
# Rendering backend (must run before mujoco / dm_control are imported anywhere)
# --------------------------------------------------------------------------------------------

_GL_PACKAGES = {
    "egl": "apt-get install libegl1 libgl1",  # these pull libegl-mesa0 and libgl1-mesa-dri
    "osmesa": "apt-get install libosmesa6",
}


def _egl_works() -> bool:
    """Return True if a headless EGL display can be initialised (cheap ctypes probe, ~30 ms).

    Mirrors what dm_control's EGL backend does: enumerate EGL devices with
    ``eglQueryDevicesEXT`` and initialise a display on one of them; the display is terminated
    again so no GL state is left behind in this process.
    """
    try:
        egl = ctypes.CDLL("libEGL.so.1")
    except OSError:
        return False
    get_proc = egl.eglGetProcAddress
    get_proc.restype = ctypes.c_void_p
    get_proc.argtypes = [ctypes.c_char_p]
    query_ptr = get_proc(b"eglQueryDevicesEXT")
    display_ptr = get_proc(b"eglGetPlatformDisplayEXT")
    if not query_ptr or not display_ptr:
        return False
    query_devices = ctypes.CFUNCTYPE(
        ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_int)
    )(query_ptr)
    get_display = ctypes.CFUNCTYPE(
        ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p)(display_ptr)
    egl.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    egl.eglTerminate.argtypes = [ctypes.c_void_p]
    devices = (ctypes.c_void_p * 16)()
    count = ctypes.c_int(0)
    if not query_devices(16, devices, ctypes.byref(count)):
        return False
    egl_platform_device = 0x313F
    for index in range(count.value):
        display = get_display(egl_platform_device, devices[index], None)
        if display and egl.eglInitialize(display, None, None):
            egl.eglTerminate(display)
            return True
    return False


def _osmesa_works() -> bool:
    """Return True if the OSMesa software rasteriser library can be loaded."""
    name = ctypes.util.find_library("OSMesa") or "libOSMesa.so.8"
    try:
        lib = ctypes.CDLL(name)
    except OSError:
        return False
    return hasattr(lib, "OSMesaCreateContextExt")


def _select_gl_backend() -> str | None:
    """Choose ``MUJOCO_GL`` for this process (and its children) and return an error or None.

    The user's ``MUJOCO_GL`` is kept as is. With a display, MuJoCo's own default (GLFW) is
    kept. Otherwise EGL is used when it initialises, then OSMesa. When neither works, rendering
    is disabled (so state-based tasks still run) and the returned one-line message is raised
    as a RuntimeError at the first render.
    """
    if os.environ.get("MUJOCO_GL"):
        return None
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    if _egl_works():
        os.environ["MUJOCO_GL"] = "egl"
        return None
    if _osmesa_works():
        os.environ["MUJOCO_GL"] = "osmesa"
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
        return None
    os.environ["MUJOCO_GL"] = "disable"
    return (
        "no headless OpenGL backend for MuJoCo rendering: install EGL "
        f"(`{_GL_PACKAGES['egl']}`, used with MUJOCO_GL=egl) or OSMesa "
        f"(`{_GL_PACKAGES['osmesa']}`, MUJOCO_GL=osmesa), or use --obs state"
    )


_GL_ERROR = _select_gl_backend()


def _render_error(exc: BaseException) -> RuntimeError:
    """Turn a failure of the first MuJoCo render into a one-line error naming the packages."""
    backend = os.environ.get("MUJOCO_GL", "")
    hint = _GL_PACKAGES.get(backend, f"{_GL_PACKAGES['egl']} (MUJOCO_GL=egl)")
    first_line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return RuntimeError(
        f"MuJoCo rendering with MUJOCO_GL={backend!r} failed ({first_line}); install the "
        f"OpenGL libraries: `{hint}`"
    )


def _check_renderer() -> None:
    """Raise the one-line RuntimeError chosen at import when no OpenGL backend is usable."""
    if _GL_ERROR is not None:
        raise RuntimeError(_GL_ERROR)


# --------------------------------------------------------------------------------------------
# Task names
# --------------------------------------------------------------------------------------------

_DMC_TASKS = [
    "acrobot_swingup", "ball_in_cup_catch", "cartpole_balance", "cartpole_balance_sparse",
    "cartpole_swingup", "cartpole_swingup_sparse", "cheetah_run", "finger_spin",
    "finger_turn_easy", "finger_turn_hard", "hopper_hop", "hopper_stand", "pendulum_swingup",
    "quadruped_run", "quadruped_walk", "reacher_easy", "reacher_hard", "walker_run",
    "walker_stand", "walker_walk",
]  # SPEC §10.1, the 20 tasks of runs/dmc.sh

_SUBTLE_TASKS = [
    "ball_in_cup_catch_subtle", "cartpole_swingup_subtle", "finger_turn_subtle",
    "point_mass_subtle", "reacher_subtle",
]  # SPEC §10.2

_METAWORLD_NAMES = [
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
]  # SPEC §10.3, the 50 tasks of runs/metaworld.sh

TASKS: dict[str, list[str]] = {
    "dmc": list(_DMC_TASKS),
    "dmc_subtle": list(_SUBTLE_TASKS),
    "metaworld": [f"mw_{name}" for name in _METAWORLD_NAMES],
    "synthetic": ["synthetic_dot"],
}


def list_tasks() -> str:
    """Return a printable listing of the named tasks, one suite per block.

    Any other dm_control suite task (e.g. ``hopper_stand``, ``cartpole_two_poles``) is accepted
    too; the listing says so.
    """
    lines = []
    for suite_name, names in TASKS.items():
        lines.append(f"{suite_name} ({len(names)} tasks):")
        for start in range(0, len(names), 4):
            lines.append("  " + "  ".join(names[start:start + 4]))
    lines.append("Any other dm_control suite task also works as <domain>_<task>, "
                 "e.g. cartpole_two_poles.")
    return "\n".join(lines)


def _dmc_suite_tasks() -> list[tuple[str, str]]:
    """Return dm_control's (domain, task) pairs, or [] when dm_control is not installed."""
    try:
        from dm_control import suite
    except ImportError:
        return []
    return list(suite.ALL_TASKS)


def _parse_dmc_name(name: str) -> tuple[str, str] | None:
    """Split ``domain_task`` using dm_control's own task list (no guessing at underscores).

    >>> _parse_dmc_name("ball_in_cup_catch")   # ('ball_in_cup', 'catch')
    >>> _parse_dmc_name("finger_turn_hard")    # ('finger', 'turn_hard')

    Returns None when the name is not a dm_control suite task.
    """
    for domain, task in _dmc_suite_tasks():
        if name == f"{domain}_{task}":
            return domain, task
    return None


def _all_known_names() -> list[str]:
    """All names that make_env accepts: the listed tasks plus every dm_control suite task."""
    names = [name for group in TASKS.values() for name in group]
    names += [f"{d}_{t}" for d, t in _dmc_suite_tasks() if f"{d}_{t}" not in names]
    return names


def check_task(name: str) -> str:
    """Return the suite of a task name ("dmc", "dmc_subtle", "metaworld", "synthetic").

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
    close = difflib.get_close_matches(name, _all_known_names(), n=3, cutoff=0.5)
    hint = f"did you mean {', '.join(close)}? " if close else ""
    raise ValueError(f"unknown task {name!r}; {hint}run `python train.py --list-tasks` "
                     "for the full list")


# --------------------------------------------------------------------------------------------
# Shared helpers
# --------------------------------------------------------------------------------------------


def _as_action(action, action_dim: int) -> np.ndarray:
    """Convert an action to a float64 array of shape (action_dim,), with a one-line error."""
    array = np.asarray(action, dtype=np.float64)
    if array.shape != (action_dim,):
        raise ValueError(f"action must have shape ({action_dim},), got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError("action contains NaN or inf")
    return array


def _check_size(size) -> tuple[int, int]:
    """Validate ``size`` = (height, width) and return it as a tuple of ints."""
    try:
        height, width = (int(s) for s in size)
        valid = height > 0 and width > 0 and (height, width) == tuple(size)
    except (TypeError, ValueError):
        valid = False
    if not valid:
        raise ValueError(f"size must be (height, width) of positive ints, got {size!r}")
    return height, width


def _check_common(obs: str, action_repeat: int) -> None:
    """Validate the ``obs`` and ``action_repeat`` arguments shared by all envs."""
    if obs not in ("pixels", "state"):
        raise ValueError(f"obs must be 'pixels' or 'state', got {obs!r}")
    if int(action_repeat) != action_repeat or action_repeat < 1:
        raise ValueError(f"action_repeat must be a positive int, got {action_repeat!r}")


# --------------------------------------------------------------------------------------------
# Synthetic pixel task (numpy only)
# --------------------------------------------------------------------------------------------


class SyntheticDot:
    r"""A red dot steered to a green target at the image centre; numpy only, for fast tests.

    Dynamics per frame: p ← clip(p + 0.1·clip(a, −1, 1), −1, 1), p ∈ [−1, 1]²; the episode
    starts with p ~ U([−1, 1]²) from the seeded generator and lasts ``episode_frames`` frames.
    Per-frame reward r = −‖p‖₂ / √2 ∈ [−1, 0], summed over the action repeat.

    Observations: ``image`` (H, W, 3) uint8 — black background, green disc (radius ≈ 4 px at
    64×64) at the centre, red disc for the agent drawn on top — or ``state`` = p (2,) float32.
    """

    action_dim = 2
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
        _check_common(obs, action_repeat)
        self._height, self._width = _check_size(size)
        self._obs = obs
        self._repeat = int(action_repeat)
        self._max_steps = max(1, int(episode_frames) // self._repeat)
        self._rng = np.random.default_rng(seed)
        self._position = np.zeros(2)
        self._steps = 0
        self._done = True
        # Pixel-centre coordinates in the [-1, 1] frame (x right, y up), precomputed once.
        cols = (np.arange(self._width) + 0.5) / self._width * 2 - 1
        rows = 1 - (np.arange(self._height) + 0.5) / self._height * 2
        self._grid_x = cols[None, :].astype(np.float32)  # (1, W)
        self._grid_y = rows[:, None].astype(np.float32)  # (H, 1)
        self._radius = 0.125  # disc radius in [-1, 1] units: 4 px at 64×64, scales with size
        background = np.zeros((self._height, self._width, 3), np.uint8)
        target = self._grid_x ** 2 + self._grid_y ** 2 <= self._radius ** 2
        background[target] = (0, 255, 0)
        self._background = background
        if obs == "pixels":
            self.obs_space = {"image": ((self._height, self._width, 3), np.dtype(np.uint8))}
        else:
            self.obs_space = {"state": ((2,), np.dtype(np.float32))}

    def _render(self) -> np.ndarray:
        """Draw the agent disc over the precomputed background; returns (H, W, 3) uint8."""
        image = self._background.copy()
        px, py = self._position
        agent = (self._grid_x - px) ** 2 + (self._grid_y - py) ** 2 <= self._radius ** 2
        image[agent] = (255, 0, 0)
        return image

    def _observation(self, reward: float, is_first: bool, is_last: bool) -> dict:
        """Assemble the observation dict."""
        out = {}
        if self._obs == "pixels":
            out["image"] = self._render()
        else:
            out["state"] = self._position.astype(np.float32)
        out.update(reward=np.float32(reward), is_first=is_first, is_last=is_last,
                   is_terminal=False)
        return out

    def reset(self) -> dict:
        """Start an episode at a uniformly random position; returns the first observation."""
        self._position = self._rng.uniform(-1.0, 1.0, size=2)
        self._steps = 0
        self._done = False
        return self._observation(0.0, True, False)

    def step(self, action) -> dict:
        """Apply the (clipped) action for ``action_repeat`` frames and return the observation."""
        if self._done:
            raise RuntimeError("episode is over (or not started): call reset() before step()")
        action = np.clip(_as_action(action, self.action_dim), -1.0, 1.0)
        reward = 0.0
        for _ in range(self._repeat):
            self._position = np.clip(self._position + self.step_size * action, -1.0, 1.0)
            reward += -float(np.linalg.norm(self._position)) / math.sqrt(2.0)
        self._steps += 1
        self._done = self._steps >= self._max_steps
        return self._observation(reward, False, self._done)

    def close(self) -> None:
        """Nothing to release."""


# --------------------------------------------------------------------------------------------
# Fast rendering (opt-in; changes the images)
# --------------------------------------------------------------------------------------------


def _apply_fast_render(model) -> None:
    """Switch off shadows, offscreen multisampling and material reflections on a MuJoCo model.

    Must run before the first render, because ``offsamples`` is read when the rendering
    context is created. ``model`` is a ``mujoco.MjModel`` (or dm_control's wrapper of one).
    """
    model.vis.quality.offsamples = 0
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0


# --------------------------------------------------------------------------------------------
# DeepMind Control Suite (SPEC §10.1) and DMC-Subtle (SPEC §10.2)
# --------------------------------------------------------------------------------------------

# name -> (domain, dm_control task, XML edits, task attribute edits); paper §4, DMC-Subtle.
# An XML edit is (XPath of the element, attribute, new value). The edited XML is compiled afresh,
# so where MuJoCo derives mass and inertia from the geometry they follow the new sizes (the
# density-defined ball becomes 12³ times lighter; the pole keeps its 0.1 kg, but its inertia
# shrinks), as in the paper's runs. Reacher and finger write the target size into the model at
# each episode start from a task attribute, so that attribute is changed instead (it also sets
# their reward / success tolerance).
SUBTLE_TASKS: dict[str, tuple[str, str, tuple, dict]] = {
    "ball_in_cup_catch_subtle": ("ball_in_cup", "catch", (
        (".//geom[@name='ball']", "size", 0.025 / 12),  # ball radius 0.025 -> 0.002083
        (".//tendon/spatial[@name='string']", "width", 0.003 / 12)), {}),  # 0.003 -> 0.00025
    "cartpole_swingup_subtle": ("cartpole", "swingup", (  # pole radius 0.045 -> 0.00225
        (".//default/default[@class='pole']/geom", "size", 0.045 / 20),), {}),
    "finger_turn_subtle": ("finger", "turn_hard", (), {"_target_radius": 0.03 / 2}),
    "point_mass_subtle": ("point_mass", "easy", (  # 0.015 -> 0.0025 and 0.01 -> 0.001667
        (".//geom[@name='target']", "size", 0.015 / 6),
        (".//geom[@name='pointmass']", "size", 0.01 / 6)), {}),
    "reacher_subtle": ("reacher", "hard", (), {"_target_size": 0.015 / 3}),
}


def edit_xml(xml, edits) -> str:
    """Return the MJCF ``xml`` (str or bytes) with each (XPath, attribute, value) edit applied.

    Raises:
        ValueError: an XPath matches no element (the dm_control XML changed).
    """
    from lxml import etree

    root = etree.fromstring(xml.encode() if isinstance(xml, str) else xml)
    for path, attribute, value in edits:
        element = root.find(path)
        if element is None:
            raise ValueError(f"no element {path} in the MJCF model: the DMC-Subtle edits need "
                             "updating for this dm_control version")
        element.set(attribute, repr(float(value)))
    return etree.tostring(root, encoding="unicode")


def _load_subtle(suite, name: str, seed: int):
    """Build a DMC-Subtle task: dm_control's task object on the physics of the edited XML.

    The task object (its arguments, its seeded random state), control timestep and time limit
    are those of ``suite.load(domain, task)``; only the physics is replaced by one compiled from
    the domain's XML with the edits of ``SUBTLE_TASKS`` (and the domain's assets).
    """
    from dm_control.rl import control

    domain, task_name, xml_edits, task_attrs = SUBTLE_TASKS[name]
    env = suite.load(domain, task_name, task_kwargs={"random": seed})
    if xml_edits:
        module = getattr(suite, domain)
        xml, assets = module.get_model_and_assets()
        physics = module.Physics.from_xml_string(edit_xml(xml, xml_edits), assets)
        env = control.Environment(physics, env.task, time_limit=module._DEFAULT_TIME_LIMIT,
                                  control_timestep=env.control_timestep())
    for attr, value in task_attrs.items():
        if not hasattr(env.task, attr):
            raise RuntimeError(f"dm_control's {domain} task has no attribute {attr!r}; "
                               "the DMC-Subtle edits need updating")
        setattr(env.task, attr, value)
    return env, domain


_DMC_CAMERA = {"quadruped": 2, "fish": 3}  # every other domain uses camera 0


def _missing_package(exc: ModuleNotFoundError, package: str) -> bool:
    """True when ``exc`` says that ``package`` itself (not one of its dependencies) is missing."""
    return (exc.name or "").split(".")[0] == package


def _import_dm_control_suite():
    """Import ``dm_control.suite``; a broken user-chosen GL backend fails here, in one line.

    dm_control imports the backend named by ``MUJOCO_GL`` at import time, so e.g.
    ``MUJOCO_GL=osmesa`` without libOSMesa raises inside PyOpenGL before any render.
    """
    try:
        from dm_control import suite
    except ModuleNotFoundError as exc:
        if _missing_package(exc, "dm_control"):
            raise ImportError("dm_control is not installed: pip install dm-control") from exc
        raise
    except Exception as exc:  # e.g. AttributeError from PyOpenGL without a GL library
        raise _render_error(exc) from exc
    return suite


def _patch_dm_control_numpy() -> None:
    """Make dm_control 1.0.28's quadruped work with numpy >= 2.4, where ``np.in1d`` is gone.

    ``quadruped.Physics._get_sensor_names`` calls ``np.in1d``; it is replaced by the same code
    with ``np.isin`` (identical result for 1-d inputs). A no-op on numpy versions with in1d.
    """
    if hasattr(np, "in1d"):
        return
    from dm_control.suite import quadruped

    if getattr(quadruped.Physics._get_sensor_names, "_numpy_patched", False):
        return

    def _get_sensor_names(self, *sensor_types):
        """Names of the sensors of the given MuJoCo sensor types (cached per physics)."""
        try:
            return self._sensor_types_to_names[sensor_types]
        except KeyError:
            [sensor_ids] = np.where(np.isin(self.model.sensor_type, sensor_types))
            names = [self.model.id2name(s_id, "sensor") for s_id in sensor_ids]
            self._sensor_types_to_names[sensor_types] = names
            return names

    _get_sensor_names._numpy_patched = True
    quadruped.Physics._get_sensor_names = _get_sensor_names


class DMCEnv:
    """A dm_control suite task (or a DMC-Subtle variant) in the observation-dict format.

    SPEC §10.1: ``suite.load`` with ``task_kwargs={"random": seed}``; images rendered by the
    physics at (H, W) with camera 2 for quadruped, 3 for fish and 0 otherwise; the action repeat
    sums rewards and stops early at the episode end; the image is rendered after the last
    physics step; actions in [−1, 1] are mapped linearly onto the action-spec bounds and not
    clipped (MuJoCo clamps controls); is_terminal = (discount == 0) at a last step, is_last at
    the episode end (1000 frames).
    """

    def __init__(self, task: str, seed: int = 0, obs: str = "pixels", size=(64, 64),
                 action_repeat: int = 2, fast_render: bool = False, episode_frames: int = 1000):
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
        """
        _check_common(obs, action_repeat)
        self._height, self._width = _check_size(size)
        suite = _import_dm_control_suite()
        _patch_dm_control_numpy()
        if task in SUBTLE_TASKS:
            self._env, domain = _load_subtle(suite, task, seed)
        else:
            parsed = _parse_dmc_name(task)
            if parsed is None:
                check_task(task)  # raises the one-line error with close matches
                raise ValueError(f"{task!r} is not a dm_control task")
            domain, task_name = parsed
            self._env = suite.load(domain, task_name, task_kwargs={"random": seed})
        physics = self._env.physics
        if fast_render:
            _apply_fast_render(physics.model)
        self.task = task
        self._camera = _DMC_CAMERA.get(domain, 0)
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
            _check_renderer()
            from dm_control.mujoco import Camera
            try:
                self._camera_view = Camera(self._env.physics, self._height, self._width, self._camera)
                return self._camera_view.render()
            except Exception as exc:  # backend failures surface here, at the first render
                self._camera_view = None
                raise _render_error(exc) from exc
        return self._camera_view.render()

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
        time_step = self._env.reset()
        return self._observation(time_step, 0.0, True)

    def step(self, action) -> dict:
        """Apply an action in [−1, 1] for ``action_repeat`` control steps (stops at the end)."""
        if self._done:
            raise RuntimeError("episode is over (or not started): call reset() before step()")
        action = _as_action(action, self.action_dim)
        # a in [-1, 1] -> low + (a + 1) / 2 * (high - low); no clipping (MuJoCo clamps ctrl).
        scaled = self._low + (action + 1.0) * 0.5 * (self._high - self._low)
        reward = 0.0
        for _ in range(self._repeat):
            time_step = self._env.step(scaled)
            reward += float(time_step.reward or 0.0)
            if time_step.last():
                break
        self._steps += 1
        return self._observation(time_step, reward, False)

    def close(self) -> None:
        """Release the physics and its rendering context."""
        try:
            if self._camera_view is not None:
                self._camera_view._scene.free()  # as physics.render does after each call
                self._camera_view = None
            self._env.close()
        except Exception:  # dm_control may already have freed the context at exit
            pass


# --------------------------------------------------------------------------------------------
# Meta-World MT1 (SPEC §10.3)
# --------------------------------------------------------------------------------------------


def _close_if_alive(env_ref) -> None:
    """Close the env behind a weak reference if it still exists (an exit handler)."""
    env = env_ref()
    if env is not None:
        env.close()


class MetaWorldEnv:
    """A Meta-World MT1 task ("<name>-v3") in the observation-dict format.

    SPEC §10.3: ``metaworld.MT1(name, seed=seed)``; the env is its train class with
    ``render_mode="rgb_array"`` and camera "corner2", set to the first train task; the rand-vec
    freeze flag is switched off so object and goal positions are re-randomised at every reset
    (drawn from the env's own generator seeded with ``seed``, so runs are reproducible); the
    corner2 camera is moved to (0.75, 0.075, 0.7) and frames are flipped vertically (upright);
    rewards are summed over the action repeat and ``success`` is True if the env's success
    flag was set on any sub-step. The native 500-sub-step limit gives is_last after
    500 // action_repeat agent steps (truncation); is_terminal = terminated (always False:
    success does not terminate).
    """

    action_dim = 4

    def __init__(self, task: str, seed: int = 0, obs: str = "pixels", size=(64, 64),
                 action_repeat: int = 2, fast_render: bool = False):
        """Build the MT1 env.

        Args:
            task: ``mw_<name>``, e.g. ``mw_button-press-topdown``.
            seed: seed of the MT1 task sampling and of the reset randomisation.
            obs: "pixels" (``image``) or "state" (``state``: the 39-d vector, float32).
            size: (height, width) of the image.
            action_repeat: env steps per agent step.
            fast_render: switch off shadows, multisampling and reflections (changes images).
        """
        _check_common(obs, action_repeat)
        self._height, self._width = _check_size(size)
        if not task.startswith("mw_") or task[3:] not in _METAWORLD_NAMES:
            check_task(task)
            raise ValueError(f"{task!r} is not a Meta-World MT1 task")
        try:
            import metaworld
        except ModuleNotFoundError as exc:
            if _missing_package(exc, "metaworld"):
                raise ImportError("metaworld is not installed: pip install metaworld") from exc
            raise
        except Exception as exc:  # mujoco imports the MUJOCO_GL backend at import time
            raise _render_error(exc) from exc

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
            _apply_fast_render(env.model)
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
        self._closed = False
        self._steps = 0
        self._done = True

    def _render(self) -> np.ndarray:
        """Render corner2 and flip rows so the image is upright (table at the bottom)."""
        if not self._rendered_once:
            _check_renderer()
            try:
                image = self._env.render()
            except Exception as exc:
                raise _render_error(exc) from exc
            self._rendered_once = True
            # Free the GL context before MuJoCo's own exit handler (registered at the first
            # render, so it runs after this one) terminates the EGL display; otherwise an env
            # that was never closed prints an EGLError when it is garbage-collected at exit.
            atexit.register(_close_if_alive, weakref.ref(self))
        else:
            image = self._env.render()
        return np.ascontiguousarray(image[::-1])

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
        action = _as_action(action, self.action_dim).astype(np.float32)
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
        """Release the MuJoCo renderer (safe to call twice)."""
        if not self._closed:
            self._closed = True
            self._env.close()


# --------------------------------------------------------------------------------------------
# Factory
# --------------------------------------------------------------------------------------------


def make_env(task: str, seed: int, obs: str = "pixels", size=(64, 64), action_repeat: int = 2,
             fast_render: bool = False):
    """Build one environment by name.

    Args:
        task: a name of ``TASKS`` (see ``list_tasks()``) or any dm_control suite task
            ``<domain>_<task>``.
        seed: environment seed (use run seed + env index).
        obs: "pixels" for ``image`` (H, W, 3) uint8, "state" for a float32 ``state`` vector.
        size: (height, width) of rendered images.
        action_repeat: frames per agent step; rewards are summed over them.
        fast_render: MuJoCo tasks only: no shadows, multisampling or reflections (faster,
            but the images differ from the paper's).

    Returns:
        An env with ``reset()``, ``step(action)``, ``obs_space``, ``action_dim`` and ``close()``.

    Raises:
        ValueError: unknown task (one line with the closest names) or bad arguments.
    """
    suite_name = check_task(task)
    _check_common(obs, action_repeat)
    if suite_name == "synthetic":
        return SyntheticDot(seed=seed, obs=obs, size=size, action_repeat=action_repeat)
    if suite_name == "metaworld":
        return MetaWorldEnv(task, seed=seed, obs=obs, size=size, action_repeat=action_repeat,
                            fast_render=fast_render)
    return DMCEnv(task, seed=seed, obs=obs, size=size, action_repeat=action_repeat,
                  fast_render=fast_render)


# --------------------------------------------------------------------------------------------
# Parallel environments (gymnasium vector envs)
# --------------------------------------------------------------------------------------------


def _make_gym_env(task: str, seed: int, make_env_kwargs: dict):
    """Build ``make_env(task, seed, **make_env_kwargs)`` wrapped as a gymnasium.Env.

    Module-level (not a lambda) so that it pickles into spawned worker processes.
    """
    import gymnasium

    class DictObsEnv(gymnasium.Env):
        """gymnasium view of an env of this module; the observation is the whole obs dict.

        ``step`` returns terminated = is_terminal and truncated = is_last and not
        is_terminal, so gymnasium's NEXT_STEP autoreset resets the env on the call after an
        is_last observation (ignoring that call's action) and returns the reset observation.
        """

        metadata = {"render_modes": []}

        def __init__(self):
            """Build the wrapped env and its gymnasium spaces."""
            self.env = make_env(task, seed, **make_env_kwargs)
            spaces = gymnasium.spaces
            obs_spaces = {}
            for key, (shape, dtype) in self.env.obs_space.items():
                if dtype == np.uint8:
                    obs_spaces[key] = spaces.Box(0, 255, shape, np.uint8)
                else:
                    obs_spaces[key] = spaces.Box(-np.inf, np.inf, shape, dtype)
            obs_spaces["reward"] = spaces.Box(-np.inf, np.inf, (), np.float32)
            flags = ["is_first", "is_last", "is_terminal"]
            if isinstance(self.env, MetaWorldEnv):
                flags.append("success")
            for key in flags:
                obs_spaces[key] = spaces.Box(0, 1, (), np.bool_)
            self.observation_space = spaces.Dict(obs_spaces)
            self.action_space = spaces.Box(-1.0, 1.0, (self.env.action_dim,), np.float32)

        def reset(self, *, seed=None, options=None):
            """Reset the wrapped env (it was seeded at construction; ``seed`` is ignored)."""
            return self.env.reset(), {}

        def step(self, action):
            """Step the wrapped env; gymnasium's flags are derived from the obs dict."""
            obs = self.env.step(action)
            terminated = bool(obs["is_terminal"])
            truncated = bool(obs["is_last"]) and not terminated
            return obs, float(obs["reward"]), terminated, truncated, {}

        def close(self):
            """Close the wrapped env."""
            self.env.close()

    return DictObsEnv()


class VectorEnv:
    """N environments stepped together; env i is ``make_env(task, seed + i, **kwargs)``.

    Uses gymnasium's ``AsyncVectorEnv`` (one process per env, "spawn" start method so no
    OpenGL or torch state is inherited) for num_envs > 1 and ``SyncVectorEnv`` in-process for
    num_envs = 1, both with autoreset mode NEXT_STEP: after env i returned is_last, the next
    ``step`` resets it and returns its reset observation (is_first True, reward 0), ignoring
    that step's action for env i — Dreamer's semantics.

    ``reset()`` and ``step(actions)`` return a dict of arrays with leading dimension N.
    """

    def __init__(self, task: str, seed: int, num_envs: int = 1, context: str = "spawn",
                 **make_env_kwargs):
        """Start the envs.

        Args:
            task: task name (see ``list_tasks()``).
            seed: seed of env 0; env i gets seed + i.
            num_envs: number of envs N >= 1.
            context: multiprocessing start method for the workers ("spawn", "forkserver"
                or "fork"); spawn re-imports the main module, which must not have side
                effects at import.
            **make_env_kwargs: obs, size, action_repeat, fast_render (see ``make_env``).
        """
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        check_task(task)
        import gymnasium
        from gymnasium.vector import AutoresetMode

        self.num_envs = int(num_envs)
        env_fns = [functools.partial(_make_gym_env, task, seed + index, dict(make_env_kwargs))
                   for index in range(self.num_envs)]
        if self.num_envs == 1:
            self._vec = gymnasium.vector.SyncVectorEnv(
                env_fns, autoreset_mode=AutoresetMode.NEXT_STEP)
        else:
            self._vec = gymnasium.vector.AsyncVectorEnv(
                env_fns, context=context, autoreset_mode=AutoresetMode.NEXT_STEP)
        single = self._vec.single_observation_space
        self.obs_space = {key: (space.shape, space.dtype) for key, space in single.spaces.items()
                          if key in ("image", "state")}
        self.action_dim = int(self._vec.single_action_space.shape[0])

    @staticmethod
    def _stack(obs: dict) -> dict:
        """Return the vector env's observation as a plain dict of (N, ...) arrays."""
        return {key: np.asarray(value) for key, value in obs.items()}

    def reset(self) -> dict:
        """Reset all envs; returns a dict of arrays with leading dimension N."""
        obs, _ = self._vec.reset()
        return self._stack(obs)

    def step(self, actions) -> dict:
        """Step all envs with ``actions`` (N, A) in [−1, 1]; returns stacked observations."""
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != (self.num_envs, self.action_dim):
            raise ValueError(f"actions must have shape ({self.num_envs}, {self.action_dim}), "
                             f"got {actions.shape}")
        obs, *_ = self._vec.step(actions)
        return self._stack(obs)

    def close(self) -> None:
        """Close all envs and their worker processes."""
        self._vec.close()
