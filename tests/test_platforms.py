"""The macOS and Windows paths, tested here (Linux) by simulating the platform (docs/runs.md,
"Platforms"): the run folder's lock without ``fcntl``, the rendering choice left to MuJoCo off
Linux, and ``--device mps`` with its defaults (no amp, no compile, the replay in host memory)."""

import errno
import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import infra.lock
import train
from infra import device as device_module
from infra.cli import ConfigError
from suites import rendering

ROOT = Path(__file__).resolve().parents[1]

# A trainer's hold on a run folder, in a process without fcntl: filelock keeps the primitive it
# found at its import (LockFileEx on Windows, flock here), and nothing of ours may import fcntl.
HOLDER = r'''
import sys
sys.path.insert(0, {root!r})
import filelock
sys.modules["fcntl"] = None  # as on Windows: ``import fcntl`` raises ImportError
from pathlib import Path
from infra.lock import LogdirLock
lock = LogdirLock(Path(sys.argv[1]))
print("locked", flush=True)
sys.stdin.read()  # hold it until killed
'''


@pytest.fixture
def lock_without_fcntl(monkeypatch):
    """infra.lock imported again where ``import fcntl`` fails; the ordinary module afterwards."""
    monkeypatch.setitem(sys.modules, "fcntl", None)
    with pytest.raises(ImportError):
        import fcntl  # noqa: F401
    module = importlib.reload(infra.lock)
    yield module
    monkeypatch.undo()
    importlib.reload(infra.lock)


# ------------------------------------------------------------------------------ the lock
def test_without_fcntl_a_second_process_is_refused_and_a_crash_releases(lock_without_fcntl, tmp_path):
    """A process holding the folder (no fcntl) makes this one stop with the one-line error; once
    it is killed (-9: no cleanup of its own) the OS has released the lock and this one takes it."""
    logdir = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", HOLDER.format(root=str(ROOT)), str(logdir)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked", holder.stderr.read()
        with pytest.raises(ConfigError) as info:
            lock_without_fcntl.LogdirLock(logdir)
        message = str(info.value)
        assert "\n" not in message and message.startswith(f"another train.py is running in {logdir}")
        assert (logdir / ".lock").is_file()  # the other run's: not removed by the refusal
    finally:
        holder.kill()
        holder.wait(timeout=60)
        holder.stdin.close(), holder.stdout.close(), holder.stderr.close()
    lock = lock_without_fcntl.LogdirLock(logdir)
    lock.release()
    assert logdir.is_dir()  # created by the killed run, not by this lock: it stays


@pytest.mark.parametrize("removes_open_files", [True, False], ids=["posix-order", "windows-order"])
def test_without_fcntl_what_the_lock_created_is_taken_back(lock_without_fcntl, tmp_path, monkeypatch,
                                                           removes_open_files):
    """New folders and the lock file go again when the run never wrote there, in either order of
    unlocking and removing (Windows removes no open file, so there it closes first); a second
    lock on a held folder is refused; once kept, everything stays."""
    monkeypatch.setattr(lock_without_fcntl, "REMOVES_OPEN_FILES", removes_open_files)
    logdir = tmp_path / "new" / "run"
    lock = lock_without_fcntl.LogdirLock(logdir)
    assert (logdir / ".lock").is_file()
    with pytest.raises(ConfigError, match="another train.py is running"):
        lock_without_fcntl.LogdirLock(logdir)  # another open file of the same lock: refused as well
    if not removes_open_files:  # as Windows: a file this process holds open cannot be removed
        real_unlink = Path.unlink

        def unlink(path, *args, **kwargs):
            if path == lock.path and not lock.handle.closed:
                raise PermissionError(errno.EACCES, "the file is in use", str(path))
            return real_unlink(path, *args, **kwargs)

        monkeypatch.setattr(Path, "unlink", unlink)
    lock.release()
    assert list(tmp_path.iterdir()) == []
    lock = lock_without_fcntl.LogdirLock(logdir)
    lock.keep()
    lock.release()
    assert sorted(path.name for path in logdir.iterdir()) == [".lock"]
    lock_without_fcntl.LogdirLock(logdir).release()  # released: it can be taken again


