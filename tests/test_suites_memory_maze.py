r"""Tests of the Memory Maze suite (suites/memory_maze.py, Pasukonis et al. 2022).

The names, the episode lengths of the official run and the one-line refusal without the extra
(simulated) need no package and run in the default set. The env tests need the optional extra:
without it they skip with the reason ``suites.memory_maze.missing_extra()`` gives; with it they
run in the slow set (``pytest -m "slow or not slow" tests/test_suites_memory_maze.py``). A maze
takes seconds to build and each reset builds a new one (MuJoCo compiles the model and opens a GL
context), so the tests share one env where they can.
"""

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import _suites
import envs
from _suites import envs_imports, hide_package, markers, requirement_pins
from suites import memory_maze

ROOT = Path(__file__).resolve().parents[1]
MISSING = memory_maze.missing_extra()
needs_extra, env_test = markers(MISSING)


def onehot(index, dim=memory_maze.NUM_ACTIONS):
    return _suites.onehot(index, dim)


ACTIONS = (1, 1, 2, 1, 5)  # forward, forward, left, forward, forward + right


# ------------------------------------------------------------------------------ without the package
def test_the_four_mazes_are_listed():
    assert envs.TASKS["memorymaze"] == memory_maze.TASK_NAMES
    assert memory_maze.TASK_NAMES == ["memorymaze_9x9", "memorymaze_11x11", "memorymaze_13x13", "memorymaze_15x15"]
    assert envs.check_task("memorymaze_13x13") == "memorymaze" and "memorymaze_15x15" in envs.list_tasks()
    with pytest.raises(ValueError, match="did you mean memorymaze_9x9"):
        envs.check_task("memorymaze_9x8")


def test_without_the_extra_make_env_refuses_in_one_line_naming_the_requirements(monkeypatch):
    hide_package(monkeypatch, "memory_maze")
    message = memory_maze.missing_extra()
    assert message == ("Memory Maze needs memory-maze, not installed: pip install -r requirements-memory-maze.txt "
                       "(docs/benchmarks.md)")
    for task in memory_maze.TASK_NAMES:
        with pytest.raises(ImportError) as error:
            envs.make_env(task, 0)
        assert str(error.value) == message and len(str(error.value).splitlines()) == 1


def test_importing_envs_does_not_import_memory_maze():
    assert not envs_imports("memory_maze")


def test_the_requirements_file_installs_the_base_set_and_pins_memory_maze():
    assert requirement_pins("requirements-memory-maze.txt", header_lines=3) == ["-r requirements.txt",
                                                                                 "memory-maze==1.0.3"]


def test_episode_lengths_of_the_official_run():
    """The package's 1000/2000/3000/4000 steps, cut at 4000 // 2 = 2000 agent steps."""
    assert memory_maze.PACKAGE_STEPS == {"9x9": 1000, "11x11": 2000, "13x13": 3000, "15x15": 4000}
    official = [memory_maze.episode_steps(task) for task in memory_maze.TASK_NAMES]
    assert official == [1000, 2000, 2000, 2000]
    full = [memory_maze.episode_steps(task, 2, time_limit=8000) for task in memory_maze.TASK_NAMES]
    assert full == [1000, 2000, 3000, 4000]  # the paper's lengths
    assert memory_maze.episode_steps("memorymaze_15x15", 1) == 4000
    assert memory_maze.episode_steps("memorymaze_9x9", 2, time_limit=9) == 4


def test_obs_state_and_bad_arguments_are_refused_in_one_line_before_the_package_loads():
    for kwargs, message in ((dict(obs="state"), "Memory Maze has image observations only"),
                            (dict(size=(64, 48)), "square images of 64 px or more only"),
                            (dict(size=(32, 32)), "square images of 64 px or more only"),
                            (dict(time_limit=1), "time_limit must be")):
        with pytest.raises(ValueError, match=message) as error:
            memory_maze.make("memorymaze_9x9", 0, **kwargs)
        assert len(str(error.value).splitlines()) == 1
    with pytest.raises(ValueError, match="unknown Memory Maze task 'memorymaze_7x7'"):
        memory_maze.make("memorymaze_7x7", 0)


# ------------------------------------------------------------------------------ the env
@pytest.fixture(scope="module")
def maze():
    """memorymaze_9x9, seed 3, with a time limit of 8 frames (4 agent steps at repeat 2), and its
    first episode played with ACTIONS (the module's one shared maze; the episode is over)."""
    env = memory_maze.make("memorymaze_9x9", 3, time_limit=8)
    run = [env.reset()]
    for index in ACTIONS:
        if run[-1]["is_last"]:
            break
        run.append(env.step(onehot(index)))
    yield env, run
    env.close()
    env.close()  # twice: safe


