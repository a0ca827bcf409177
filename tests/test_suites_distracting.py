r"""Tests of the Distracting Control Suite (Stone et al., 2021; suites/distracting.py), without
the DAVIS dataset: a few generated frame folders (random JPEGs in tmp_path) stand in for its
videos.

The env tests skip with a reason when the optional extra is not installed; the names, the seed
schedule and the one-line errors (the extra's absence included, simulated) run either way. The
slow set adds every task at the hardest settings and the envs in worker processes.
"""

import dataclasses
import importlib.util
import math
import os
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

import envs
import train
from infra import cli
from suites import distracting

ROOT = Path(__file__).resolve().parents[1]
MISSING = distracting.missing_extra()
needs_extra = pytest.mark.skipif(MISSING is not None, reason=f"optional extra not installed ({MISSING})")
Distraction = distracting.Distraction


def make_videos(folder: Path, videos: int = 4, frames: int = 6, seed: int = 0) -> Path:
    """``videos`` frame folders of small random JPEGs (DAVIS's <video>/<frame>.jpg layout), one
    hue per video, and a stray file that is not a video."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    for video in range(videos):
        path = folder / f"video{video:02d}"
        path.mkdir(parents=True)
        hue = rng.integers(0, 256, 3)
        for frame in range(frames):
            noise = rng.integers(0, 256, (24, 32, 3))
            Image.fromarray((0.6 * hue + 0.4 * noise).astype(np.uint8)).save(path / f"{frame:05d}.jpg")
    (folder / "README.txt").write_text("not a video")
    return folder


def make(task="dcs_cartpole_balance", seed=0, **kwargs):
    """A dcs env; keyword arguments of ``Distraction`` (episode_frames goes to the env)."""
    frames = kwargs.pop("episode_frames", 1000)
    return envs.DMCEnv(task, seed, episode_frames=frames, distraction=Distraction(**kwargs))


def check_observation(obs, env, first):
    """The documented observation format: a uint8 (64, 64, 3) image, a float32 reward, the flags."""
    assert set(obs) == {"image", "reward", *env.flags}
    assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
    assert isinstance(obs["reward"], np.float32) and np.isfinite(obs["reward"])
    assert all(isinstance(obs[flag], (bool, np.bool_)) for flag in env.flags)
    assert bool(obs["is_first"]) == first and (obs["reward"] == 0.0 or not first)


def cli_error(capsys, *args):
    """train.cli's exit code and its error lines for a dry run of ``args``."""
    code = train.cli(["--size", "debug", "--dry-run", *args])
    return code, [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]


# ------------------------------------------------------------------------------ names, settings
def test_the_suite_has_the_20_dmc_tasks_and_is_listed():
    assert envs.TASKS["distracting"] == [f"dcs_{task}" for task in envs.DMC_TASKS]
    assert len(envs.TASKS["distracting"]) == 20 and "dcs_walker_walk" in envs.list_tasks()
    assert envs.check_task("dcs_walker_walk") == "distracting"
    assert envs.check_task("dcs_cartpole_two_poles") == "distracting"  # any dm_control task, as DMC
    with pytest.raises(ValueError, match="did you mean dcs_walker_walk"):
        envs.check_task("dcs_walker_wlak")


def test_flags_are_the_configs_and_parse_to_the_settings():
    cfg = train.Config()
    assert {name: getattr(cfg, name) for name in distracting.FLAGS} == distracting.FLAGS
    assert distracting.from_config(cfg) == Distraction()  # the defaults agree
    cfg = train.parse_args(["--task", "dcs_walker_walk", "--distraction", "background,color",
                            "--distraction-difficulty", "hard", "--distraction-dynamic",
                            "--distraction-videos", "/data/480p"])
    assert distracting.from_config(cfg) == Distraction(("background", "color"), "hard", True, "/data/480p")
    assert distracting.parse_types("none") == () and distracting.parse_types(" camera ") == ("camera",)
    with pytest.raises(ValueError, match="--distraction 'colour'"):
        distracting.parse_types("colour")
    sections = dict(cli.sections(train.Config))  # --help's group of these flags
    assert sections["Distracting Control Suite (docs/benchmarks.md)"] == tuple(distracting.FLAGS)


