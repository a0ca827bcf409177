r"""Tests of suites/gym.py: gymnasium envs as ``gym:[<module>:]<EnvId>`` tasks, against gymnasium
itself and hand-computed values; docs/own_env.md's example env run from the page's code block."""

import json
import math
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium
import numpy as np
import pytest

import envs
from suites import gym

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "own_env.md"


def onehot(index, dim):
    return np.eye(dim, dtype=np.float32)[index]


def one_line_error(call, *parts):
    """``call()`` raises a ValueError of one line holding every string of ``parts``."""
    with pytest.raises(ValueError) as info:
        call()
    message = str(info.value)
    assert "\n" not in message and all(part in message for part in parts), message
    return message


# ------------------------------------------------------------------------------ a custom env
class Counter(gymnasium.Env):
    """Dict observation (an image and vectors, keys not in sorted order); reward t at its t-th step;
    action 1 of Discrete(3, start=-1) terminates; records the seeds its resets get."""

    metadata = {"render_modes": [], "log_keys": ["log_steps"]}

    def __init__(self):
        self.observation_space = gymnasium.spaces.Dict([  # pairs: gymnasium keeps their order
            ("zeta", gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float64)),
            ("camera", gymnasium.spaces.Box(0, 255, (32, 48, 3), np.uint8)),
            ("alpha", gymnasium.spaces.Discrete(3)),
            ("mid", gymnasium.spaces.Box(-1.0, 1.0, (1, 2), np.float32))])
        self.action_space = gymnasium.spaces.Discrete(3, start=-1)
        self.seeds, self.actions, self.t = [], [], 0
        self.frame = (np.random.default_rng(0).integers(0, 64, (32, 48, 3)) * 4).astype(np.uint8)

    def _obs(self):
        return {"zeta": np.array([self.t, -self.t], np.float64), "camera": self.frame.copy(),
                "alpha": self.t % 3, "mid": np.full((1, 2), 0.5, np.float32)}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.seeds.append(seed)
        self.t = 0
        return self._obs(), {"log_steps": 0}

    def step(self, action):
        self.actions.append(int(action))
        self.t += 1
        return self._obs(), float(self.t), int(action) == 1, False, {"log_steps": self.t}


class Unsupported(gymnasium.Env):
    """An env whose spaces are given by the registration (to test the refusals)."""

    metadata = {"render_modes": []}

    def __init__(self, observation_space, action_space):
        self.observation_space, self.action_space = observation_space, action_space


spaces = gymnasium.spaces
gymnasium.register("TestCounter-v0", entry_point=Counter, max_episode_steps=4)
for name, obs_space, act_space in [
        ("TestMultiDiscrete-v0", spaces.Box(-1, 1, (2,)), spaces.MultiDiscrete([2, 3])),
        ("TestMultiBinary-v0", spaces.MultiBinary(3), spaces.Discrete(2)),
        ("TestInfiniteBox-v0", spaces.Box(-1, 1, (2,)), spaces.Box(-np.inf, np.inf, (2,))),
        ("TestChannelsFirst-v0", spaces.Box(0, 255, (3, 8, 8), np.uint8), spaces.Discrete(2)),
        ("TestTwoImages-v0", spaces.Dict(a=spaces.Box(0, 255, (8, 8, 3), np.uint8),
                                         b=spaces.Box(0, 255, (8, 8, 3), np.uint8)), spaces.Discrete(2)),
        ("TestNoRender-v0", spaces.Box(-1, 1, (2,)), spaces.Discrete(2)),
        ("TestImageOnly-v0", spaces.Box(0, 255, (8, 8, 3), np.uint8), spaces.Discrete(2))]:
    gymnasium.register(name, entry_point=Unsupported, max_episode_steps=10,
                       kwargs=dict(observation_space=obs_space, action_space=act_space))


