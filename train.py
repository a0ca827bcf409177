r"""Train R2-Dreamer: ``python train.py --task walker_walk`` (paper §3, Algorithm 1).

    initialise replay, world model, actor, critic (all from zero data)
    repeat until `steps` environment frames:
        act in every env with π on the filtered posterior; store (o_t, a_t, r_t, z_t, h_t)
        once each env has collected more than T + 1 steps' frames, the train ratio's updates:
            sample B × (T+1) slices; one update of the world model and the actor-critic
            write the fresh posteriors back into the replay
        at frame 0 and every `eval_every` frames: evaluate the greedy policy, checkpoint

The settings are ``config.Config``, the hyperparameter sheet (every number of the method, with
its source, and its ``--flag``: ``python train.py --help``). ``train`` is the loop; the
bookkeeping (run folder, resume, checkpoints, signals, logging) is behind ``infra.run.Run``, which
gets the agent and the envs from the factories here (``build_agent``, ``open_envs``): this file
is the one that joins the paper's modules, the envs (``envs``) and the run plumbing (``infra/``).
Importing this file has no side effects.
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import torch

import baselines  # the paper's other representation terms (§4), joined to the agent at its one seam
import config
import envs
import fast
from agent import Agent
# The settings, also importable from here (train.Config, train.parse_args, …):
from config import MODEL_FIELDS, RECIPES, RESUME_MUST_MATCH, SIZES, SUITE_SETTINGS, Config  # noqa: F401
from infra import checkpoint, cli as run_cli
from infra.cli import ConfigError, default_logdir
from infra.device import bf16_is_fast, busy_cores_note, compile_by_default, resolve_device, seed_everything
from infra.dry_run import dry_run
from infra.memory import keep_freed_memory
from infra.run import NonFiniteUpdates, Run, Stopped


def build_agent(cfg: Config, obs_space: dict, action_dim: int, device: torch.device,
                discrete: bool = False) -> Agent:
    """The agent of ``cfg``: the Config's numbers become the modules' keyword arguments
    (``discrete``: the env's actions are one-hot over ``action_dim`` choices)."""
    model = {name: getattr(cfg, name) for name in MODEL_FIELDS}
    model.update(r2_lambda=cfg.r2_lambda, free_nats=cfg.free_nats, unimix=cfg.unimix, bins=cfg.bins,
                 representation=baselines.representation_term(cfg))  # None: R2-Dreamer's L_R2
    behavior = dict(horizon=cfg.horizon, gamma=1 - 1 / cfg.discount_horizon, lam=cfg.return_lambda,
                    entropy=cfg.entropy, slow_fraction=cfg.slow_critic_fraction, slow_every=cfg.slow_critic_every,
                    unimix=cfg.unimix, bins=cfg.bins, ret_decay=cfg.return_decay, ret_low=cfg.return_low,
                    ret_high=cfg.return_high, actor_layers=cfg.actor_layers, critic_layers=cfg.critic_layers,
                    min_std=cfg.min_std, max_std=cfg.max_std)
    names = ("dyn", "rep", "r2", "reward", "cont", "policy", "value", "repval")
    scales = {name: getattr(cfg, f"scale_{name}") for name in names  # a baseline's term replaces L_R2
              if name != "r2" or model["representation"] is None}
    amp = cfg.amp if cfg.amp is not None else bf16_is_fast(device)
    agent = Agent(obs_space, action_dim, discrete, model=model, behavior=behavior, lr=cfg.lr, betas=(cfg.beta1, cfg.beta2),
                  eps=cfg.eps, agc=cfg.agc, agc_pmin=cfg.agc_pmin, warmup=cfg.warmup, amp=amp,
                  loss_scales=scales, transform=baselines.batch_transform(cfg)).to(device)
    if cfg.fast:  # the exact speed rewrites, on this agent's modules and optimiser only (fast/)
        fast.apply(agent)  # before compile_agent: dynamo traces the forms in place
    if cfg.compile if cfg.compile is not None else compile_by_default(device):
        from infra.compile import compile_agent
        compile_agent(agent)
    return agent


# ------------------------------------------------------------------------------- Algorithm 1
def train(cfg: Config) -> dict:
    r"""The loop of Algorithm 1 until ``cfg.steps`` frames; returns the last evaluation's metrics.

    A checkpoint in ``cfg.logdir`` is resumed from (the agent, replay, counters and random
    generators come back; the envs start new episodes). Without a logdir, the run's own folder
    (``infra.cli.default_logdir``): the same command finds it again and resumes.
    """
    named = not cfg.logdir
    if named:
        cfg = dataclasses.replace(cfg, logdir=default_logdir(cfg, RECIPES, SIZES, suite_settings))
    with Run(cfg, build_agent, open_envs, RESUME_MUST_MATCH, frames_per_update_of(cfg)) as run:
        # Said once the run has started, so that a run that cannot start prints its error line alone.
        if named:
            print(f"run folder: {cfg.logdir}", file=sys.stderr)
        announce_protocol(cfg.task)
        if run.complete:
            print(f"the run in {run.logdir} is complete ({run.progress.step} frames): raise --steps to train "
                  "longer", file=sys.stderr)
            return {}
        agent, replay, p = run.agent, run.replay, run.progress
        obs, state = run.obs, agent.initial_state(cfg.envs, run.device)
        frames_per_update = frames_per_update_of(cfg)
        while True:
            # Evaluate the greedy policy at frame 0, every eval_every frames and at the end; checkpoint.
            if run.evaluation_due():
                run.evaluated(evaluate(agent, run.eval_envs, cfg.eval_episodes, run.device, run.stop,
                                       video=cfg.video_size if run.video_due() else 0))
                if p.step >= cfg.steps:
                    break
            run.stop_if_signalled()  # SIGINT/SIGTERM: checkpoint here, then exit
            # Act in every env with π on the filtered posterior; store (o_t, a_t, r_t, z_t, h_t).
            obs_t = run.to_device(obs)
            action, state = agent.act(obs_t, state, explore=True)
            action = action * (~obs_t["is_last"]).unsqueeze(-1)  # zeroed on an episode's last step
            replay.add({**obs_t, "action": action, "stoch": state[0], "deter": state[1]})
            run.collected(obs)  # frames (not those of reset observations), episode returns
            # Train once each env holds more than T + 1 steps' frames: the train ratio's updates.
            if p.step // (cfg.envs * cfg.action_repeat) > cfg.batch_length + 1 and replay.can_sample(cfg.batch_length):
                for _ in range(updates_due(p, frames_per_update, cfg.pretrain)):
                    sample = replay.sample(cfg.batch_size, cfg.batch_length)
                    result = agent.update(run.to_device(sample))  # fast/update.py: nothing read back
                    run.updated(result, sample)  # skips counted, train metrics every log_every frames
                    replay.write_latents(sample, result.stoch, result.deter)  # fresh context latents
            obs = run.train_envs.step(action.cpu().numpy())
        return run.result


def frames_per_update_of(cfg: Config) -> float:
    """Frames collected per update: B·T·repeat / train_ratio (the train ratio counts replayed steps)."""
    return cfg.batch_size * cfg.batch_length * cfg.action_repeat / cfg.train_ratio


def updates_due(progress, frames_per_update: float, pretrain: int = 0) -> int:
    r"""How many updates this iteration owes the train ratio (Algorithm 1; the official schedule).

    Called on every iteration once training has started: the first such iteration does
    ``pretrain`` updates (0 in the paper's runs), the next one 1, and from then on one per
    ``frames_per_update`` = B·T·repeat / train_ratio frames collected since (4 frames: 8 updates
    per iteration of 16 envs × 2 frames), counted like DreamerV3's ``Every``.
    """
    if not progress.training:
        progress.training = True
        return pretrain
    if progress.last_update_frame < 0:
        progress.last_update_frame = float(progress.step)
        return 1
    count = int((progress.step - progress.last_update_frame) / frames_per_update)
    progress.last_update_frame += count * frames_per_update
    return count


def evaluate(agent, env, episodes: int, device: torch.device, stop=None, video: int = 0) -> dict | None:
    r"""Mean return (its standard deviation over the episodes, the Meta-World success rate, and the
    env's ``log_*`` statistics at each episode's end) of the greedy policy over ``episodes`` (paper §4).

    Runs rounds of one episode per env; after its first is_last an env's later data is ignored.
    (Env i of n plays episodes i, n + i, …: the Distracting Control Suite's evaluation envs give
    episode k its fixed distractions by this order, suites/distracting.py.)
    With ``video`` > 0 the first episode of env 0 is returned too: ``frames`` (T, H, W, 3), the
    agent's observations (pixel runs), and ``renders`` (T, video, video, 3), the same states drawn
    larger by ``env.render(video)`` (uint8).
    Returns None as soon as ``stop.signal`` is set (the run is being stopped).
    """
    returns, lengths, successes, frames, renders = [], [], [], [], []
    stats = {key: [] for key in getattr(env, "log_keys", ())}
    while len(returns) < episodes:
        obs = env.reset()
        state = agent.initial_state(env.num_envs, device)
        score = np.zeros(env.num_envs)
        length = np.zeros(env.num_envs, dtype=np.int64)
        success = np.zeros(env.num_envs, dtype=bool)
        done = np.zeros(env.num_envs, dtype=bool)
        final = {key: np.zeros(env.num_envs) for key in stats}
        while not done.all():
            if stop is not None and stop.signal is not None:
                return None
            if video and not returns and not done[0]:
                frames += [obs["image"][0]] if "image" in obs else []
                renders.append(env.render(video)[0])
            action, state = agent.act({k: torch.as_tensor(v, device=device) for k, v in obs.items()}, state,
                                      explore=False)
            obs = env.step(action.cpu().numpy())
            live = ~done
            score[live] += obs["reward"][live]
            length[live] += 1
            if "success" in obs:
                success[live] |= obs["success"][live]
            for key in stats:  # an episode's statistics as its last step reports them
                final[key][live] = obs[key][live]
            done |= obs["is_last"]
        take = min(env.num_envs, episodes - len(returns))
        returns += score[:take].tolist()
        lengths += length[:take].tolist()
        successes += success[:take].tolist()
        for key in stats:
            stats[key] += final[key][:take].tolist()
    result = {"eval/return": float(np.mean(returns)), "eval/return_std": float(np.std(returns)),
              "eval/length": float(np.mean(lengths)),
              **{f"eval/{key}": float(np.mean(values)) for key, values in stats.items()}}
    if "success" in obs:
        result["eval/success"] = float(np.mean(successes))
    if renders:
        result["frames"], result["renders"] = (np.stack(frames) if frames else None), np.stack(renders)
    return result


# ------------------------------------------------------------------------------- the envs and the settings
def open_envs(cfg: Config, seed: int, count: int, evaluation: bool = False) -> envs.VectorEnv:
    """``count`` envs of the run's task, env i seeded seed + i, with the run's env settings
    (``envs.env_kwargs``). ``evaluation``: the envs of ``evaluate``, whose episode k the
    Distracting Control Suite distracts alike in every evaluation (suites/distracting.py)."""
    schedule = (seed, count, cfg.eval_episodes) if evaluation else None
    return envs.VectorEnv(cfg.task, seed, count, **envs.env_kwargs(cfg, schedule))


def suite_settings(task: str) -> dict:
    """The benchmark protocol of ``task``'s suite (``config.SUITE_SETTINGS``; {} for DMC)."""
    return config.suite_settings(task, envs.check_task)


def parse_args(argv=None) -> Config:
    """``config.parse_args`` with the task names of ``envs`` (the suite protocols, ``--list-tasks``)."""
    return config.parse_args(argv, suite_of=envs.check_task, list_tasks=envs.list_tasks)


def check_config(cfg: Config, model_fields=MODEL_FIELDS) -> None:
    """ConfigError (one line) for settings that cannot work, the task's own among them (``envs.check_config``)."""
    run_cli.check_config(cfg, model_fields, check_task=envs.check_config)


# ------------------------------------------------------------------------------- entry points
def main(cfg: Config) -> dict:
    """Check ``cfg``, set up the process (threads, allocator, seeds), then train or dry-run."""
    check_config(cfg, MODEL_FIELDS)
    try:
        envs.check_installed(cfg.task)  # a missing extra is one line, before anything starts
    except ImportError as exc:
        raise ConfigError(str(exc)) from None
    device = resolve_device(cfg.device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if note := busy_cores_note(cfg.threads, device):  # two runs at a thread per core fight over the cores
        print(note, file=sys.stderr)
    if device.type == "cpu" and cfg.fast and cfg.keep_freed_memory:
        keep_freed_memory()
    seed_everything(cfg.seed)
    if cfg.dry_run:
        result = dry_run(cfg, build_agent, open_envs)
        announce_protocol(cfg.task)  # after it, so that a dry run that fails prints its error line alone
        return result
    return train(cfg)


def announce_protocol(task: str) -> None:
    """Print the benchmark protocol of ``task``'s suite, if any: it differs from the DMC defaults of --help."""
    protocol = suite_settings(task)
    if protocol:
        print(f"benchmark protocol of {task}: " + ", ".join(f"{k} {v}" for k, v in protocol.items())
              + " (a --recipe and explicit flags override it)", file=sys.stderr)


def cli(argv=None) -> int:
    """Command-line entry: one `error:` line on stderr and exit code 2 for bad input, 3 when the
    updates stay non-finite, 128 + signal after a checkpointing stop by SIGINT/SIGTERM."""
    try:
        main(parse_args(argv))
    except (ConfigError, checkpoint.CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except NonFiniteUpdates as exc:
        print(f"\nerror: {exc}", file=sys.stderr)
        return 3
    except Stopped as exc:
        print(f"\n{exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("\ninterrupted (no checkpoint written since the last one)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(cli())
