r"""Tests of suites/vector_env.py: env i of a VectorEnv is make_env(task, seed + i), with
Dreamer's reset-on-next-step semantics."""

import numpy as np
import pytest

import envs


@pytest.mark.parametrize("num_envs", [1, 2])
def test_vector_env_autoreset_matches_single_env_reference(num_envs):
    """After is_last, the next step returns the reset observation (is_first, reward 0) and
    ignores the action; env i behaves exactly like make_env(task, seed + i), stepped by ``step``
    or by ``step_async`` and ``step_wait``."""
    vec = envs.VectorEnv("synthetic_dot", 10, num_envs)
    singles = [envs.make_env("synthetic_dot", 10 + i) for i in range(num_envs)]
    try:
        assert vec.num_envs == num_envs and vec.action_dim == 2
        assert vec.obs_space == {"image": ((64, 64, 3), np.dtype(np.uint8))}
        obs = vec.reset()
        expected = [env.reset() for env in singles]
        rng = np.random.default_rng(0)
        for step in range(1, 104):  # two episodes of 50 steps, each followed by a reset step
            actions = rng.uniform(-1, 1, (num_envs, 2)).astype(np.float32)
            if step % 2:
                obs = vec.step(actions)
            else:  # as training steps: sent before its updates, collected after them
                vec.step_async(actions)
                obs = vec.step_wait()
            for index, env in enumerate(singles):
                if expected[index]["is_last"]:
                    expected[index] = env.reset()  # the action of this step is ignored
                else:
                    expected[index] = env.step(actions[index])
                for key, value in expected[index].items():
                    np.testing.assert_array_equal(obs[key][index], value, err_msg=key)
            assert obs["image"].shape == (num_envs, 64, 64, 3)
            assert obs["reward"].dtype == np.float32 and obs["is_first"].dtype == np.bool_
            assert bool(obs["is_last"][0]) == (step in (50, 101))
            assert bool(obs["is_first"][0]) == (step in (51, 102))
            if step in (51, 102):
                assert (obs["reward"] == 0).all()
        assert obs["reward"][0] != 0  # step 103 is an ordinary step again
    finally:
        vec.close()
    with pytest.raises(ValueError, match="actions must have shape"):
        envs.VectorEnv("synthetic_dot", 0, 1).step(np.zeros((2, 2)))


@pytest.mark.parametrize("num_envs", [1, 2])
def test_vector_env_step_async_and_step_wait_pair_up_and_close_finishes_a_pending_step(num_envs, recwarn):
    vec = envs.VectorEnv("synthetic_dot", 0, num_envs)
    try:
        vec.reset()
        with pytest.raises(RuntimeError, match="no step is under way"):
            vec.step_wait()
        vec.step_async(np.zeros((num_envs, 2)))
        with pytest.raises(RuntimeError, match="already under way"):
            vec.step_async(np.zeros((num_envs, 2)))
        with pytest.raises(ValueError, match="actions must have shape"):
            vec.step_async(np.zeros((num_envs + 1, 2)))
        assert vec.step_wait()["image"].shape == (num_envs, 64, 64, 3)
        vec.step_async(np.zeros((num_envs, 2)))  # left pending, as an error during the updates leaves it
    finally:
        vec.close()
    assert not [w for w in recwarn if "pending" in str(w.message)]  # closed quietly


@pytest.mark.slow
def test_vector_env_metaworld_has_success_key():
    """A 2-process Meta-World VectorEnv stacks state and success."""
    vec = envs.VectorEnv("mw_reach", 0, 2, obs="state")
    try:
        obs = vec.reset()
        obs = vec.step(np.zeros((2, 4)))
        assert obs["success"].shape == (2,) and obs["state"].shape == (2, 39)
    finally:
        vec.close()


def test_vector_env_passes_discrete_actions_and_log_keys():
    """A discrete env's one-hot actions and its log_* statistics pass through the workers."""
    vec = envs.VectorEnv("synthetic_dot_discrete", 0, 2, obs="state")
    try:
        assert vec.discrete and vec.action_dim == 5 and vec.log_keys == ("log_on_target",)
        obs = vec.reset()
        assert obs["log_on_target"].shape == (2,) and obs["log_on_target"].dtype == np.float32
        single = envs.make_env("synthetic_dot_discrete", 0, obs="state")
        expected = single.reset()
        for step in range(5):
            obs, expected = vec.step(np.eye(5)[[1, 2]]), single.step(np.eye(5)[1])
            np.testing.assert_allclose(obs["state"][0], expected["state"])
            assert obs["log_on_target"][0] == expected["log_on_target"]
    finally:
        vec.close()
    assert not envs.VectorEnv("synthetic_dot", 0, 1, obs="state").discrete
