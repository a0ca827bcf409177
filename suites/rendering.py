r"""MuJoCo's OpenGL backend: chosen by an explicit call, before MuJoCo is imported.

MuJoCo (and dm_control, and gymnasium's MuJoCo renderer) load the OpenGL backend named by the
``MUJOCO_GL`` environment variable when they are imported, so it has to be set first.
``select_backend()`` does so, once per process and for the worker processes started after it:

* a ``MUJOCO_GL`` the user set is kept as is;
* on macOS and Windows nothing is set: the libraries' own defaults (MuJoCo's is CGL on macOS and
  GLFW on Windows, dm_control's GLFW on both) need no display server; what follows is Linux's;
* with a display (``DISPLAY`` / ``WAYLAND_DISPLAY``), MuJoCo's own default (GLFW) is kept;
* otherwise EGL when a headless EGL display initialises, else OSMesa when its library loads;
* when neither works, ``MUJOCO_GL=disable``: state-based tasks still run, and the first render
  raises a one-line error naming the packages to install (``check_renderer``).

Exit order. dm_control and MuJoCo each bring their own EGL wrapper, and both get the same EGL
display of the device. MuJoCo's wrapper terminates that display in an exit handler registered
at its first context; dm_control frees its contexts in exit handlers registered at theirs. Exit
handlers run last-registered first, so with a DMC env rendered before a Meta-World env,
MuJoCo's handler terminates the shared display before dm_control frees its context on it
(``EGLError: EGL_BAD_DISPLAY`` and two more tracebacks at exit). ``close_at_exit`` therefore
keeps one exit handler of ours registered after every library's, which closes the envs still
open while the display is alive; an env's ``close()`` frees its context itself.
"""

from __future__ import annotations

import atexit
import ctypes
import ctypes.util
import os
import sys
import weakref

GL_PACKAGES = {
    "egl": "apt-get install libegl1 libgl1",  # these pull libegl-mesa0 and libgl1-mesa-dri
    "osmesa": "apt-get install libosmesa6",
}
_DISABLED = ("disable", "disabled", "off", "false", "0")  # the values MuJoCo reads as "off"


