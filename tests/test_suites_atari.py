r"""Tests of the Atari 100k suite (suites/atari.py, ale-py).

The names and the one-line refusal without the extra (simulated) need no package and run in
the default set. The env tests need the optional extra: without it they skip with the reason
``suites.atari.missing_extra()`` gives; with it they run in the slow set
(``pytest -m "slow or not slow" tests/test_suites_atari.py``), a few seconds each.
"""

import numpy as np
import pytest

import envs
from _suites import envs_imports, hide_package, markers, onehot, requirement_pins
from suites import atari

MISSING = atari.missing_extra()
needs_extra, env_test = markers(MISSING)


def play(env, actions):
    """Reset, then step the action indices; the observations (reset's first)."""
    run = [env.reset()]
    for index in actions:
        run.append(env.step(onehot(index, env.action_dim)))
    return run


# ------------------------------------------------------------------------------ without the package
def test_the_26_games_are_listed_as_atari_tasks():
    assert len(atari.GAMES) == len(set(atari.GAMES)) == 26
    assert envs.TASKS["atari"] == atari.TASK_NAMES == [f"atari_{game}" for game in atari.GAMES]
    assert {"atari_pong", "atari_breakout", "atari_jamesbond", "atari_up_n_down"} <= set(atari.TASK_NAMES)
    assert envs.check_task("atari_ms_pacman") == "atari" and "atari_pong" in envs.list_tasks()
    with pytest.raises(ValueError, match="did you mean atari_pong"):
        envs.check_task("atari_pnog")


def test_without_the_extra_make_env_refuses_in_one_line_naming_the_requirements(monkeypatch):
    hide_package(monkeypatch, "ale_py")
    message = atari.missing_extra()
    assert message == "Atari needs ale-py, not installed: pip install -r requirements-atari.txt (docs/benchmarks.md)"
    with pytest.raises(ImportError) as error:
        envs.make_env("atari_pong", 0)
    assert str(error.value) == message and len(str(error.value).splitlines()) == 1


def test_importing_envs_does_not_import_ale_py():
    assert not envs_imports("ale_py")


def test_the_requirements_file_installs_the_base_set_and_pins_ale_py():
    assert "ale-py==0.11.2" in requirement_pins("requirements-atari.txt")


# ------------------------------------------------------------------------------ the envs
@env_test
def test_observation_format_action_sets_and_emulator_settings():
    env = envs.make_env("atari_pong", 0, action_repeat=4)
    assert env.obs_space == {"image": ((64, 64, 3), np.dtype(np.uint8))}
    assert env.discrete is True and env.action_dim == 6 and env.log_keys == ()
    assert env.flags == ("is_first", "is_last", "is_terminal")
    for index, obs in enumerate(play(env, [0, 1, 2])):
        assert set(obs) == {"image", "reward", *env.flags}
        assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
        assert isinstance(obs["reward"], np.float32)
        assert all(isinstance(obs[flag], bool) for flag in env.flags)
        assert obs["is_first"] == (index == 0) and not obs["is_last"] and not obs["is_terminal"]
    assert env._ale.getFloat("repeat_action_probability") == 0.0  # no sticky actions
    assert env._ale.getInt("max_num_frames_per_episode") == 0  # the env's own limit is the only one
    assert env._max_steps == 27_000  # 108,000 frames at repeat 4
    games = {game: atari.make(f"atari_{game}", 0, size=(32, 48)) for game in ("breakout", "freeway", "alien")}
    sizes = {game: env.action_dim for game, env in games.items()}
    assert sizes == {"breakout": 4, "freeway": 3, "alien": 18}  # the minimal action sets (pong: 6)
    assert games["alien"].reset()["image"].shape == (32, 48, 3)


