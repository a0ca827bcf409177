r"""Tests of suites/synthetic.py: ``synthetic_dot`` against its stated dynamics, reward and image."""

import math

import numpy as np
import pytest

import envs


def check_observation(obs, env, first):
    """Assert the observation format of ``envs``: keys, shapes, dtypes and flags."""
    for key, (shape, dtype) in env.obs_space.items():
        assert obs[key].shape == shape and obs[key].dtype == dtype, key
    assert isinstance(obs["reward"], np.float32) and np.isfinite(obs["reward"])
    assert env.flags == ("is_first", "is_last", "is_terminal")
    for flag in env.flags:
        assert isinstance(obs[flag], (bool, np.bool_)), flag
    assert bool(obs["is_first"]) == first and (not first or obs["reward"] == 0.0)


def test_synthetic_dot_shapes_and_episode_length():
    """synthetic_dot: 64×64 uint8 images, 50 agent steps, time limit → is_last only."""
    env = envs.make_env("synthetic_dot", 0)
    assert env.obs_space == {"image": ((64, 64, 3), np.dtype(np.uint8))} and env.action_dim == 2
    obs = env.reset()
    check_observation(obs, env, first=True)
    for step in range(1, 51):
        obs = env.step(np.zeros(2))
        check_observation(obs, env, first=False)
        assert bool(obs["is_last"]) == (step == 50)  # 100 frames at action repeat 2
        assert not obs["is_terminal"]  # a time limit is not a termination
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))


def test_synthetic_dot_dynamics_and_reward_match_a_naive_reference():
    """Positions and summed rewards equal a scalar loop of the stated dynamics."""
    env = envs.make_env("synthetic_dot", 3, obs="state")
    assert env.obs_space == {"state": ((2,), np.dtype(np.float32))}
    position = env.reset()["state"].astype(np.float64)
    assert np.all(np.abs(position) <= 1)
    rng = np.random.default_rng(1)
    for _ in range(50):
        action = rng.uniform(-2, 2, 2)  # out-of-range actions are clipped
        expected_reward = 0.0
        for _ in range(2):
            for axis in range(2):
                moved = position[axis] + 0.1 * min(max(action[axis], -1.0), 1.0)
                position[axis] = min(max(moved, -1.0), 1.0)
            expected_reward -= math.sqrt(position[0] ** 2 + position[1] ** 2) / math.sqrt(2)
        obs = env.step(action)
        np.testing.assert_allclose(obs["state"], position, atol=1e-6)
        assert obs["reward"] == pytest.approx(expected_reward, abs=1e-5)
        assert -2.0 <= obs["reward"] <= 0.0  # per-frame reward in [-1, 0], two frames


def test_synthetic_dot_image_shows_target_at_centre_and_agent_at_p():
    """The red disc is drawn at p, the green target at the centre, on black."""
    pixels = envs.make_env("synthetic_dot", 5)
    state = envs.make_env("synthetic_dot", 5, obs="state")
    image, position = pixels.reset()["image"], state.reset()["state"]
    assert tuple(image[32, 32]) == (0, 255, 0) or tuple(image[32, 32]) == (255, 0, 0)
    red = np.argwhere((image[..., 0] == 255) & (image[..., 1] == 0))
    centre_row, centre_col = red.mean(axis=0)
    # Pixel centre (row, col) -> x = (col + .5) / 32 - 1, y = 1 - (row + .5) / 32.
    assert (centre_col + 0.5) / 32 - 1 == pytest.approx(position[0], abs=0.05)
    assert 1 - (centre_row + 0.5) / 32 == pytest.approx(position[1], abs=0.05)
    colours = {tuple(c) for c in np.unique(image.reshape(-1, 3), axis=0).tolist()}
    assert colours == {(0, 0, 0), (0, 255, 0), (255, 0, 0)}


def test_synthetic_dot_is_deterministic_given_the_seed():
    """Same seed → identical frames over two episodes; another seed differs."""
    def rollout(seed):
        """Frames of two 50-step episodes with a fixed action."""
        env = envs.make_env("synthetic_dot", seed)
        frames = [env.reset()["image"]]
        for _ in range(2):  # two episodes: the start positions come from the seeded generator
            for _ in range(50):
                frames.append(env.step(np.array([0.3, -0.7]))["image"])
            frames.append(env.reset()["image"])
        return np.stack(frames)

    np.testing.assert_array_equal(rollout(0), rollout(0))
    assert not np.array_equal(rollout(0), rollout(1))


def test_synthetic_dot_discrete_moves_along_one_axis_per_one_hot_action():
    """synthetic_dot_discrete: a one-hot (5,) of stay, right, left, up, down moves the dot 0.1 per
    frame along one axis (a scalar loop of the stated moves); anything but a one-hot is refused."""
    env = envs.make_env("synthetic_dot_discrete", 3, obs="state")
    assert env.discrete and env.action_dim == 5 and not envs.make_env("synthetic_dot", 0).discrete
    moves = {0: (0, 0), 1: (1, 0), 2: (-1, 0), 3: (0, 1), 4: (0, -1)}
    position = env.reset()["state"].astype(np.float64)
    rng = np.random.default_rng(2)
    for _ in range(50):
        choice = int(rng.integers(5))
        for _ in range(2):
            for axis in range(2):
                position[axis] = min(max(position[axis] + 0.1 * moves[choice][axis], -1.0), 1.0)
        obs = env.step(np.eye(5)[choice])
        np.testing.assert_allclose(obs["state"], position, atol=1e-6)
    env.reset()
    for bad in (np.zeros(5), np.full(5, 0.2), np.array([1.0, 1, 0, 0, 0]), np.eye(4)[0]):
        with pytest.raises(ValueError, match="one-hot|shape"):
            env.step(bad)


def test_synthetic_dot_logs_the_steps_on_the_target():
    """log_on_target counts the agent steps of the episode that ended on the target disc."""
    env = envs.make_env("synthetic_dot", 0, obs="state")
    assert env.log_keys == ("log_on_target",)
    obs, count = env.reset(), 0
    assert obs["log_on_target"] == 0 and isinstance(obs["log_on_target"], np.float32)
    while not obs["is_last"]:
        obs = env.step(-np.clip(obs["state"] / 0.2, -1, 1))  # steer to the centre
        count += int(np.linalg.norm(obs["state"]) <= 0.125)
        assert obs["log_on_target"] == count
    assert count > 20  # it reaches the target early and stays
