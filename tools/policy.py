r"""A trained run's greedy policy, for use in another program: ``load_policy(run_folder)``.

    from tools.policy import load_policy

    policy = load_policy("runs/walker_stand/pixels-r2-small-cpu-seed0")
    env = policy.make_env(seed=1)            # the run's task, made as train.py makes it
    obs, total = env.reset(), 0.0
    while not obs["is_last"]:
        obs = env.step(policy.act(obs))      # the filtered posterior is kept between calls
        total += float(obs["reward"])

``act`` takes one env's observation dict (the format of ``envs.py``: ``image`` and/or ``state``,
``is_first``, ...; no leading env dimension) and returns the action that env takes: (A,) in
[−1, 1] for continuous tasks, a one-hot (A,) for discrete ones (``int(action.argmax())`` is the
index). Its recurrent state (z, h, a_{t−1}) resets on an observation with ``is_first`` and on
``reset()``. The action is the mode of π on the filtered posterior, as ``train.evaluate`` takes
it (paper §3). Only the weights are read from the checkpoint: no replay, no optimiser state.

As a command, it plays a few greedy episodes and prints their returns (a check that the run
loads; ``tools/evaluate.py`` is the evaluation with intervals):

    python tools/policy.py RUN_FOLDER [--episodes 1] [--seed 1] [--device cpu]
"""

from __future__ import annotations

import argparse
import os
import sys

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from tools._common import ToolError  # noqa: E402
from tools._run import load_run, make_env  # noqa: E402


class Policy:
    """The greedy policy of a loaded run: ``act(obs) → action`` with the recurrent state kept.

    Attributes:
        cfg: the run's ``train.Config``; agent: its ``agent.Agent`` (eval mode, on ``device``);
        obs_space, action_dim, discrete: the task's.
    """

    def __init__(self, cfg, agent, obs_space: dict, action_dim: int, discrete: bool, device: torch.device):
        self.cfg, self.agent, self.device = cfg, agent, device
        self.obs_space, self.action_dim, self.discrete = obs_space, action_dim, discrete
        self.state = None

    def reset(self) -> None:
        """Forget the episode: the next ``act`` starts from the zero latent."""
        self.state = None

    @torch.no_grad()
    def act(self, obs: dict) -> np.ndarray:
        """One env's observation dict → its action (A,) as float32 (see the module docstring)."""
        missing = sorted(set(self.obs_space) - set(obs))
        if missing:
            raise ValueError(f"the observation lacks {', '.join(missing)}: this policy reads "
                             f"{', '.join(sorted(self.obs_space))} (the format of envs.py)")
        first = bool(obs.get("is_first", False)) or self.state is None
        if self.state is None:
            self.state = self.agent.initial_state(1, self.device)
        batch = {name: torch.as_tensor(np.asarray(obs[name]))[None].to(self.device) for name in self.obs_space}
        batch["is_first"] = torch.tensor([first], device=self.device)
        action, self.state = self.agent.act(batch, self.state, explore=False)
        return action[0].float().cpu().numpy()

    def make_env(self, seed: int = 1):
        """One env of the run's task, with the run's observation, size, action repeat and
        distraction settings (as train.py makes its envs)."""
        return make_env(self.cfg, seed)


def load_policy(path, device: str = "cpu") -> Policy:
    """The greedy policy of the run folder ``path`` (train.py's ``--logdir``) from its
    config.json and checkpoint.pt; ``device``: cpu, cuda, cuda:N or auto. Raises
    ``tools._common.ToolError`` (one line) for a folder that is not a run with a checkpoint."""
    run = load_run(path, device=device)
    policy = Policy(run.cfg, run.agent, run.obs_space, run.action_dim, bool(run.agent.discrete), run.device)
    run.saved = None  # the checkpoint's optimiser state and replay ring are not kept
    return policy


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Load a run's greedy policy and play a few episodes with it.")
    parser.add_argument("run", help="a run folder (train.py's --logdir) with a checkpoint.pt")
    parser.add_argument("--episodes", type=int, default=1, help="episodes to play (default 1)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the env (default 1)")
    parser.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N or auto")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")
    try:
        policy = load_policy(args.run, args.device)
        env = policy.make_env(args.seed)
    except ToolError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        for episode in range(args.episodes):
            obs, total, steps = env.reset(), 0.0, 0
            policy.reset()
            while not obs["is_last"]:
                obs = env.step(policy.act(obs))
                total += float(obs["reward"])
                steps += 1
            print(f"episode {episode}: return {total:.1f} over {steps} steps")
    finally:
        env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