def test_a_file_system_without_locks_is_one_line(tmp_path, monkeypatch):
    """A lock call that fails for another reason than a holder (ENOLCK, say) names the file, not
    another train.py."""
    def no_locks(fd, blocking):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(infra.lock, "lock_descriptor", no_locks)
    with pytest.raises(ConfigError) as info:
        infra.lock.LogdirLock(tmp_path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"cannot lock {tmp_path / '.lock'}")
    assert "another train.py" not in message


def test_the_lock_module_imports_no_fcntl():
    """The source of infra/lock.py names no POSIX-only module (the import would stop Windows)."""
    source = (ROOT / "infra" / "lock.py").read_text()
    assert "import fcntl" not in source and "from fcntl" not in source


# ------------------------------------------------------------------------------ rendering
@pytest.fixture
def headless(monkeypatch):
    """No MUJOCO_GL, no display (and what a test sets is undone: setenv first, as delenv of an unset
    name records nothing); the probes fail the test unless a test replaces them."""
    for name in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.setenv(name, "")
        monkeypatch.delenv(name)
    monkeypatch.setattr(rendering, "egl_works", lambda: pytest.fail("EGL probed off Linux"))
    monkeypatch.setattr(rendering, "osmesa_works", lambda: pytest.fail("OSMesa probed off Linux"))


@pytest.mark.parametrize("platform", ["darwin", "win32"])
def test_off_linux_mujocos_default_is_kept(headless, monkeypatch, platform):
    """macOS and Windows: nothing probed, MUJOCO_GL left unset (CGL / GLFW, MuJoCo's defaults), a
    user's MUJOCO_GL kept; the errors name no apt-get."""
    monkeypatch.setattr(sys, "platform", platform)
    assert rendering.select_backend() == "" and "MUJOCO_GL" not in os.environ
    rendering.check_renderer()  # nothing to check: MuJoCo's default
    message = str(rendering.render_error(RuntimeError("gladLoadGL error\nmore")))
    assert "\n" not in message and "apt-get" not in message and "gladLoadGL error" in message
    monkeypatch.setenv("MUJOCO_GL", "glfw")
    assert rendering.select_backend() == "glfw" and os.environ["MUJOCO_GL"] == "glfw"
    monkeypatch.setenv("MUJOCO_GL", "disable")
    with pytest.raises(RuntimeError) as info:
        rendering.check_renderer()
    assert "\n" not in str(info.value) and "apt-get" not in str(info.value) and "unset" in str(info.value)


@pytest.mark.parametrize("egl, osmesa, chosen", [(True, True, "egl"), (False, True, "osmesa"),
                                                 (False, False, "disable")])
def test_on_linux_the_headless_choice_is_todays(headless, monkeypatch, egl, osmesa, chosen):
    """Linux without a display: EGL, else OSMesa, else disabled with the apt-get line."""
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setattr(rendering, "egl_works", lambda: egl)
    monkeypatch.setattr(rendering, "osmesa_works", lambda: osmesa)
    assert rendering.select_backend() == chosen and os.environ["MUJOCO_GL"] == chosen
    assert "apt-get install" in str(rendering.render_error(RuntimeError("x")))
    if chosen == "disable":
        with pytest.raises(RuntimeError) as info:
            rendering.check_renderer()
        assert "\n" not in str(info.value) and "libegl1 libgl1" in str(info.value)


def test_on_linux_a_display_keeps_glfw(headless, monkeypatch):
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setenv("DISPLAY", ":0")
    assert rendering.select_backend() == "" and "MUJOCO_GL" not in os.environ


# ------------------------------------------------------------------------------ --device mps
@pytest.fixture
def mps(monkeypatch):
    """A machine where torch reports MPS and no CUDA."""
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def test_mps_is_taken_when_torch_reports_it(mps):
    assert device_module.resolve_device("mps") == torch.device("mps")
    assert device_module.resolve_device("mps:0") == torch.device("mps:0")
    assert device_module.resolve_device("auto") == torch.device("cpu")  # auto: CUDA or CPU, never mps
    with pytest.raises(ConfigError, match=r"no GPU is visible: use --device cpu or mps$"):
        device_module.resolve_device("cuda")


