r"""The run's envs: started through the caller's factory (``infra`` never imports ``envs`` or a
suite), their failures to start as one line, the seed of env 0 after a resume, and how many envs
an evaluation opens."""

from __future__ import annotations

import contextlib
import math

import numpy as np

from infra.cli import ConfigError
from infra.signals import IgnoreStopSignals


@contextlib.contextmanager
def env_setup_errors():
    """A failure to start the envs or render their first frame (suites/rendering.py says which
    packages or MUJOCO_GL a missing rendering backend needs, in one line) becomes a ConfigError."""
    try:
        yield
    except (ValueError, RuntimeError, ImportError, OSError) as exc:
        raise ConfigError((str(exc).strip().splitlines() or [type(exc).__name__])[0]) from None


def start_envs(open_envs, cfg, seed: int, count: int, evaluation: bool = False):
    """``open_envs(cfg, seed, count, evaluation)`` (env i seeded seed + i; ``evaluation``: the envs
    of ``train.evaluate``) with its worker processes ignoring SIGINT and SIGTERM (the main
    process checkpoints, then closes them), and a failure to start as one line (ConfigError)."""
    with env_setup_errors(), IgnoreStopSignals():
        return open_envs(cfg, seed, count, evaluation=evaluation)


def eval_env_count(episodes: int, envs: int) -> int:
    """How many envs an evaluation of ``episodes`` opens: it plays rounds of one episode per env.

    The smallest count from min(episodes, envs) up to 2·envs that divides ``episodes`` (no
    episode played only to be dropped: 10 episodes with 4 envs take 5 envs and 2 rounds, not 4
    envs and 3 rounds of which 2 episodes are wasted); where none does, the fewest envs that
    play the same number of rounds as min(episodes, envs) (9 episodes, 4 envs: 3 rounds of 3).
    """
    low = min(episodes, envs)
    rounds = math.ceil(episodes / low)
    return next((n for n in range(low, min(episodes, 2 * envs) + 1) if episodes % n == 0),
                math.ceil(episodes / rounds))


def env_seed(cfg, step: int) -> int:
    """Seed of env 0: ``seed`` for a fresh run. The envs' state cannot be checkpointed, so a run
    resumed at frame ``step`` starts new episodes, from a seed drawn from (seed, step) so that
    it does not replay the episodes the run began with."""
    if step == 0:
        return cfg.seed
    return int(np.random.SeedSequence([cfg.seed, step]).generate_state(1)[0] % 2**30)