def test_evaluation_episode_k_is_env_k_mod_n_in_round_k_div_n():
    r"""Env i of n plays episodes i, n + i, … in rounds of one episode per env; an evaluation of
    E episodes takes ⌈E / n⌉ rounds, and the next evaluation starts over at episode i."""
    schedule = (7, 4, 10)  # env seeds 7..10, 10 episodes per evaluation: 3 rounds
    played = [[distracting.evaluation_episode(schedule, 7 + env, reset) for env in range(4)] for reset in range(7)]
    assert played[:3] == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11]]
    assert played[3:6] == played[:3] and played[6] == played[0]  # every evaluation alike
    assert [distracting.evaluation_episode((0, 1, 3), 0, reset) for reset in range(4)] == [0, 1, 2, 0]
    assert distracting.evaluation_episode((0, 16, 10), 9, 5) == 9  # more envs than episodes: one round
    with pytest.raises(ValueError, match="not one of the 4 envs"):
        distracting.evaluation_episode(schedule, 11, 0)
    seeds = [distracting.evaluation_seed(k) for k in range(20)]
    assert len(set(seeds)) == 20 and distracting.evaluation_seed(3) == seeds[3]
    assert distracting.training_seed(0) not in seeds and distracting.training_seed(0) != distracting.training_seed(1)


# ------------------------------------------------------------------------------ one-line errors
def test_background_needs_a_folder_of_enough_videos(tmp_path, capsys):
    code, errors = cli_error(capsys, "--task", "dcs_walker_walk", "--distraction", "background")
    assert code == 2 and len(errors) == 1
    assert "download DAVIS 2017" in errors[0] and "--distraction-videos DAVIS/JPEGImages/480p" in errors[0]
    code, errors = cli_error(capsys, "--task", "dcs_walker_walk", "--distraction", "background",
                             "--distraction-videos", str(tmp_path / "nowhere"))
    assert code == 2 and "no such folder" in errors[0]
    videos = make_videos(tmp_path / "480p", videos=4, frames=1)
    code, errors = cli_error(capsys, "--task", "dcs_walker_walk", "--distraction", "background",
                             "--distraction-videos", str(videos), "--distraction-difficulty", "medium")
    assert code == 2 and errors == [f"error: --distraction-videos {videos} holds 4 video folder(s); "
                                    "--distraction-difficulty medium needs at least 8 (<video>/<frame>.jpg, as "
                                    "DAVIS 2017's JPEGImages/480p)"]
    code, errors = cli_error(capsys, "--task", "dcs_walker_walk", "--distraction-videos", str(videos))
    assert code == 2 and "background distraction only" in errors[0]


@pytest.mark.parametrize("args, message", [
    (["--task", "walker_walk", "--distraction", "background"], "--distraction applies to the Distracting Control"),
    (["--task", "walker_walk", "--distraction-dynamic"], "--distraction-dynamic applies to"),
    (["--task", "dcs_walker_walk", "--distraction", "colour"], "expects comma-separated types"),
    (["--task", "dcs_walker_walk", "--obs", "state"], "distracts the images: use --obs pixels"),
    (["--task", "dcs_walker_walk", "--distraction-difficulty", "extreme"], "invalid choice: 'extreme'"),
])
def test_bad_settings_are_one_line(args, message, capsys):
    code, errors = cli_error(capsys, *args)
    assert code == 2 and len(errors) == 1 and message in errors[0], errors


@pytest.mark.parametrize("hidden, named", [
    (("distracting_control",), "distracting-control"),
    (("distracting_control", "cv2", "PIL"), "distracting-control, opencv-python-headless, pillow")])
def test_without_the_extra_one_line_says_what_to_install(hidden, named, monkeypatch, capsys):
    """Simulated, whatever this machine has: find_spec finds none of ``hidden`` and the extra's
    other modules (the check imports nothing)."""
    real_find_spec = distracting.importlib.util.find_spec
    present = object()  # a stand-in spec: find_spec only has to find something

    def find_spec(name, *args):
        if name in hidden:
            return None
        return present if name in distracting._MODULES else real_find_spec(name, *args)

    monkeypatch.setattr(distracting.importlib.util, "find_spec", find_spec)
    code, errors = cli_error(capsys, "--task", "dcs_walker_walk")
    assert code == 2 and errors == [f"error: the Distracting Control Suite needs {named}, not installed: "
                                    "pip install -r requirements-distracting.txt (docs/benchmarks.md)"]
    with pytest.raises(ImportError, match=r"^the Distracting Control Suite needs distracting-control.*"
                                          r"pip install -r requirements-distracting.txt"):
        envs.make_env("dcs_walker_walk", 0)
    assert cli_error(capsys, "--task", "synthetic_dot", "--steps", "0")[0] == 2  # other tasks: their own checks