def egl_works() -> bool:
    """Return True if a headless EGL display can be initialised (cheap ctypes probe, ~30 ms).

    Mirrors what MuJoCo's EGL backend does: enumerate EGL devices with ``eglQueryDevicesEXT``
    and initialise a display on one of them; the display is terminated again, so no GL state
    is left behind in this process (unless it was in use already: then it is kept).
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
    egl.eglQueryString.argtypes = [ctypes.c_void_p, ctypes.c_int]
    egl.eglQueryString.restype = ctypes.c_char_p
    devices = (ctypes.c_void_p * 16)()
    count = ctypes.c_int(0)
    if not query_devices(16, devices, ctypes.byref(count)):
        return False
    egl_platform_device, egl_version = 0x313F, 0x3054
    for index in range(count.value):
        display = get_display(egl_platform_device, devices[index], None)
        if not display:
            continue
        # A device's display is one per process, shared with MuJoCo and dm_control, and one
        # eglTerminate ends it for all: a display that is already initialised (it answers
        # a query) is in use, so it is left alone.
        in_use = egl.eglQueryString(display, egl_version) is not None
        egl.eglGetError()  # clear the EGL_NOT_INITIALIZED the query sets otherwise
        if in_use:
            return True
        if egl.eglInitialize(display, None, None):
            egl.eglTerminate(display)
            return True
    return False


def osmesa_works() -> bool:
    """Return True if the OSMesa software rasteriser library can be loaded."""
    name = ctypes.util.find_library("OSMesa") or "libOSMesa.so.8"
    try:
        lib = ctypes.CDLL(name)
    except OSError:
        return False
    return hasattr(lib, "OSMesaCreateContextExt")


def picks_backend() -> bool:
    """Whether ``select_backend`` chooses a backend here: on Linux only (macOS and Windows keep
    MuJoCo's default, which the Linux packages and hints below do not apply to)."""
    return sys.platform.startswith("linux")


def select_backend() -> str:
    """Set ``MUJOCO_GL`` for this process and its children (see the module docstring).

    Call it before MuJoCo, dm_control or Meta-World is imported; later calls change nothing
    (the first one set ``MUJOCO_GL``, or found a display). Returns the value of ``MUJOCO_GL``
    ("" when MuJoCo's default is kept).
    """
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if not picks_backend():
        return ""
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return ""
    if egl_works():
        os.environ["MUJOCO_GL"] = "egl"
    elif osmesa_works():
        os.environ["MUJOCO_GL"] = "osmesa"
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    else:
        os.environ["MUJOCO_GL"] = "disable"
    return os.environ["MUJOCO_GL"]


_EGL_CHECKED = []  # [True] once an EGL display was seen to work in this process


def check_renderer() -> None:
    """Before an env's first render: raise a one-line RuntimeError naming the packages when
    rendering is disabled, or when ``MUJOCO_GL=egl`` but no EGL display initialises (checked
    here because MuJoCo's renderer, failing half-built, prints tracebacks when collected)."""
    backend = os.environ.get("MUJOCO_GL", "").lower()
    if backend in _DISABLED and not picks_backend():
        raise RuntimeError(f"MuJoCo rendering is disabled (MUJOCO_GL={os.environ['MUJOCO_GL']}): unset "
                           "MUJOCO_GL for MuJoCo's default renderer, or use --obs state")
    if backend in _DISABLED:
        raise RuntimeError(
            "MuJoCo rendering is disabled (MUJOCO_GL=disable: no headless OpenGL backend "
            f"works): install EGL (`{GL_PACKAGES['egl']}`, used with MUJOCO_GL=egl) or OSMesa "
            f"(`{GL_PACKAGES['osmesa']}`, MUJOCO_GL=osmesa), or use --obs state")
    if backend == "egl" and not _EGL_CHECKED:
        if not egl_works():
            raise render_error(RuntimeError("no EGL display initialises"))
        _EGL_CHECKED.append(True)


def render_error(exc: BaseException) -> RuntimeError:
    """Turn a failure to load or use the GL backend into a one-line error naming the packages."""
    backend = os.environ.get("MUJOCO_GL", "")
    hint = GL_PACKAGES.get(backend, f"{GL_PACKAGES['egl']} (MUJOCO_GL=egl)")
    first_line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    if not picks_backend():  # no apt-get here
        return RuntimeError(
            f"MuJoCo rendering with MUJOCO_GL={backend!r} failed ({first_line}); MuJoCo's default renderer "
            "(MUJOCO_GL unset) needs a working OpenGL driver, or use --obs state")
    return RuntimeError(
        f"MuJoCo rendering with MUJOCO_GL={backend!r} failed ({first_line}); install the "
        f"OpenGL libraries: `{hint}`")


def apply_fast_render(model) -> None:
    """Switch off shadows, offscreen multisampling and material reflections on a MuJoCo model.

    Must run before the first render, because ``offsamples`` is read when the rendering
    context is created. ``model`` is a ``mujoco.MjModel`` (or dm_control's wrapper of one).
    The images differ from the paper's.
    """
    model.vis.quality.offsamples = 0
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0


def set_shadow_size(model, texels: int) -> None:
    """Give MuJoCo's shadow map ``texels`` × ``texels`` texels (0: keep the model's own size).

    dm_control's tasks ask for 2048² (suite/common/visual.xml) for a 64×64 image; 1024² renders
    faster and changes a negligible share of the pixels (docs/speed.md has the measurement:
    ``python tools/render_check.py``). Must run before the first render, because ``shadowsize``
    is read when the rendering context is created. ``model`` is a ``mujoco.MjModel`` (or
    dm_control's wrapper of one).
    """
    if texels:
        model.vis.quality.shadowsize = int(texels)


_OPEN_ENVS: weakref.WeakSet = weakref.WeakSet()


def _close_open_envs() -> None:
    """Exit handler: close every env registered with ``close_at_exit`` that still exists."""
    for env in list(_OPEN_ENVS):
        env.close()


def close_at_exit(env) -> None:
    """Have ``env.close()`` run at exit before the rendering libraries' own exit handlers.

    Call it right after the env's first render, when the libraries have registered theirs:
    our one handler is moved behind them (exit handlers run last-registered first). The env
    is held by a weak reference; ``close()`` must be safe to call twice.
    """
    _OPEN_ENVS.add(env)
    atexit.unregister(_close_open_envs)
    atexit.register(_close_open_envs)
