r"""Tests of the Meta-World MT1 suite against the version the paper's runs used (metaworld 3.0.0).

Later Meta-World releases changed task rewards; the one checked here is button-press-topdown-wall,
whose gripper term was 1 − obs[3] in 3.0.0 and max(obs[3], 0) from 3.1 on.
"""

import math

import numpy as np
import pytest

import envs


def long_tail_tolerance(x, upper, margin, value_at_margin=0.1):
    r"""Meta-World's tolerance with bounds (0, upper) and the long-tail sigmoid, written out:
    1 inside the bounds, else 1 / ((d·s)² + 1) with d = (x − upper) / margin and
    s = √(1 / value_at_margin − 1), so that the value at d = 1 is ``value_at_margin``."""
    if 0.0 <= x <= upper:
        return 1.0
    distance = (x - upper) / margin
    scale = math.sqrt(1.0 / value_at_margin - 1.0)
    return 1.0 / ((distance * scale) ** 2 + 1.0)


def hamacher(a, b):
    r"""Hamacher t-norm a·b / (a + b − a·b), 0 when both are 0."""
    denominator = a + b - a * b
    return a * b / denominator if denominator > 0 else 0.0


def topdown_wall_reward(state, mw_env, gripper_term):
    r"""button-press-topdown-wall's reward from the 39-d state:
    r = 5·H(g, near) + 5·button·[‖obj − tcp‖ ≤ 0.03], where near is the tolerance of
    ‖obj − tcp‖ (bounds 0.01, margin ‖obj − tcp₀‖), button the tolerance of |z_target − z_obj|
    (bounds 0.005, margin its value at reset) and g the gripper term."""
    obj = state[4:7].astype(np.float64)
    tcp = mw_env.tcp_center
    tcp_to_obj = float(np.linalg.norm(obj - tcp))
    near = long_tail_tolerance(tcp_to_obj, 0.01, float(np.linalg.norm(obj - mw_env.init_tcp)))
    button = long_tail_tolerance(abs(mw_env._target_pos[2] - obj[2]), 0.005,
                                 mw_env._obj_to_target_init)
    reward = 5.0 * hamacher(gripper_term(float(state[3])), near)
    if tcp_to_obj <= 0.03:
        reward += 5.0 * button
    return reward


def test_button_press_topdown_wall_reward_is_the_3_0_0_formula():
    """Step by step, the env's reward is the 3.0.0 formula (gripper term 1 − obs[3]) and, on
    steps where the gripper is not half open, not the later max(obs[3], 0) one."""
    env = envs.make_env("mw_button-press-topdown-wall", 0, obs="state", action_repeat=1)
    env.reset()
    rng = np.random.default_rng(0)
    differs = 0
    for step in range(40):
        # Move towards the button (in +y, down in z) with a random gripper command.
        action = np.array([0.0, 1.0, -0.3, rng.uniform(-1, 1)]) if step < 30 else \
            rng.uniform(-1, 1, 4)
        obs = env.step(action)
        state = env._env._last_stable_obs  # the float64 state the reward was computed from
        np.testing.assert_allclose(obs["state"], state, rtol=1e-6, atol=1e-6)
        expected = topdown_wall_reward(state, env._env, lambda gripper: 1.0 - gripper)
        later = topdown_wall_reward(state, env._env, lambda gripper: max(gripper, 0.0))
        assert float(obs["reward"]) == pytest.approx(expected, rel=1e-5, abs=1e-6), step
        differs += abs(expected - later) > 1e-3
    assert differs > 10  # the two formulas do tell apart on this trajectory
    env.close()


def test_metaworld_rerandomises_goal_between_resets():
    """With the freeze flag off, each reset draws a new goal (part of the MT1 state)."""
    env = envs.make_env("mw_push", 0, obs="state")
    goals = [env.reset()["state"][36:39].copy() for _ in range(3)]  # goal is in the MT obs
    assert not np.allclose(goals[0], goals[1]) and not np.allclose(goals[1], goals[2])
    np.testing.assert_allclose(goals[-1], env._env._target_pos, atol=1e-6)


def test_metaworld_reports_success_with_scripted_policy():
    """Meta-World's scripted reach policy reaches success=True; success does not terminate."""
    from metaworld.policies import SawyerReachV3Policy

    env, policy = envs.make_env("mw_reach", 0, obs="state"), SawyerReachV3Policy()
    obs = env.reset()
    successes = []
    while not obs["is_last"]:
        obs = env.step(np.clip(policy.get_action(obs["state"].astype(np.float64)), -1, 1))
        successes.append(bool(obs["success"]))
    assert any(successes) and not obs["is_terminal"]  # success does not terminate


def test_metaworld_success_on_any_substep():
    """success is True when the env reported it on any sub-step of the action repeat."""
    env = envs.make_env("mw_reach", 0, obs="state")
    env.reset()
    inner_step, calls = env._env.step, []

    def step_with_success_on_first_substep(action):
        """Step the real env, reporting success only on the first call."""
        state, reward, terminated, truncated, info = inner_step(action)
        calls.append(1)
        return state, reward, terminated, truncated, dict(info, success=float(len(calls) == 1))

    env._env.step = step_with_success_on_first_substep
    assert env.step(np.zeros(4))["success"]  # set on sub-step 1 of 2 only
    assert len(calls) == 2 and not env.step(np.zeros(4))["success"]


def test_metaworld_frames_are_upright():
    """The corner2 view looks down on the wooden table top, which fills the lower part of an
    upright frame, while the upper part shows the grey backdrop and the red robot arm. So the
    share of wood-coloured pixels (brown: R > G > B, unlike grey or the red arm where G ≈ B)
    is large in the bottom rows and near zero in the top rows; an upside-down frame (the raw
    MuJoCo render, before the flip) shows the opposite."""

    def wood_share(rows):
        """Share of wood-brown pixels among ``rows``."""
        red, green, blue = (rows[..., channel].astype(int) for channel in range(3))
        return ((red - green > 15) & (green - blue > 6) & (red > 60)).mean()

    for task in ("mw_reach", "mw_drawer-open", "mw_window-close"):
        env = envs.make_env(task, 0)
        image = env.reset()["image"]
        assert wood_share(image[-16:]) > 0.4 and wood_share(image[:16]) < 0.1, task
        raw = env._env.render()  # unflipped frame of the same state
        np.testing.assert_array_equal(raw[::-1], image)
        assert wood_share(raw[:16]) > 0.4
        env.close()