HIDDEN = r"""
import sys
sys.modules["distracting_control"] = None  # as if not installed: its import fails, find_spec finds nothing
sys.path.insert(0, {root!r})
import envs, train
from suites import distracting
assert distracting.missing_extra() is not None
print("CLI", train.cli(["--task", "dcs_walker_walk", "--size", "debug", "--dry-run"]))
try:
    envs.make_env("dcs_walker_walk", 0)
except ImportError as exc:
    print("IMPORT", exc)
print("TASKS", len(envs.TASKS["distracting"]), envs.check_task("dcs_reacher_easy"))
train.check_config(train.parse_args(["--task", "walker_walk"]), train.MODEL_FIELDS)  # other tasks: unaffected
print("CLEAN")
"""


def test_a_python_without_the_package_lists_the_tasks_and_refuses_them_in_one_line(tmp_path):
    """A real interpreter in which the package cannot be imported (blocked in sys.modules)."""
    result = subprocess.run([sys.executable, "-c", HIDDEN.format(root=str(ROOT))], capture_output=True, text=True,
                            cwd=tmp_path, timeout=300, env={**os.environ, "MUJOCO_GL": "disable"})
    assert result.returncode == 0, result.stderr[-2000:]
    lines = result.stdout.splitlines()
    assert "CLI 2" in lines and "TASKS 20 distracting" in lines and "CLEAN" in lines
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    # the blocked package, and whichever of the extra's other modules this machine lacks too
    named = ["distracting-control"] + [pip for module, pip in distracting._MODULES.items()
                                       if module != "distracting_control" and importlib.util.find_spec(module) is None]
    assert errors == [f"error: the Distracting Control Suite needs {', '.join(named)}, not installed: "
                      "pip install -r requirements-distracting.txt (docs/benchmarks.md)"]
    assert any(line.startswith("IMPORT the Distracting Control Suite needs") for line in lines)


# ------------------------------------------------------------------------------ the envs
@needs_extra
def test_observation_format_rewards_and_determinism_under_a_seed():
    frames = {}
    for seed in (3, 3, 4):
        env = make("dcs_walker_walk", seed, types=("camera", "color"), dynamic=True)
        obs = env.reset()
        check_observation(obs, env, first=True)
        rng, run = np.random.default_rng(0), [obs["image"]]
        for _ in range(3):
            obs = env.step(rng.uniform(-1, 1, env.action_dim))
            check_observation(obs, env, first=False)
            run.append(obs["image"])
        assert env.obs_space == {"image": ((64, 64, 3), np.dtype(np.uint8))} and env.action_dim == 6
        frames.setdefault(seed, []).append(np.stack(run))
        env.close()
    np.testing.assert_array_equal(frames[3][0], frames[3][1])  # same seed: the same frames
    assert not np.array_equal(frames[3][0][0], frames[4][0][0])
    assert not np.array_equal(frames[3][0][1], frames[3][0][2])  # dynamic: the view moves


@needs_extra
def test_without_distraction_the_frames_and_rewards_are_dmcs():
    clean, plain = make("dcs_walker_walk", 5, types=()), envs.make_env("walker_walk", 5)
    np.testing.assert_array_equal(clean.reset()["image"], plain.reset()["image"])
    rng = np.random.default_rng(1)
    for _ in range(4):
        action = rng.uniform(-1, 1, plain.action_dim)
        ours, theirs = clean.step(action), plain.step(action)
        np.testing.assert_array_equal(ours["image"], theirs["image"])
        assert ours["reward"] == theirs["reward"]
    assert clean._camera == plain._camera == 0 and make("dcs_quadruped_walk", types=())._camera == 2


@needs_extra
@pytest.mark.parametrize("types", [("color",), ("camera",), ("background",)])
def test_distracted_frames_differ_from_the_clean_frame_of_the_same_state(types, tmp_path):
    """The same seed and actions give the same physics state and reward; only the image differs
    (every frame, visibly: even easy's ±0.1 colour range changes a third of cartpole's pixels)."""
    videos = str(make_videos(tmp_path)) if "background" in types else ""
    distracted, clean = make(seed=2, types=types, videos=videos), make(seed=2, types=())
    pairs = [(distracted.reset(), clean.reset())]
    rng = np.random.default_rng(0)
    for _ in range(3):
        action = rng.uniform(-1, 1, clean.action_dim)
        pairs.append((distracted.step(action), clean.step(action)))
        np.testing.assert_array_equal(distracted.physics.get_state(), clean.physics.get_state())
    for ours, theirs in pairs:
        assert ours["reward"] == theirs["reward"]
        changed = np.abs(ours["image"].astype(int) - theirs["image"]).max(-1) > 3
        assert changed.mean() > 0.1, types  # a tenth of the pixels or more, by more than 3 levels


