r"""Tests of suites/rendering.py: the GL backend choice, its errors, and a silent exit.

The exit tests run scripts in fresh processes, because what they check (the order in which
the libraries' exit handlers tear down EGL) happens only when a process ends.
"""

import os
import subprocess
import sys
import textwrap

import pytest

import envs
from suites import rendering

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_script(source, **extra_environ):
    """Run ``source`` in a fresh Python at the repository root with MUJOCO_GL unset (unless
    ``extra_environ`` sets it)."""
    environ = {key: value for key, value in os.environ.items()
               if key not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    environ.update(extra_environ)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(source)], cwd=ROOT,
                          env=environ, capture_output=True, text=True, timeout=300)


def test_backend_respects_user_choice_and_reports_missing_packages(monkeypatch):
    """MUJOCO_GL kept when set; EGL → OSMesa fallback; else disabled, and the first render
    raises one line naming the packages while state-based tasks still run."""
    envs.make_env("walker_walk", 0, obs="state")  # dm_control loads with the real backend
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert rendering.select_backend() == "osmesa" and os.environ["MUJOCO_GL"] == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(rendering, "egl_works", lambda: False)
    monkeypatch.setattr(rendering, "osmesa_works", lambda: True)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    assert rendering.select_backend() == "osmesa" and os.environ["PYOPENGL_PLATFORM"] == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setattr(rendering, "osmesa_works", lambda: False)
    assert rendering.select_backend() == "disable" and os.environ["MUJOCO_GL"] == "disable"
    with pytest.raises(RuntimeError) as info:
        rendering.check_renderer()
    message = str(info.value)
    assert "\n" not in message and "libegl1 libgl1" in message and "libosmesa6" in message
    env = envs.make_env("walker_walk", 0)
    with pytest.raises(RuntimeError, match="libosmesa6"):
        env.reset()
    envs.make_env("walker_walk", 0, obs="state").reset()  # no rendering needed


def test_display_keeps_mujocos_default(monkeypatch):
    """With a display and no MUJOCO_GL, nothing is set (MuJoCo's GLFW default stays)."""
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(rendering, "egl_works", lambda: pytest.fail("probed with a display"))
    assert rendering.select_backend() == "" and "MUJOCO_GL" not in os.environ


def test_backend_probes_run():
    """The ctypes backend probes run and return booleans on this machine."""
    assert isinstance(rendering.egl_works(), bool) and isinstance(rendering.osmesa_works(), bool)


def test_import_envs_has_no_side_effects():
    """``import envs`` loads no MuJoCo library and sets no MUJOCO_GL; make_env then chooses
    the backend before MuJoCo is imported."""
    result = run_script("""
        import os, sys
        import envs
        loaded = [m for m in ("mujoco", "dm_control", "metaworld", "gymnasium") if m in sys.modules]
        print(loaded, os.environ.get("MUJOCO_GL"))
    """)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[] None" and result.stderr == ""


@pytest.mark.parametrize("close", [True, False])
def test_dmc_and_metaworld_in_one_process_exit_silently(close):
    """A DMC env and a Meta-World env rendered in one process (closed or left open): the
    process prints nothing and exits 0. Without the fix, MuJoCo's exit handler terminated the
    shared EGL display before dm_control freed its context: three "Exception ignored"
    tracebacks on stderr."""
    result = run_script(f"""
        import envs
        dmc, metaworld = envs.make_env("walker_walk", 0), envs.make_env("mw_reach", 0)
        dmc.reset(), metaworld.reset()
        if {close}:
            dmc.close(), metaworld.close()
    """)
    assert result.returncode == 0
    assert result.stderr == "" and result.stdout == ""


def test_close_at_exit_handler_comes_after_every_library_handler(monkeypatch):
    """Each registration moves the one exit handler behind those registered so far (exit
    handlers run last-registered first), and the handler closes only live envs."""
    calls = []
    monkeypatch.setattr(rendering.atexit, "unregister", lambda f: calls.append(("unregister", f)))
    monkeypatch.setattr(rendering.atexit, "register", lambda f: calls.append(("register", f)))
    monkeypatch.setattr(rendering, "_OPEN_ENVS", rendering.weakref.WeakSet())

    class Env:
        """Counts its closes."""
        closed = 0

        def close(self):
            """Count."""
            self.closed += 1

    kept, dropped = Env(), Env()
    rendering.close_at_exit(kept)
    rendering.close_at_exit(dropped)
    del dropped
    handler = rendering._close_open_envs
    assert calls == [("unregister", handler), ("register", handler)] * 2
    handler()
    assert kept.closed == 1 and len(rendering._OPEN_ENVS) == 1


def test_egl_probe_leaves_a_display_in_use_alone():
    """EGL has one display per device and process: probing after a render must not terminate
    the display the renderers use (the next renders, DMC and Meta-World, still work)."""
    dmc = envs.make_env("walker_walk", 0)
    first = dmc.reset()["image"]
    if os.environ.get("MUJOCO_GL") == "egl":
        assert rendering.egl_works()  # the probe of a display that is in use
    assert (dmc._render() == first).all()  # same state, same image, same context
    metaworld = envs.make_env("mw_reach", 0)
    assert metaworld.reset()["image"].shape == (64, 64, 3)
    dmc.close(), metaworld.close()


@pytest.mark.parametrize("task", ["walker_walk", "mw_reach"])
def test_broken_egl_is_one_line_and_nothing_else(task):
    """MUJOCO_GL=egl on a machine whose EGL has no driver (no vendor library): the first
    render raises one line naming the packages, and nothing else is printed (a half-built
    MuJoCo renderer would print tracebacks when collected)."""
    result = run_script(f"""
        import envs
        try:
            envs.make_env({task!r}, 0).reset()
        except RuntimeError as error:
            print(error)
    """, MUJOCO_GL="egl", __EGL_VENDOR_LIBRARY_FILENAMES="/nonexistent.json")
    assert result.returncode == 0 and result.stderr == ""
    [line] = result.stdout.splitlines()
    assert "MUJOCO_GL='egl'" in line and "apt-get install libegl1 libgl1" in line