def test_mps_where_torch_has_none_is_one_line(monkeypatch):
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: False)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ConfigError) as info:
        device_module.resolve_device("mps")
    message = str(info.value)
    assert "\n" not in message and "MPS" in message and message.endswith("use --device cpu")
    with pytest.raises(ConfigError, match="cpu, cuda, cuda:N or mps"):
        device_module.resolve_device("xla")


def test_the_defaults_per_device():
    """amp and compile off on mps (on on CUDA); the replay on the device on CUDA only."""
    cpu, cuda, mps = torch.device("cpu"), torch.device("cuda"), torch.device("mps")
    assert device_module.bf16_is_fast(cuda) and not device_module.bf16_is_fast(mps)
    assert device_module.compile_by_default(cuda)
    assert not device_module.compile_by_default(mps) and not device_module.compile_by_default(cpu)
    assert device_module.replay_device(cuda, None) == cuda and device_module.replay_device(cpu, None) == cpu
    assert device_module.replay_device(mps, None) == cpu and device_module.replay_device(mps, True) == mps
    assert device_module.replay_device(cuda, False) == cpu and device_module.replay_device(cuda, True) == cuda


def test_the_flags_parse():
    cfg = train.parse_args(["--device", "mps"])
    assert cfg.device == "mps" and cfg.replay_on_device is None and cfg.amp is None and cfg.compile is None
    assert train.parse_args(["--replay-on-device"]).replay_on_device is True
    assert train.parse_args(["--no-replay-on-device"]).replay_on_device is False


@pytest.mark.parametrize("asked", [None, True], ids=["defaults", "asked"])
def test_build_agent_on_mps_leaves_amp_and_compile_off_unless_asked(monkeypatch, asked):
    """build_agent with an mps device (the agent replaced by a stand-in: nothing is allocated)."""
    built, compiled = {}, []

    class StandIn:
        def __init__(self, *args, **kwargs):
            built.update(kwargs)

        def to(self, device):
            built["device"] = device
            return self

    import infra.compile
    monkeypatch.setattr(train, "Agent", StandIn)
    monkeypatch.setattr(infra.compile, "compile_agent", compiled.append)
    cfg = train.Config(**train.SIZES["debug"], size="debug", fast=False, amp=asked, compile=asked)
    agent = train.build_agent(cfg, {"image": (16, 16, 3)}, 2, torch.device("mps"))
    assert built["device"] == torch.device("mps")
    assert built["amp"] is bool(asked) and compiled == ([agent] if asked else [])


def test_help_says_what_auto_picks(capsys):
    with pytest.raises(SystemExit):
        train.parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "auto (CUDA when a GPU is visible, else cpu; never mps)" in text and "cuda:N or mps" in text


def test_a_busy_cpu_gets_a_note_on_the_threads_only_at_the_default(monkeypatch):
    cpu = torch.device("cpu")
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(device_module.os, "cpu_count", lambda: 2)
    monkeypatch.setattr(device_module.os, "getloadavg", lambda: (1.3, 0.5, 0.2))  # another run beside it
    note = device_module.busy_cores_note(0, cpu)
    assert note.startswith("note: ") and "load 1.3 on 2 cores" in note and "OMP_NUM_THREADS=1" in note
    assert "\n" not in note
    assert device_module.busy_cores_note(1, cpu) is None  # --threads chosen
    assert device_module.busy_cores_note(0, torch.device("meta")) is None  # not a CPU run
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert device_module.busy_cores_note(0, cpu) is None  # threads chosen through the environment
    monkeypatch.delenv("OMP_NUM_THREADS")
    monkeypatch.setattr(device_module.os, "getloadavg", lambda: (0.4, 0.5, 0.2))  # idle
    assert device_module.busy_cores_note(0, cpu) is None