def test_dict_observation_terminated_truncated_repeat_seed_and_log_keys():
    env = gym.make("gym:TestCounter-v0", 7, obs="pixels", size=(16, 24), action_repeat=3)
    inner = env._env.unwrapped
    assert env.obs_space == {"image": ((16, 24, 3), np.uint8), "state": ((7,), np.float32)}
    assert env.discrete and env.action_dim == 3 and env.log_keys == ("log_steps",)
    first = env.reset()
    # The image: 2×2 block means of the 32×48 frame (multiples of 4, so the means are exact).
    blocks = inner.frame.reshape(16, 2, 24, 2, 3).astype(np.float64).mean(axis=(1, 3))
    np.testing.assert_array_equal(first["image"], blocks.astype(np.uint8))
    # state: alpha's one-hot (t = 0), mid (1, 2) flattened, zeta — sorted key order.
    np.testing.assert_array_equal(first["state"], np.float32([1, 0, 0, 0.5, 0.5, 0, 0]))
    assert first["state"].dtype == np.float32 and first["image"].dtype == np.uint8
    assert (first["is_first"], first["is_last"], first["is_terminal"], first["reward"]) == (True, False, False, 0.0)
    # Index i of the one-hot is the env's action start + i = i − 1; three env steps per agent step.
    obs = env.step(onehot(0, 3))
    assert inner.actions == [-1, -1, -1] and obs["reward"] == 1 + 2 + 3 and obs["log_steps"] == 3
    np.testing.assert_array_equal(obs["state"], np.float32([1, 0, 0, 0.5, 0.5, 3, -3]))
    assert not obs["is_last"] and not obs["is_first"]
    # The registered limit of 4 env steps truncates within the repeat: is_last, not is_terminal.
    obs = env.step(onehot(1, 3))
    assert inner.actions == [-1, -1, -1, 0] and obs["reward"] == 4
    assert obs["is_last"] and not obs["is_terminal"]
    with pytest.raises(RuntimeError, match="reset"):
        env.step(onehot(0, 3))
    env.reset()
    obs = env.step(onehot(2, 3))  # env action 1 terminates at the first step of the repeat
    assert inner.actions[4:] == [1] and obs["reward"] == 1 and obs["log_steps"] == 1
    assert obs["is_terminal"] and obs["is_last"]
    env.reset()
    with pytest.raises(ValueError, match="one-hot"):
        env.step(np.float32([0.5, 0.5, 0]))
    assert inner.seeds == [7, None, None]  # the seed on the first reset only
    env.close()
    env.close()


def test_dict_observation_from_state_drops_the_image():
    env = gym.make("gym:TestCounter-v0", 0, obs="state", action_repeat=1)
    assert env.obs_space == {"state": ((7,), np.float32)}
    assert set(env.reset()) == {"state", "reward", "is_first", "is_last", "is_terminal", "log_steps"}
    np.testing.assert_array_equal(env.step(onehot(1, 3))["state"], np.float32([0, 1, 0, 0.5, 0.5, 1, -1]))


# ------------------------------------------------------------------------------ gymnasium's envs
def test_cartpole_discrete_state_against_gymnasium():
    env = gym.make("gym:CartPole-v1", 3, obs="state", action_repeat=2)
    reference = gymnasium.make("CartPole-v1")
    assert env.obs_space == {"state": ((4,), np.float32)} and env.discrete and env.action_dim == 2
    expected, _ = reference.reset(seed=3)
    np.testing.assert_array_equal(env.reset()["state"], expected)
    for steps in range(1, 100):  # push right until the pole falls: terminated
        obs = env.step(onehot(1, 2))
        rewards = []
        for _ in range(2):
            expected, reward, terminated, truncated, _ = reference.step(1)
            rewards.append(reward)
            if terminated:
                break
        np.testing.assert_array_equal(obs["state"], expected)
        assert obs["reward"] == sum(rewards) and obs["is_last"] == terminated
        if terminated:
            break
    assert obs["is_terminal"] and obs["is_last"] and 3 <= steps < 50
    expected, _ = reference.reset()  # the second reset: no seed, the env's generator goes on
    np.testing.assert_array_equal(env.reset()["state"], expected)
    # A time limit of 5 env steps, alternating pushes (the pole stays up): 2 + 2 + 1, truncated.
    env = gym.make("gym:CartPole-v1", 3, obs="state", action_repeat=2, time_limit=5)
    env.reset()
    results = [env.step(onehot(i % 2, 2)) for i in range(3)]
    assert [float(o["reward"]) for o in results] == [2.0, 2.0, 1.0]
    assert [o["is_last"] for o in results] == [False, False, True] and not results[-1]["is_terminal"]