@needs_extra
def test_frames_are_the_packages_own_pixels(tmp_path):
    """envs renders what the package's own pixel wrapper shows, for the same seeds and actions."""
    videos = str(make_videos(tmp_path))
    settings = dict(types=("background", "camera", "color"), dynamic=True, videos=videos)
    ours = make("dcs_cartpole_swingup", 4, **settings)
    suite = distracting.import_package()
    theirs = suite.load("cartpole", "swingup", difficulty="easy", dynamic=True,
                        distraction_types=settings["types"], task_kwargs={"random": 4},
                        background_dataset_path=videos, background_dataset_videos=distracting.video_folders(videos),
                        render_kwargs={"height": 64, "width": 64, "camera_id": 0},
                        distraction_seed=distracting.training_seed(4))
    np.testing.assert_array_equal(ours.reset()["image"], theirs.reset().observation["pixels"])
    for action in (-1.0, 0.5, 1.0):  # action repeat 2: two of the package's steps per agent step
        image = ours.step(np.array([action]))["image"]
        theirs.step(np.array([action]))
        np.testing.assert_array_equal(image, theirs.step(np.array([action])).observation["pixels"])


@needs_extra
def test_background_video_plays_only_when_dynamic(tmp_path):
    """Static: one frame of one video per episode (the sky texture stays); dynamic: it changes
    every control step. The frames come from the folders, resized into MuJoCo 3's tex_data."""
    videos = str(make_videos(tmp_path, videos=4, frames=6))
    textures = {}
    for dynamic in (False, True):
        env = make(types=("background",), videos=videos, dynamic=dynamic)
        env.reset()
        model = env.physics.model
        size = int(model.tex_height[0] * model.tex_width[0] * 3)
        seen = [model.tex_data[:size].copy()]
        for _ in range(3):
            env.step(np.zeros(1))
            seen.append(model.tex_data[:size].copy())
        textures[dynamic] = seen
        assert model.tex_rgb is not None and np.shares_memory(model.tex_rgb, model.tex_data)
    assert all(np.array_equal(texture, textures[False][0]) for texture in textures[False])
    assert not np.array_equal(textures[True][0], textures[True][1])
    colours = textures[True][0].reshape(-1, 3).mean(0)
    assert colours.std() > 5  # one video's hue, not the grey-blue sky gradient alone


@needs_extra
def test_training_distractions_follow_the_run_seed_evaluation_ones_the_episode():
    """Training env seed s: drawn from training_seed(s) (the same for the same s); evaluation
    episode k: from evaluation_seed(k), whatever the env's seed."""
    def colours(env):
        env.reset()
        return env.physics.model.mat_rgba.copy()

    same, other = colours(make(seed=3)), colours(make(seed=4))
    np.testing.assert_array_equal(same, colours(make(seed=3)))
    assert not np.array_equal(same, other)
    episode0 = [colours(make(seed=seed, evaluation=(seed, 1, 2))) for seed in (3, 50)]
    np.testing.assert_array_equal(episode0[0], episode0[1])
    assert not np.array_equal(episode0[0], same)


class StubVector:
    """What train.evaluate needs of a vector env, in-process (NEXT_STEP autoreset), logging each
    reset's env index, distraction seed and model colours."""

    def __init__(self, env_list):
        self.envs, self.num_envs, self.log = env_list, len(env_list), []

    def _reset(self, index):
        obs = self.envs[index].reset()
        self.log.append((index, self.envs[index]._env.episode_seed, self.envs[index].physics.model.mat_rgba.copy()))
        return obs

    def _stack(self, observations):
        return {key: np.stack([obs[key] for obs in observations]) for key in observations[0]}

    def reset(self):
        return self._stack([self._reset(index) for index in range(self.num_envs)])

    def step(self, actions):
        return self._stack([self._reset(index) if env._done else env.step(action)
                            for index, (env, action) in enumerate(zip(self.envs, actions))])


class StillAgent:
    def initial_state(self, count, device):
        return None

    def act(self, obs, state, explore):
        return torch.zeros(len(obs["reward"]), 1), state


