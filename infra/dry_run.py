r"""``--dry-run``: build everything, render one observation, time two updates on a batch made of
it, and stop (a non-finite loss fails it), without a run folder."""

from __future__ import annotations

import math
import sys
import time

from infra.device import resolve_device, to_device
from infra.run import NonFiniteUpdates, report_model
from infra.run_envs import env_setup_errors, start_envs
from replay import Replay, replay_spec


def dry_run(cfg, build_agent, open_envs) -> dict:
    """Render one observation, run two full updates on a batch made of it, report the time of
    each (the first includes one-time allocation); NonFiniteUpdates if a loss is not finite.

    Args:
        cfg: the run's ``config.Config``.
        build_agent: callable(cfg, obs_space, action_dim, device, discrete) → Agent.
        open_envs: callable(cfg, seed, count, evaluation=False) → a vector env of the task.
    """
    device = resolve_device(cfg.device)
    env = start_envs(open_envs, cfg, cfg.seed, 1)
    try:
        with env_setup_errors():
            obs = env.reset()
    finally:
        env.close()
    agent = build_agent(cfg, env.obs_space, env.action_dim, device, env.discrete)
    report_model(cfg, agent)
    spec = replay_spec(env.obs_space, env.action_dim, cfg.stoch, cfg.classes, cfg.deter)
    if "image" in obs:
        image = obs["image"][0]
        print(f"rendered one observation: image {image.shape} {image.dtype}, mean {image.mean():.1f}", file=sys.stderr)
    replay = Replay(cfg.batch_length + 1, 1, spec, device=device, seed=cfg.seed)
    state = agent.initial_state(1, device)
    obs_t = to_device(obs, device)
    for _ in range(cfg.batch_length + 1):
        action, state = agent.act(obs_t, state)
        replay.add({**obs_t, "action": action, "stoch": state[0], "deter": state[1]})
    sample = replay.sample(cfg.batch_size, cfg.batch_length)
    times = []
    for _ in range(2):  # the first update includes one-time allocation (and compilation)
        start = time.perf_counter()
        metrics = agent.update(sample).floats()  # floats(): the time includes the device's work
        times.append(time.perf_counter() - start)
    print(f"update time: first {times[0]:.2f} s, second {times[1]:.2f} s "
          f"(B={cfg.batch_size}, T={cfg.batch_length}, device {device}); loss {metrics['loss/total']:.3f}",
          file=sys.stderr)
    bad = sorted(name for name, value in metrics.items() if name.startswith("loss/") and not math.isfinite(float(value)))
    if bad or not bool(metrics["opt/finite"]):
        raise NonFiniteUpdates(f"the dry run's update is not finite ({', '.join(bad) or 'gradient'}): "
                               "check the settings (a --lr or loss scale too large?)")
    return {"update_seconds": times[-1], **metrics}