def test_pendulum_action_rescaling_and_dynamics_by_hand():
    env = gym.make("gym:Pendulum-v1", 0, obs="state", action_repeat=1)
    assert env.obs_space == {"state": ((3,), np.float32)} and not env.discrete and env.action_dim == 1
    cos, sin, speed = env.reset()["state"].astype(np.float64)
    theta = math.atan2(sin, cos)
    # Bounds [-2, 2]: a = 0.5 → -2 + (0.5 + 1)/2 · 4 = 1.0.
    obs = env.step(np.float32([0.5]))
    assert env._env.unwrapped.last_u == pytest.approx(1.0)
    # Pendulum-v1: reward −(θ² + 0.1 θ̇² + 0.001 u²); θ̇' = θ̇ + (3g/2l sin θ + 3/(ml²) u) dt, dt 0.05.
    assert obs["reward"] == pytest.approx(-(theta ** 2 + 0.1 * speed ** 2 + 0.001), rel=1e-5)
    new_speed = speed + (3 * 10.0 / 2 * math.sin(theta) + 3.0 * 1.0) * 0.05
    new_theta = theta + new_speed * 0.05
    np.testing.assert_allclose(obs["state"], [math.cos(new_theta), math.sin(new_theta), new_speed], rtol=1e-5)
    for action, torque in [(-1.0, -2.0), (1.0, 2.0), (-0.25, -0.5)]:
        env.step(np.float32([action]))
        assert env._env.unwrapped.last_u == pytest.approx(torque)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.float32([0.0, 0.0]))


def test_mujoco_env_from_pixels_renders_at_the_run_size():
    env = gym.make("gym:InvertedPendulum-v5", 5, obs="pixels", size=(48, 64), action_repeat=2)
    assert env.obs_space == {"image": ((48, 64, 3), np.uint8)}  # pixels alone, as DMC from pixels
    assert not env.discrete and env.action_dim == 1
    reference = gymnasium.make("InvertedPendulum-v5", render_mode="rgb_array", width=64, height=48)
    reference.reset(seed=5)
    first = env.reset()
    assert set(first) == {"image", "reward", "is_first", "is_last", "is_terminal"}
    np.testing.assert_array_equal(first["image"], reference.render())
    assert first["image"].std() > 5  # the cart and the pole, not a blank frame
    obs = env.step(np.float32([1.0]))  # bounds [-3, 3]: a = 1 pushes with 3
    assert env._env.unwrapped.data.ctrl[0] == pytest.approx(3.0)
    for _ in range(2):
        reference.step(np.float32([3.0]))
    np.testing.assert_array_equal(obs["image"], reference.render())
    assert env.render(32).shape == (32, 32, 3)
    fast = gym.make("gym:InvertedPendulum-v5", 5, obs="pixels", fast_render=True)
    assert fast._env.unwrapped.model.vis.quality.offsamples == 0 and fast.reset()["image"].shape == (64, 64, 3)
    fast.close()
    for _ in range(100):  # pushing one way tips the pole past 0.2 rad: terminated
        if obs["is_last"]:
            break
        obs = env.step(np.float32([7.0]))  # clipped to 1 (MuJoCo keeps the control it is given)
        assert env._env.unwrapped.data.ctrl[0] == pytest.approx(3.0)
    assert obs["is_terminal"] and obs["is_last"]
    env.close()
    reference.close()


def test_discrete_observation_is_one_hot():
    env = gym.make("gym:FrozenLake-v1", 0, obs="state")
    assert env.obs_space == {"state": ((16,), np.float32)} and env.discrete and env.action_dim == 4
    np.testing.assert_array_equal(env.reset()["state"], np.eye(16, dtype=np.float32)[0])  # start at 0


# ------------------------------------------------------------------------------ one-line errors
def test_errors_are_one_line():
    one_line_error(lambda: gym.check_name("gym:CartPol-v1"), "'CartPol-v1'", "gym:CartPole-v1")
    one_line_error(lambda: gym.make("gym:no_such_module_xyz:Foo-v0", 0), "'no_such_module_xyz'", "install")
    one_line_error(lambda: gym.make("gym:json:Foo-v0", 0), "'Foo-v0'", "'json'")
    for name in ("gym:", "gym:a:b:c", "gym: CartPole-v1", "gym::CartPole-v1"):
        one_line_error(lambda: gym.parse_name(name), "gym:<EnvId> or gym:<module>:<EnvId>")
    one_line_error(lambda: gym.make("gym:Blackjack-v1", 0, obs="state"), "Tuple", "not supported")
    one_line_error(lambda: gym.make("gym:TestMultiDiscrete-v0", 0, obs="state"), "MultiDiscrete")
    one_line_error(lambda: gym.make("gym:TestMultiBinary-v0", 0, obs="state"), "MultiBinary")
    one_line_error(lambda: gym.make("gym:TestInfiniteBox-v0", 0, obs="state"), "infinite bounds")
    one_line_error(lambda: gym.make("gym:TestChannelsFirst-v0", 0, obs="pixels"), "(3, 8, 8)")
    one_line_error(lambda: gym.make("gym:TestTwoImages-v0", 0, obs="pixels"), "2 images")
    one_line_error(lambda: gym.make("gym:TestCounter-v0", 0, obs="state", size=(0, 4)), "size")
    one_line_error(lambda: gym.make("gym:TestCounter-v0", 0, obs="rgb"), "obs")
    # A vector env that cannot render, from pixels; an image-only env from state.
    one_line_error(lambda: gym.make("gym:TestNoRender-v0", 0, obs="pixels"), "--obs state")
    one_line_error(lambda: gym.make("gym:TestImageOnly-v0", 0, obs="state"), "--obs pixels")
    assert gym.hint("CartPole-v1") == "did you mean gym:CartPole-v1? " and gym.hint("walker_walk") == ""
    assert gym.hint("goal1d:PointGoal-v0") == "did you mean gym:goal1d:PointGoal-v0 (gym:<module>:<EnvId>)? "
    one_line_error(lambda: envs.check_task("goal1d:PointGoal-v0"), "did you mean gym:goal1d:PointGoal-v0")
    one_line_error(lambda: gym.make("gym:Blackjack-v1", 0, obs="state"), "docs/own_env.md")
    one_line_error(lambda: gym.make("gym:no_such_module_xyz:Foo-v0", 0), "PYTHONPATH=path/to/folder")