@needs_extra
def test_train_evaluate_gives_episode_k_the_same_distraction_in_every_evaluation():
    """Through train.evaluate itself: 3 episodes on 2 envs (2 rounds), twice; and the same 3
    episodes on 1 env (another agent, another seed): episode k always gets evaluation_seed(k)."""
    def evaluations(first_seed, count, times=2):
        vector = StubVector([make(seed=first_seed + index, episode_frames=4, evaluation=(first_seed, count, 3))
                             for index in range(count)])
        for _ in range(times):
            result = train.evaluate(StillAgent(), vector, 3, torch.device("cpu"))
            assert math.isfinite(result["eval/return"]) and result["eval/length"] == 2
        return vector.log

    two = evaluations(10, 2)
    seeds = [distracting.evaluation_seed(k) for k in range(4)]
    assert [(index, seed) for index, seed, _ in two] == [(0, seeds[0]), (1, seeds[1]), (0, seeds[2]), (1, seeds[3])] * 2
    for first, again in zip(two[:4], two[4:]):
        np.testing.assert_array_equal(first[2], again[2])  # the same colours in the second evaluation
    one = evaluations(99, 1, times=1)
    assert [seed for _, seed, _ in one] == seeds[:3]
    by_episode = {0: two[0][2], 1: two[1][2], 2: two[2][2]}
    for k, (_, _, rgba) in enumerate(one):
        np.testing.assert_array_equal(rgba, by_episode[k])


@needs_extra
def test_open_envs_gives_evaluation_envs_the_schedule_and_training_envs_the_run_seed():
    from train import open_envs

    cfg = train.Config(task="dcs_cartpole_balance", eval_episodes=2, distraction="color")
    evaluation, training = open_envs(cfg, 5, 1, evaluation=True), open_envs(cfg, 5, 1)
    try:
        inner = evaluation._vec.envs[0].env._env  # SyncVectorEnv → DictObsEnv → DMCEnv → EpisodeSeeds
        seeds = []
        for _ in range(3):
            evaluation.reset()
            seeds.append(inner.episode_seed)
        assert seeds == [distracting.evaluation_seed(k) for k in (0, 1, 0)]
        training.reset()
        trained = training._vec.envs[0].env._env
        assert trained.episode_seed is None and trained._wrappers[0]._seed == distracting.training_seed(5)
        assert [type(wrapper).__name__ for wrapper in trained._wrappers] == ["DistractingColorEnv"]
    finally:
        evaluation.close()
        training.close()


@needs_extra
def test_the_package_is_imported_without_the_old_gym():
    code = ("import sys; sys.path.insert(0, %r); import envs; "
            "env = envs.make_env('dcs_reacher_easy', 0); env.reset(); "
            "print('gym' in sys.modules, type(env._env._env).__module__)") % str(ROOT)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.split() == ["False", "distracting_control.color"]
    assert "Gym has been unmaintained" not in result.stderr


# ------------------------------------------------------------------------------ slow
@pytest.mark.slow
@needs_extra
@pytest.mark.parametrize("task", envs.TASKS["distracting"])
def test_every_task_at_the_hardest_settings(task, tmp_path):
    """All three distractions, hard, dynamic: builds, resets, steps; the image is distracted."""
    env = make(task, 0, types=distracting.TYPES, difficulty="hard", dynamic=True,
               videos=str(make_videos(tmp_path, videos=2, frames=3)))
    clean = make(task, 0, types=())
    obs, plain = env.reset(), clean.reset()
    check_observation(obs, env, first=True)
    for _ in range(2):
        action = np.zeros(env.action_dim)
        obs, plain = env.step(action), clean.step(action)
        check_observation(obs, env, first=False)
    assert not np.array_equal(obs["image"], plain["image"])
    env.close()


@pytest.mark.slow
@needs_extra
def test_vector_env_workers_build_the_distracted_envs(tmp_path):
    """Two worker processes (spawn): env i is the single env seeded seed + i."""
    distraction = Distraction(types=("background", "color"), videos=str(make_videos(tmp_path)))
    vector = envs.VectorEnv("dcs_reacher_easy", 3, 2, distraction=distraction)
    try:
        first = vector.reset()["image"]
    finally:
        vector.close()
    for index in range(2):
        single = envs.make_env("dcs_reacher_easy", 3 + index, distraction=distraction)
        np.testing.assert_array_equal(first[index], single.reset()["image"])
    assert not np.array_equal(first[0], first[1])
    assert dataclasses.replace(distraction, evaluation=(3, 2, 10)) != distraction