@env_test
def test_the_package_has_the_episode_lengths_of_the_module(monkeypatch):
    """Each task function of the package gives composer.Environment a time limit (s) and a
    control step (¼ s): their ratio is the episode length in steps (no physics is built here)."""
    tasks = memory_maze.import_tasks()

    class Recorded(Exception):
        pass

    def record(time_limit, task, **kwargs):
        raise Recorded(time_limit, task.control_timestep)

    monkeypatch.setattr(tasks.composer, "Environment", record)
    for maze_name, steps in memory_maze.PACKAGE_STEPS.items():
        with pytest.raises(Recorded) as recorded:
            getattr(tasks, f"memory_maze_{maze_name}")(image_only_obs=True, seed=0)
        time_limit, control_timestep = recorded.value.args
        assert control_timestep == 0.25 and math.ceil(time_limit / control_timestep) == steps


@env_test
def test_observation_format_and_the_time_limit(maze):
    env, run = maze
    assert env.obs_space == {"image": ((64, 64, 3), np.dtype(np.uint8))}
    assert env.action_dim == 6 and env.discrete and env.flags == envs.FLAGS and env.log_keys == ()
    assert len(run) == 5  # the reset and 8 frames // 2 = 4 agent steps
    for obs in run:
        assert set(obs) == {"image", "reward", *env.flags}
        assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
        assert isinstance(obs["reward"], np.float32) and obs["reward"] in (0.0, 1.0)
        assert all(isinstance(obs[flag], bool) for flag in env.flags)
    assert [obs["is_first"] for obs in run] == [True, False, False, False, False]
    assert [obs["is_last"] for obs in run] == [False, False, False, False, True]
    assert not any(obs["is_terminal"] for obs in run) and run[0]["reward"] == 0.0
    assert not np.array_equal(run[0]["image"], run[2]["image"])  # it moved
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(onehot(0))
    view = env.render(128)
    assert view.shape == (128, 128, 3) and view.dtype == np.uint8
    np.testing.assert_array_equal(view[::2, ::2], run[-1]["image"])
    np.testing.assert_array_equal(env.render(), run[-1]["image"])


@env_test
def test_a_discrete_action_must_be_one_hot(maze):
    env, _ = maze
    for action, message in ((1, "shape \\(6,\\)"), (np.full(6, 1 / 6), "one-hot"), (np.zeros(17), "shape \\(6,\\)")):
        with pytest.raises(ValueError, match=message) as error:
            env.step(action)
        assert len(str(error.value).splitlines()) == 1


@env_test
def test_the_frames_are_the_packages_own_task_under_the_seed(maze):
    """Seed 3 played with the same actions by this env and by the package's standard task
    (what the official code's gym id builds): the same images and rewards; seed 4 differs."""
    _, run = maze
    theirs = memory_maze.import_tasks().memory_maze_9x9(image_only_obs=True, seed=3)
    try:
        steps = [theirs.reset()] + [theirs.step(index) for index in ACTIONS[:len(run) - 1]]
    finally:
        theirs.close()
    for obs, step in zip(run, steps):
        np.testing.assert_array_equal(obs["image"], step.observation)
        assert obs["reward"] == np.float32(step.reward or 0.0)
    other = memory_maze.make("memorymaze_9x9", 4)
    try:
        assert not np.array_equal(other.reset()["image"], run[0]["image"])
    finally:
        other.close()


WITHOUT_GYM = r"""
import sys
sys.modules["gym"] = None  # as if the old gym were not installed
sys.path.insert(0, {root!r})
import numpy as np
import envs
env = envs.make_env("memorymaze_9x9", 0)
obs = env.reset()
obs = env.step(np.eye(6)[1])
print(obs["image"].shape, obs["image"].dtype, sys.modules["gym"] is None,
      [m for m in sys.modules if m.startswith("gym.")])
env.close()
"""


@env_test
def test_the_package_runs_without_the_old_gym():
    """The package's __init__ fails without gym; the stand-in lets it import, and is gone afterwards."""
    result = subprocess.run([sys.executable, "-c", WITHOUT_GYM.format(root=str(ROOT))], capture_output=True,
                            text=True, timeout=300, env=os.environ.copy())
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.split() == ["(64,", "64,", "3)", "uint8", "True", "[]"]
    assert "Gym has been unmaintained" not in result.stderr and "not registered" not in result.stdout