def test_missing_dependency_of_a_module_is_named(tmp_path, monkeypatch):
    (tmp_path / "needs_missing.py").write_text("import not_installed_dependency_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ValueError) as info:
        gym.check_name("gym:needs_missing:Foo-v0")
    assert "'not_installed_dependency_xyz'" in str(info.value) and "imported by 'needs_missing'" in str(info.value)
    assert "PYTHONPATH" not in str(info.value)  # the module was found: its dependency is to install


# ------------------------------------------------------------------------------ the page's example
def page_block(name: str) -> str:
    """The page's python code block of the file ``name`` (its docstring starts with the name)."""
    blocks = [block for block in re.findall(r"```python\n(.*?)```", PAGE.read_text(), flags=re.S)
              if block.startswith(f'"""{name}')]
    assert len(blocks) == 1, name
    return blocks[0]


def test_the_pages_tuple_wrapper_makes_blackjack_a_state_env(tmp_path, monkeypatch):
    (tmp_path / "tuple_to_dict.py").write_text(page_block("tuple_to_dict.py"))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "tuple_to_dict", raising=False)
    env = gym.make("gym:tuple_to_dict:BlackjackDict-v1", 3, obs="state", action_repeat=1)
    assert env.obs_space == {"state": ((32 + 11 + 2,), np.float32)} and env.discrete and env.action_dim == 2
    state = env.reset()["state"]
    raw, _ = gymnasium.make("Blackjack-v1").reset(seed=3)  # the same first deal
    np.testing.assert_array_equal(state, np.concatenate([onehot(raw[0], 32), onehot(raw[1], 11), onehot(int(raw[2]), 2)]))


def page_example(tmp_path, monkeypatch) -> Path:
    """docs/own_env.md's example written as ``my_envs.py`` into ``tmp_path``, importable."""
    (tmp_path / "my_envs.py").write_text(page_block("my_envs.py"))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "my_envs", raising=False)
    return tmp_path


def test_the_pages_example_env_runs(tmp_path, monkeypatch):
    folder = page_example(tmp_path, monkeypatch)
    env = gym.make("gym:my_envs:Reach-v0", 11, obs="state", action_repeat=1)
    assert env.obs_space == {"state": ((1,), np.float32)} and env.log_keys == ("log_furthest",)
    start = float(env.reset()["state"][0])
    assert -1.0 <= start <= 0.0
    # Full speed right (a = 1 → 0.1 per step) reaches 0.9 after the first step k with x0 + 0.1 k ≥ 0.9.
    rewards, xs = [], [start]
    while True:
        obs = env.step(np.float32([1.0]))
        rewards.append(float(obs["reward"]))
        xs.append(float(obs["state"][0]))
        if obs["is_last"]:
            break
    x, k = np.float32(start), 0
    while x < 0.9:
        x, k = np.clip(x + np.float32(0.1), -1, 1), k + 1
    assert len(rewards) == k and rewards == pytest.approx([-0.01] * (k - 1) + [1.0])
    assert obs["is_terminal"] and obs["log_furthest"] == pytest.approx(max(xs))
    env.reset()
    for step in range(1, 101):  # left: the registered limit of 100 steps cuts the episode
        obs = env.step(np.float32([-1.0]))
        assert obs["is_last"] == (step == 100)
    assert not obs["is_terminal"]
    pixels = gym.make("gym:my_envs:Reach-v0", 11, obs="pixels", action_repeat=1)
    image = pixels.reset()["image"]
    expected = np.zeros((64, 64, 3), np.uint8)
    expected[24:40, : int(round(32 * (start + 1.0)))] = 255
    np.testing.assert_array_equal(image, expected)
    # A fresh process (as a vector env's worker is) builds it from the name alone.
    code = textwrap.dedent(f"""
        import sys; sys.path[:0] = [{str(folder)!r}, {str(ROOT)!r}]
        from suites import gym
        print(float(gym.make("gym:my_envs:Reach-v0", 11, obs="state").reset()["state"][0]))""")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, result.stderr[-2000:]
    assert float(result.stdout.split()[-1]) == start