# ------------------------------------------------------------------------------ the picture tool
def test_the_picture_tool_refuses_bad_input_in_one_line(capsys):
    from tools import _common, distracting_frames

    for args, message in ((["--task", "walker_walk", "--time", "1"], "give a Distracting Control Suite task"),
                          (["--task", "dcs_walker_walk"], "nothing to do")):
        if message == "nothing to do" and MISSING:
            message = "pip install -r requirements-distracting.txt"
        assert _common.run_tool(distracting_frames.main, args) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.slow
@needs_extra
def test_the_picture_tool_draws_every_difficulty_and_times_the_settings(tmp_path, capsys):
    from tools import distracting_frames

    out = tmp_path / "frames.png"
    assert distracting_frames.main(["--task", "dcs_reacher_easy", "--out", str(out), "--time", "2"]) == 0
    text = capsys.readouterr().out
    assert out.stat().st_size > 20_000
    rows = [line for line in text.splitlines() if line.startswith("| ") and "ms" not in line]
    assert len(rows) == 10 and rows[0].startswith("| plain DMC reacher_easy |")
    assert all(float(cell) > 0 for row in rows for cell in row.strip("|").split("|")[1:])


def test_the_tools_make_a_runs_env_with_its_distraction_and_rendering(monkeypatch):
    """tools/_run (video, saliency) builds the env of a dcs_ run with the run's distraction and
    fast_render, as train.py's envs (envs.env_kwargs), not the suite's defaults."""
    from tools import _run
    seen = {}
    monkeypatch.setattr(envs, "make_env", lambda task, seed, **kwargs: seen.update(task=task, seed=seed, **kwargs))
    cfg = train.parse_args(["--task", "dcs_walker_stand", "--distraction", "camera", "--distraction-difficulty",
                            "medium", "--distraction-dynamic", "--fast-render", "--image-size", "32"])
    _run.make_env(cfg, 7)
    assert seen["task"] == "dcs_walker_stand" and seen["seed"] == 7 and seen["fast_render"] is True
    assert seen["size"] == (32, 32) and seen["distraction"] == distracting.from_config(cfg)
    assert seen["distraction"].types == ("camera",) and seen["distraction"].difficulty == "medium"
    seen.clear()
    _run.make_env(train.parse_args(["--task", "walker_stand"]), 0)
    assert "distraction" not in seen and seen["fast_render"] is False


def test_a_runs_tools_rebuild_the_training_envs_settings(monkeypatch):
    """Training (train.open_envs), the tools that make one env (tools/_run: saliency, correlation)
    and tools/video.py all build a dcs_ run's env from envs.env_kwargs: the same distraction,
    rendering and image settings (only evaluation envs add their episode schedule)."""
    from tools import _run, video
    built = []

    class Recorder:
        def __init__(self, task, seed, count=1, **kwargs):
            built.append((task, seed, kwargs))

        def close(self):
            pass

    monkeypatch.setattr(envs, "VectorEnv", Recorder)
    monkeypatch.setattr(envs, "make_env", lambda task, seed, **kwargs: Recorder(task, seed, **kwargs))
    monkeypatch.setattr(train, "evaluate", lambda *args, **kwargs: {"frames": None, "renders": np.zeros((1, 4, 4, 3))})
    cfg = train.parse_args(["--task", "dcs_cheetah_run", "--distraction", "color,background", "--distraction-dynamic",
                            "--distraction-difficulty", "hard", "--distraction-videos", "/data/480p", "--fast-render",
                            "--image-size", "48", "--action-repeat", "4"])
    train.open_envs(cfg, 7, 2)
    _run.make_env(cfg, 7)
    video.greedy_episode(types.SimpleNamespace(cfg=cfg, agent=None, device="cpu"), 7, 64)
    training, tool, recorded = built
    assert training == tool == recorded == ("dcs_cheetah_run", 7, envs.env_kwargs(cfg))
    assert training[2]["distraction"] == Distraction(("background", "color"), "hard", True, "/data/480p")
    assert training[2]["size"] == (48, 48) and training[2]["action_repeat"] == 4 and training[2]["fast_render"]
    train.open_envs(cfg, 7, 2, evaluation=True)
    assert built[-1][2] == {**training[2], "distraction": dataclasses.replace(training[2]["distraction"],
                                                                            evaluation=(7, 2, cfg.eval_episodes))}