@env_test
def test_bad_arguments_and_actions_are_refused_in_one_line():
    with pytest.raises(ValueError, match="image observations only"):
        atari.make("atari_pong", 0, obs="state")
    with pytest.raises(ValueError, match="unknown Atari task"):
        atari.make("atari_james_bond", 0)
    env = atari.make("atari_breakout", 0)
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(onehot(0, 4))
    env.reset()
    for action, match in ((np.array([0.5, 0.5, 0.0, 0.0]), "one-hot"), (np.ones(4), "one-hot"),
                          (onehot(0, 6), "shape"), (2, "shape")):
        with pytest.raises(ValueError, match=match) as error:
            env.step(action)
        assert len(str(error.value).splitlines()) == 1
    env.step(onehot(3, 4))
    env.close()
    env.close()  # twice is fine
    with pytest.raises(RuntimeError):
        env.reset()


@env_test
def test_the_same_seed_and_actions_give_the_same_images_and_rewards():
    actions = np.random.default_rng(0).integers(0, 9, 100)
    runs, noops = [], []
    for _ in range(2):
        env = atari.make("atari_ms_pacman", 3)
        runs.append(play(env, actions) + play(env, actions[:10]))  # and the next episode's start
        noops.append(env.noop_count)
    same, again = runs
    for ours, theirs in zip(same, again):
        np.testing.assert_array_equal(ours["image"], theirs["image"])
        assert ours["reward"] == theirs["reward"]
    assert noops[0] == noops[1] and env.action_dim == 9
    assert sum(obs["reward"] for obs in same) > 0
    # The no-op start comes from the seed: 19 then 15 frames for seed 0, 15 then 23 for seed 1.
    images, counts = {}, {}
    for seed in (0, 1):
        env = atari.make("atari_freeway", seed)
        for _ in range(2):
            images.setdefault(seed, []).append(env.reset()["image"])
            counts.setdefault(seed, []).append(env.noop_count)
    assert counts == {0: [19, 15], 1: [15, 23]}
    assert not np.array_equal(images[0][0], images[1][0])  # freeway's cars move from frame one
    np.testing.assert_array_equal(images[0][1], images[1][0])  # 15 no-ops both: the same start
    drawn = []
    for _ in range(12):  # seed 1's next resets
        env.reset()
        drawn.append(env.noop_count)
    assert all(0 <= count <= 30 for count in drawn) and len(set(drawn)) > 3


@env_test
def test_images_pool_the_last_two_frames_and_rewards_sum_the_repeat_unclipped():
    """The reference written out on the env's own emulator: from the state before each step,
    play the 4 frames again, take the screens after frames 3 and 4, resize np.maximum of them
    with pillow's bilinear filter; the reward is the frames' rewards summed."""
    from PIL import Image

    env = atari.make("atari_ms_pacman", 0)
    env.reset()
    rng = np.random.default_rng(0)
    pooled_differs, rewards = False, []
    for _ in range(80):
        index = int(rng.integers(env.action_dim))
        before = env._ale.cloneState()
        obs = env.step(onehot(index, env.action_dim))
        after_ram = env._ale.getRAM().copy()
        env._ale.restoreState(before)
        reward, screens = 0, []
        for _ in range(4):
            reward += env._ale.act(env._actions[index])
            screens.append(env._ale.getScreenRGB())
        np.testing.assert_array_equal(env._ale.getRAM(), after_ram)  # the same state again
        expected = np.asarray(Image.fromarray(np.maximum(screens[2], screens[3])).resize((64, 64), Image.BILINEAR))
        np.testing.assert_array_equal(obs["image"], expected)
        last = np.asarray(Image.fromarray(screens[3]).resize((64, 64), Image.BILINEAR))
        pooled_differs |= not np.array_equal(expected, last)
        assert obs["reward"] == np.float32(reward)
        rewards.append(float(obs["reward"]))
    assert pooled_differs  # Ms. Pac-Man's flicker: the maximum is not the last frame
    assert max(rewards) >= 10  # a pellet is 10 points: not clipped to 1


class FakeALE:
    """Stands in for the emulator to follow the frames: frame k's screen lights column k, its
    reward is k; the game is over after ``end`` frames."""

    def __init__(self, end):
        self.frame, self.end = 0, end

    def act(self, action):
        self.frame += 1
        return self.frame

    def game_over(self):
        return self.frame >= self.end

    def getScreenRGB(self, out=None):
        out = np.zeros((210, 160, 3), np.uint8) if out is None else out
        out[:] = 0
        out[:, 10 * self.frame] = 200
        return out

    def reset_game(self):
        self.frame = 0


