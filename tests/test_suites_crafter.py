r"""Tests of the Crafter suite (suites/crafter.py, Hafner 2021).

The names, the score, the success rates and the one-line refusal without the extra (simulated)
need no package and run in the default set. The env tests need the optional extra: without it
they skip with the reason ``suites.crafter.missing_extra()`` gives; with it they run in the slow
set (``pytest -m "slow or not slow" tests/test_suites_crafter.py``), a few seconds each.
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
from suites import crafter

ROOT = Path(__file__).resolve().parents[1]
MISSING = crafter.missing_extra()
needs_extra, env_test = markers(MISSING)


def onehot(index, dim=crafter.NUM_ACTIONS):
    return _suites.onehot(index, dim)


def play(env, actions):
    """Reset, then step the action indices until the episode ends; the observations (reset's first)."""
    run = [env.reset()]
    for index in actions:
        if run[-1]["is_last"]:
            break
        run.append(env.step(onehot(index)))
    return run


# ------------------------------------------------------------------------------ without the package
def test_the_task_is_listed_with_22_achievement_keys():
    assert envs.TASKS["crafter"] == crafter.TASK_NAMES == ["crafter_reward"]
    assert envs.check_task("crafter_reward") == "crafter" and "crafter_reward" in envs.list_tasks()
    assert len(crafter.ACHIEVEMENTS) == len(set(crafter.ACHIEVEMENTS)) == 22
    assert crafter.LOG_KEYS[0] == "log_achievement_collect_coal" and crafter.LOG_KEYS[-1] == "log_achievement_wake_up"
    assert all(key.startswith("log_") for key in crafter.LOG_KEYS)  # the training loop's episode statistics
    assert crafter.TIME_LIMIT == 1000 and crafter.NUM_ACTIONS == 17


def test_without_the_extra_make_env_refuses_in_one_line_naming_the_requirements(monkeypatch):
    hide_package(monkeypatch, "crafter")
    message = crafter.missing_extra()
    assert message == ("Crafter needs crafter, not installed: pip install -r requirements-crafter.txt "
                       "(docs/benchmarks.md)")
    with pytest.raises(ImportError) as error:
        envs.make_env("crafter_reward", 0)
    assert str(error.value) == message and len(str(error.value).splitlines()) == 1


def test_importing_envs_does_not_import_crafter():
    assert not envs_imports("crafter")


def test_the_requirements_file_installs_the_base_set_and_pins_crafter():
    pins = requirement_pins("requirements-crafter.txt")
    assert "crafter==1.8.0" in pins and "ruamel.yaml==0.17.40" in pins


def test_success_rates_are_the_percent_of_episodes_with_a_count_above_zero():
    episodes = [{"a": 0.0, "b": 2.0, "c": 0.0},
                {"a": 1.0, "b": 1.0, "c": 0.0},
                {"a": 0.0, "b": 5.0, "c": 0.0},
                {"a": 3.0, "b": 1.0, "c": 0.0}]
    assert crafter.success_rates(episodes) == {"a": 50.0, "b": 100.0, "c": 0.0}  # 2/4, 4/4, 0/4
    assert crafter.success_rates(episodes, keys=["b"]) == {"b": 100.0}
    assert crafter.success_rates([{"a": 0.0}, {"a": 0.0}, {"a": 1.0}]) == {"a": pytest.approx(100 / 3)}
    with pytest.raises(ValueError, match="at least one episode"):
        crafter.success_rates([])
    with pytest.raises(KeyError, match="episode 1 has no count for 'b'"):
        crafter.success_rates([{"a": 1, "b": 1}, {"a": 1}])


def test_the_crafter_score_is_the_geometric_mean_of_one_plus_the_rates_less_one():
    """S = exp(mean ln(1 + s_i)) − 1 (Hafner, 2021), against the computation written out."""
    rates = [50.0, 100.0, 0.0, 10.0]
    written_out = math.exp((math.log(51) + math.log(101) + math.log(1) + math.log(11)) / 4) - 1
    assert crafter.crafter_score(rates) == pytest.approx(written_out, rel=1e-12)
    assert crafter.crafter_score(rates) == pytest.approx((51 * 101 * 1 * 11) ** 0.25 - 1, rel=1e-12)
    assert written_out == pytest.approx(14.4284, abs=1e-4)
    assert crafter.crafter_score({"x": 50.0, "y": 100.0, "z": 0.0, "w": 10.0}) == pytest.approx(written_out)
    assert crafter.crafter_score([0.0] * 22) == 0.0 and crafter.crafter_score([100.0] * 22) == pytest.approx(100.0)
    assert crafter.crafter_score([30.0] * 22) == pytest.approx(30.0)  # equal rates: the score is the rate
    # 22 achievements, one at 100 %, the rest never: far below the arithmetic mean of 4.5 %.
    one = [100.0] + [0.0] * 21
    assert crafter.crafter_score(one) == pytest.approx(101 ** (1 / 22) - 1) and crafter.crafter_score(one) < 0.25
    for bad in ([], [101.0], [-1.0]):
        with pytest.raises(ValueError):
            crafter.crafter_score(bad)


def test_the_score_of_episode_counts_end_to_end():
    """Counts of 4 episodes over the 22 keys → rates → score, each step written out."""
    episodes = [dict.fromkeys(crafter.LOG_KEYS, 0.0) for _ in range(4)]
    for episode in episodes:
        episode["log_achievement_collect_wood"] = 3.0  # every episode: 100 %
    episodes[0]["log_achievement_place_table"] = 1.0  # one of four: 25 %
    rates = crafter.success_rates(episodes)
    assert list(rates) == list(crafter.LOG_KEYS)
    assert rates["log_achievement_collect_wood"] == 100.0 and rates["log_achievement_place_table"] == 25.0
    assert sum(rates.values()) == 125.0
    expected = math.exp((math.log(101) + math.log(26)) / 22) - 1
    assert crafter.crafter_score(rates) == pytest.approx(expected, rel=1e-12)


def test_the_pinned_numpy_has_np_bool_so_the_package_needs_no_numpy_patch():
    assert np.bool is np.bool_  # NumPy 2 has it again; the package's worldgen uses it


def test_obs_state_and_bad_arguments_are_refused_in_one_line_before_the_package_loads():
    for kwargs, message in ((dict(obs="state"), "Crafter has image observations only"),
                            (dict(time_limit=0), "time_limit must be"),
                            (dict(size=(64,)), "size must be")):
        with pytest.raises(ValueError, match=message) as error:
            crafter.make("crafter_reward", 0, **kwargs)
        assert len(str(error.value).splitlines()) == 1
    with pytest.raises(ValueError, match="unknown Crafter task 'crafter_noreward'"):
        crafter.make("crafter_noreward", 0)


# ------------------------------------------------------------------------------ the env
@env_test
def test_observation_format_and_the_packages_achievements():
    package = crafter.import_package()
    assert tuple(package.constants.achievements) == crafter.ACHIEVEMENTS
    assert len(package.constants.actions) == crafter.NUM_ACTIONS
    env = envs.make_env("crafter_reward", 0, action_repeat=1)
    assert env.obs_space == {"image": ((64, 64, 3), np.dtype(np.uint8))}
    assert env.action_dim == 17 and env.discrete and env.flags == envs.FLAGS and env.log_keys == crafter.LOG_KEYS
    for index, obs in enumerate(play(env, range(3))):
        assert set(obs) == {"image", "reward", *env.flags, *crafter.LOG_KEYS}
        assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
        assert isinstance(obs["reward"], np.float32)
        assert all(isinstance(obs[flag], bool) for flag in env.flags)
        assert all(isinstance(obs[key], np.float32) for key in crafter.LOG_KEYS)
        assert obs["is_first"] == (index == 0) and not obs["is_last"]
    first = env.reset()
    assert first["reward"] == 0 and all(first[key] == 0 for key in crafter.LOG_KEYS)
    assert env.render(96).shape == (96, 96, 3) and env.render(96).dtype == np.uint8
    np.testing.assert_array_equal(env.render(), first["image"])
    env.close()
    env.close()  # twice: safe


@env_test
def test_same_seed_and_actions_give_the_same_episode_and_other_seeds_differ():
    actions = np.random.default_rng(0).integers(0, 17, 60)
    runs = {}
    for seed in (3, 3, 4):
        env = crafter.make("crafter_reward", seed)
        env.reset()
        runs.setdefault(seed, []).append(play(env, actions))  # the env's second episode
    for one, two in zip(*runs[3]):
        np.testing.assert_array_equal(one["image"], two["image"])
        assert one["reward"] == two["reward"] and all(one[key] == two[key] for key in crafter.LOG_KEYS)
    assert not np.array_equal(runs[3][0][0]["image"], runs[4][0][0]["image"])


RUN = r"""
import hashlib, sys
sys.path.insert(0, {root!r})
import numpy as np
from suites import crafter
env = crafter.make("crafter_reward", 0)
rng, obs, digest, steps = np.random.default_rng(0), env.reset(), hashlib.sha256(), 0
while not obs["is_last"]:
    obs = env.step(np.eye(17)[rng.integers(17)])
    digest.update(obs["image"].tobytes() + obs["reward"].tobytes())
    steps += 1
print(steps, bool(obs["is_terminal"]), digest.hexdigest(), "gym" in sys.modules)
"""


@env_test
def test_a_seed_gives_the_same_episode_in_every_process():
    """Two interpreters with other string hashes (and so other memory layouts): the same episode
    to its end. The package's own per-chunk sets of objects made these part after ~100 steps."""
    outputs = []
    for hash_seed in ("0", "1"):
        result = subprocess.run([sys.executable, "-c", RUN.format(root=str(ROOT))], capture_output=True, text=True,
                                timeout=300, env={**os.environ, "PYTHONHASHSEED": hash_seed})
        assert result.returncode == 0, result.stderr[-2000:]
        assert "Gym has been unmaintained" not in result.stderr
        outputs.append(result.stdout.split())
    assert outputs[0] == outputs[1]
    steps, terminal, _, gym_loaded = outputs[0]
    assert 20 < int(steps) < 1000 and terminal == "True"  # a random player dies long before the time limit
    assert gym_loaded == "False"  # the old gym is not imported (crafter would take its spaces)


@env_test
def test_the_time_limit_ends_the_episode_without_termination():
    env = crafter.make("crafter_reward", 1, time_limit=5)
    run = play(env, [0] * 10)
    assert len(run) == 6  # reset + 5 steps
    assert [obs["is_first"] for obs in run] == [True] + [False] * 5
    assert [obs["is_last"] for obs in run] == [False] * 5 + [True]
    assert not any(obs["is_terminal"] for obs in run)
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(onehot(0))
    assert env.reset()["is_first"]
    # action repeat 2: 6 frames are 3 agent steps, each two of the package's steps
    repeated = crafter.make("crafter_reward", 1, action_repeat=2, time_limit=6)
    single = crafter.make("crafter_reward", 1)
    run, frames = play(repeated, [1, 3, 5, 0]), play(single, [1, 1, 3, 3, 5, 5])
    assert len(run) == 4 and run[-1]["is_last"] and not run[-1]["is_terminal"]
    for obs, index in zip(run[1:], (2, 4, 6)):
        np.testing.assert_array_equal(obs["image"], frames[index]["image"])
        assert obs["reward"] == pytest.approx(frames[index - 1]["reward"] + frames[index]["reward"])
    assert crafter.make("crafter_reward", 0)._max_steps == 1000  # the official time limit


@env_test
def test_death_is_terminal_and_the_counts_and_rewards_add_up():
    """Random play (seed 0) until the player dies: is_last and is_terminal (discount 0) together;
    the achievement counts never decrease; the rewards sum to the achievements unlocked plus
    the change in health / 10 (9 at the start, 0 at death)."""
    env = crafter.make("crafter_reward", 0)
    run = play(env, np.random.default_rng(0).integers(0, 17, 1000))
    last = run[-1]
    assert last["is_last"] and last["is_terminal"] and len(run) - 1 < 1000
    assert not any(obs["is_terminal"] or obs["is_last"] for obs in run[:-1])
    counts = np.array([[obs[key] for key in crafter.LOG_KEYS] for obs in run])
    assert counts.dtype == np.float32 and counts.shape == (len(run), 22)
    assert (np.diff(counts, axis=0) >= 0).all() and counts[-1].sum() > 0
    unlocked = int((counts[-1] > 0).sum())
    rewards = sum(float(obs["reward"]) for obs in run)
    assert rewards == pytest.approx(unlocked + (0 - 9) / 10, abs=1e-4)
    assert env._env._player.health == 0


@env_test
def test_a_video_render_does_not_change_the_episode():
    """At night the package's view draws noise from the world's generator; render() restores it."""
    def night(render):
        env = crafter.make("crafter_reward", 0)
        run = [env.reset()]
        env._env._step = 200  # the package's clock: night (daylight < 0.5) from here
        for _ in range(8):
            run.append(env.step(onehot(0)))
            if render:
                assert render(env).shape == (96, 96, 3)
        assert env._env._world.daylight < 0.5
        return np.stack([obs["image"] for obs in run])

    plain = night(None)
    np.testing.assert_array_equal(night(lambda env: env.render(96)), plain)
    assert not np.array_equal(night(lambda env: env._env.render((96, 96))), plain)  # the package's own


@env_test
def test_a_discrete_action_must_be_one_hot():
    env = crafter.make("crafter_reward", 0)
    env.reset()
    for action, message in ((3, "shape \\(17,\\)"), (np.ones(17), "one-hot"), (np.zeros(16), "shape \\(17,\\)")):
        with pytest.raises(ValueError, match=message) as error:
            env.step(action)
        assert len(str(error.value).splitlines()) == 1
    assert not env.step(onehot(16))["is_first"]


@env_test
def test_the_vector_env_carries_the_achievement_counts():
    vector = envs.VectorEnv("crafter_reward", 0, 1, action_repeat=1)
    try:
        assert vector.log_keys == crafter.LOG_KEYS and vector.discrete and vector.action_dim == 17
        obs = vector.reset()
        for _ in range(3):
            obs = vector.step(onehot(5)[None])
        assert all(obs[key].dtype == np.float32 and obs[key].shape == (1,) for key in crafter.LOG_KEYS)
        assert obs["image"].shape == (1, 64, 64, 3) and vector.render(32).shape == (1, 32, 32, 3)
    finally:
        vector.close()
