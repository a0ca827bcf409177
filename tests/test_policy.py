"""tools/policy.py: a tiny real run's checkpoint as a greedy policy in a plain loop, against the
agent's own batched acting written out by hand; bad input in one line."""

import contextlib
import io
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from test_saliency import tiny_run
from tools._common import ToolError
from tools.policy import load_policy

ROOT = Path(__file__).resolve().parents[1]


def reference_actions(agent, env, steps: int) -> list:
    """The greedy actions of ``agent`` on ``env``'s first episode, acting as train.evaluate does
    (a leading env dimension, the state threaded by hand)."""
    obs, state, actions = env.reset(), agent.initial_state(1, torch.device("cpu")), []
    for _ in range(steps):
        batch = {name: torch.as_tensor(np.asarray(value))[None] for name, value in obs.items()}
        action, state = agent.act(batch, state, explore=False)
        actions.append(action[0].numpy())
        obs = env.step(actions[-1])
        if obs["is_last"]:
            break
    return actions


def test_a_loaded_policy_acts_as_the_agent_does_and_resets_per_episode(tmp_path):
    run = tiny_run(tmp_path / "run")
    policy = load_policy(run)
    assert not policy.agent.training and policy.discrete is False
    env = policy.make_env(seed=3)
    try:
        torch.manual_seed(0)  # the posterior's latent samples
        obs, actions = env.reset(), []
        while not obs["is_last"]:
            actions.append(policy.act(obs))
            obs = env.step(actions[-1])
        assert actions[0].shape == (policy.action_dim,) and actions[0].dtype == np.float32
        assert np.all(np.abs(np.stack(actions)) <= 1.0)
        torch.manual_seed(0)
        same_env = policy.make_env(seed=3)  # the same episode again
        try:
            expected = reference_actions(policy.agent, same_env, len(actions))
        finally:
            same_env.close()
        assert len(expected) == len(actions)
        np.testing.assert_array_equal(np.stack(actions), np.stack(expected))
        # A new episode (is_first) starts from the zero latent: the same first action as a fresh start.
        obs = env.reset()
        torch.manual_seed(1)
        first_again = policy.act(obs)  # the state of the last episode is still held
        torch.manual_seed(1)
        policy.reset()
        assert np.array_equal(first_again, policy.act(obs))
    finally:
        env.close()
    # The snippet of docs/tools.md, as printed there, on this run.
    page = (ROOT / "docs" / "tools.md").read_text()
    snippet = re.search(r"## A trained policy in another program.*?```python\n(.*?)```", page, re.S).group(1)
    snippet = snippet.replace('"runs/walker_stand/pixels-r2-small-seed0-cpu"', repr(str(run)))
    assert str(run) in snippet and "env.close()" not in snippet
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(snippet, "docs/tools.md", "exec"), {})
    assert re.fullmatch(r"return -?\d+\.\d\n", printed.getvalue()), printed.getvalue()


def test_bad_input_is_one_line(tmp_path):
    try:
        load_policy(tmp_path / "missing")
    except ToolError as exc:
        assert "no such folder" in str(exc) and "\n" not in str(exc)
    else:
        raise AssertionError("a missing folder loaded")
    result = subprocess.run([sys.executable, "tools/policy.py", str(tmp_path)], cwd=ROOT, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 2 and result.stderr.strip().count("\n") == 0
    assert result.stderr.startswith("error: ") and "not a run folder" in result.stderr