def screen(*frames):
    fake, image = FakeALE(0), np.zeros((210, 160, 3), np.uint8)
    for frame in frames:
        fake.frame = frame
        image = np.maximum(image, fake.getScreenRGB())
    return atari.resize(image, 64, 64)


@env_test
def test_which_frames_are_pooled_and_game_over_within_the_repeat():
    """Frames 3 and 4 of each repeat; at game over on frame 2 of a repeat the final screen,
    pooled with the one taken before it (frame 4 of the previous step)."""
    env = atari.make("atari_pong", 0, noops=0)
    env._ale = FakeALE(end=6)
    obs = env.reset()
    np.testing.assert_array_equal(obs["image"], screen(0))
    obs = env.step(onehot(0, 6))
    np.testing.assert_array_equal(obs["image"], screen(3, 4))
    assert obs["reward"] == 1 + 2 + 3 + 4 and not obs["is_last"]
    obs = env.step(onehot(0, 6))
    np.testing.assert_array_equal(obs["image"], screen(4, 6))
    assert obs["reward"] == 5 + 6 and obs["is_last"] and obs["is_terminal"]


@env_test
def test_episode_ends_at_game_over_not_at_a_lost_life():
    """Breakout, always FIRE: five lives lost within a few hundred steps; only the last ends it."""
    env = atari.make("atari_breakout", 0)
    obs, lives, flags = env.reset(), [], []
    while not obs["is_last"]:
        assert len(flags) < 2000
        obs = env.step(onehot(1, 4))
        lives.append(env._ale.lives())
        flags.append((obs["is_first"], obs["is_last"], obs["is_terminal"]))
    assert flags[-1] == (False, True, True) and set(flags[:-1]) == {(False, False, False)}
    assert lives[0] == 5 and lives[-1] == 0 and len(set(lives)) == 6  # lives lost mid-episode
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(onehot(1, 4))
    obs = env.reset()
    assert obs["is_first"] and not obs["is_last"] and obs["reward"] == 0


@env_test
def test_time_limit_ends_the_episode_without_terminal():
    env = atari.make("atari_pong", 0, time_limit=42)  # 42 frames: 10 agent steps at repeat 4
    run = play(env, [0] * 10)
    assert [obs["is_last"] for obs in run] == [False] * 10 + [True]
    assert not any(obs["is_terminal"] for obs in run)
    with pytest.raises(RuntimeError):
        env.step(onehot(0, 6))
    assert len(play(env, [0] * 10)) == 11  # a reset starts the count again
    with pytest.raises(ValueError, match="time_limit"):
        atari.make("atari_pong", 0, time_limit=3)


@env_test
def test_render_draws_the_current_screen():
    env = atari.make("atari_freeway", 0)
    obs = env.reset()
    np.testing.assert_array_equal(env.render(), obs["image"])  # at reset both screens are the same
    frame = env.render(96)
    assert frame.shape == (96, 96, 3) and frame.dtype == np.uint8
    np.testing.assert_array_equal(frame, atari.resize(env._ale.getScreenRGB(), 96, 96))


@env_test
def test_vector_env_runs_the_game():
    vector = envs.VectorEnv("atari_pong", 5, 1, action_repeat=4)
    try:
        assert vector.obs_space == {"image": ((64, 64, 3), np.dtype(np.uint8))}
        assert vector.discrete and vector.action_dim == 6 and vector.log_keys == ()
        first = vector.reset()
        obs = vector.step(onehot(2, 6)[None])
        assert obs["image"].shape == (1, 64, 64, 3) and vector.render(32).shape == (1, 32, 32, 3)
    finally:
        vector.close()
    single = atari.make("atari_pong", 5)
    np.testing.assert_array_equal(first["image"][0], single.reset()["image"])
    np.testing.assert_array_equal(obs["image"][0], single.step(onehot(2, 6))["image"])