# ------------------------------------------------------------------------------ through envs.py
def test_through_envs_vector_env_and_train(tmp_path):
    import train

    env = envs.make_env("gym:CartPole-v1", 0, obs="state", action_repeat=1)
    assert isinstance(env, gym.GymEnv) and env.reset()["is_first"]
    vector = envs.VectorEnv("gym:CartPole-v1", 0, 2, obs="state", action_repeat=1)
    try:
        assert vector.discrete and vector.action_dim == 2 and vector.obs_space["state"][0] == (4,)
        first = vector.reset()
        assert first["state"].shape == (2, 4) and first["is_first"].all()
        np.testing.assert_array_equal(first["state"][1], gymnasium.make("CartPole-v1").reset(seed=1)[0])
        assert vector.step(np.eye(2, dtype=np.float32))["reward"].tolist() == [1.0, 1.0]
    finally:
        vector.close()
    flags = ["--task", "gym:CartPole-v1", "--recipe", "smoke", "--obs", "state", "--eval-every", "300",
             "--logdir", str(tmp_path / "run")]
    assert train.cli([*flags, "--steps", "300"]) == 0
    assert (tmp_path / "run" / "checkpoint.pt").is_file()
    # The same command with more frames resumes from the checkpoint, as for every suite.
    assert train.cli([*flags, "--steps", "600"]) == 0
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    evaluated = [record["step"] for record in records if "eval/return" in record]
    assert evaluated[0] == 0 and evaluated[-1] >= 600 and len(evaluated) == 3, evaluated


def test_a_space_the_adapter_cannot_take_stops_the_run_in_one_line(tmp_path, capsys):
    import train

    code = train.cli(["--task", "gym:Blackjack-v1", "--recipe", "smoke", "--obs", "state",
                      "--logdir", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err[-1].startswith("error: ") and "Tuple" in err[-1], err


@pytest.mark.slow
def test_cartpole_from_state_learns(tmp_path):
    """The debug agent learns CartPole-v1 from its state vector through the gym: route.

    A uniformly random policy scores about 22 per episode (measured below); the untrained greedy
    policy about 12-14. Measured with these settings on a 2-core CPU (about 2 minutes a run): the
    greedy evaluation at 6,000 frames (733 updates) reached 337 with seed 0 (12 -> 70 -> 212 ->
    337 at 0/2k/4k/6k frames, from the command line; 276 when this test ran, against a random 21.1)
    and 220 with seed 1 (11 -> 92 -> 92 -> 220); the `cpu` recipe's
    small model reached 464 at 4,000 frames. The assertion asks for 4x the random policy."""
    import train

    env, rng, returns = gym.make("gym:CartPole-v1", seed=0, obs="state", action_repeat=1), np.random.default_rng(0), []
    for _ in range(20):
        obs, total = env.reset(), 0.0
        while not obs["is_last"]:
            obs = env.step(np.eye(2, dtype=np.float32)[rng.integers(2)])
            total += float(obs["reward"])
        returns.append(total)
    env.close()
    random_return = float(np.mean(returns))
    assert 15 < random_return < 30, random_return
    cfg = train.parse_args(["--task", "gym:CartPole-v1", "--obs", "state", "--size", "debug", "--steps", "6000",
                            "--action-repeat", "1", "--envs", "4", "--train-ratio", "64", "--batch-length", "32",
                            "--lr", "3e-4", "--warmup", "100", "--eval-every", "6000", "--eval-episodes", "10",
                            "--video-every", "0", "--threads", "1", "--device", "cpu", "--logdir",
                            str(tmp_path / "run")])
    result = train.main(cfg)
    print(f"random {random_return:.1f}, learned {result['eval/return']:.1f}")
    assert result["eval/return"] > 4 * random_return, (random_return, result)
