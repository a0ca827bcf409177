r"""Train R2-Dreamer: ``python train.py --task walker_walk`` (paper §3, Algorithm 1).

    initialise replay, world model, actor, critic (all from zero data)
    repeat until `steps` environment frames:
        act in every env with π on the filtered posterior; store (o_t, a_t, r_t, z_t, h_t)
        once each env has collected more than T + 1 steps' frames, the train ratio's updates:
            sample B × (T+1) slices; one update of the world model and the actor-critic
            write the fresh posteriors back into the replay
        at frame 0 and every `eval_every` frames: evaluate the greedy policy, checkpoint

``Config`` below is the hyperparameter sheet: every number of the method is a field, grouped by
the paper's sections with its source, and a ``--flag`` (``python train.py --help``); the
``--size`` preset is applied before explicit flags. ``train`` is the loop; the bookkeeping
(run folder, resume, checkpoints, signals, logging) is behind ``infra.run.Run``. Importing this
file has no side effects.
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import torch

import fast
from agent import Agent
from infra import checkpoint
from infra.cli import ConfigError, check_config, default_logdir, field, parse_args as _parse_args
from infra.memory import keep_freed_memory
from infra.run import NonFiniteUpdates, Run, Stopped, bf16_is_fast, dry_run, resolve_device, seed_everything

# Model sizes (paper §4, as DreamerV3's; the official size presets). `debug` is a tiny model for
# tests and smoke runs; neither it nor `small` is a size of the paper.
SIZES = {
    "debug": dict(deter=64, hidden=32, stoch=8, classes=4, blocks=4, depth=4, units=32),
    # `small`: a CPU preset (not the paper's), trained with --lr 3e-4 --warmup 100 (docs/results.md).
    "small": dict(deter=512, hidden=128, stoch=16, classes=8, blocks=4, depth=8, units=128),
    "12M": dict(deter=2048, hidden=256, stoch=32, classes=16, blocks=8, depth=16, units=256),
    "25M": dict(deter=3072, hidden=384, stoch=32, classes=24, blocks=8, depth=24, units=384),
    "50M": dict(deter=4096, hidden=512, stoch=32, classes=32, blocks=8, depth=32, units=512),
    "100M": dict(deter=6144, hidden=768, stoch=32, classes=48, blocks=8, depth=48, units=768),
    "200M": dict(deter=8192, hidden=1024, stoch=32, classes=64, blocks=8, depth=64, units=1024),
    "400M": dict(deter=12288, hidden=1536, stoch=32, classes=96, blocks=8, depth=96, units=1536),
}
MODEL_FIELDS = ("deter", "hidden", "stoch", "classes", "blocks", "depth", "units")
# Recipes: named sets of settings, applied before the --size preset and the explicit flags (which
# win). `paper` is the paper's protocol (the defaults); `cpu` learns a DMC pixel task visibly in
# one to two hours on two CPU cores; `smoke` runs the whole loop (collection, updates, evaluation,
# checkpoint) in about two minutes. Neither `cpu` nor `smoke` is a setting of the paper
# (docs/results.md: what they change and what they learn). `cpu` keeps DreamerPro's prototype
# freeze at the paper's share of a run (10,000 of 252,500 updates, 4 %; a 20k-40k-frame cpu run
# makes 1,250-2,500 updates): 100 updates, not the 10,000 that would outlast the whole run.
RECIPES = {
    "paper": {},
    "cpu": dict(size="small", steps=20_000, envs=4, train_ratio=64, batch_length=32, lr=3e-4, warmup=100,
                eval_every=5_000, replay_capacity=100_000, pro_freeze=100, threads=1),
    "smoke": dict(size="debug", steps=1_000, envs=1, train_ratio=32, batch_size=8, batch_length=16, warmup=10,
                  eval_every=1_000, eval_episodes=1, log_every=250, replay_capacity=5_000, video_every=0, threads=1),
}
# Benchmark protocols that differ from the defaults (DMC's), applied when a task of the suite is
# chosen, before the recipe, the --size preset and the flags: the official code's env configs and run
# scripts (docs/benchmarks.md). Memory Maze's 100M frames are a cluster's budget.
SUITE_SETTINGS = {
    "atari": dict(steps=410_000, envs=1, action_repeat=4, train_ratio=128, eval_episodes=100, size="200M"),
    "crafter": dict(steps=1_010_000, envs=1, action_repeat=1, train_ratio=512, size="200M"),
    "memorymaze": dict(steps=100_100_000, envs=1, action_repeat=2, train_ratio=512),
}


def suite_settings(task: str) -> dict:
    """The benchmark protocol of ``task``'s suite ({} for DMC, Meta-World and unknown names)."""
    import envs
    try:
        return SUITE_SETTINGS.get(envs.check_task(task), {})
    except ValueError:
        return {}


# A resumed run must agree with its checkpoint on these; other settings (steps, eval_every, lr…) may change.
RESUME_MUST_MATCH = ("task", "obs", "size", "rep_loss", "image_size", "envs", "action_repeat", *MODEL_FIELDS)


@dataclasses.dataclass(frozen=True)
class Config:
    """Every setting of a run. Defaults: the paper's DMC runs (the official dmc_vision, size12M)."""

    # --- the run --------------------------------------------------------------------------------
    recipe: str = field("paper", "named settings: paper (the paper's runs), cpu (learns in 1–2 hours on "
                        "2 CPU cores) or smoke (the whole loop in about two minutes); explicit flags win",
                        choices=tuple(RECIPES))
    task: str = field("walker_walk", "task name; --list-tasks prints them all")
    obs: str = field("pixels", "observation type", choices=("pixels", "state"))
    steps: int = field(1_010_000, "environment frames to train for (action repeat included)")
    seed: int = field(0, "random seed; env i gets seed + i")
    logdir: str = field("", "run folder (default: runs/<task>/<obs>-<rep loss>-<size>-seed<seed>…, one per run: "
                        "the same command resumes; docs/runs.md)")
    device: str = field("auto", "auto, cpu, cuda or cuda:N")
    envs: int = field(16, "parallel training environments (separate processes)")
    eval_every: int = field(10_000, "frames between evaluations (also at frame 0)")
    eval_episodes: int = field(10, "greedy episodes per evaluation")
    log_every: int = field(5_000, "frames between train metric logs")
    # --- data and the train ratio (paper §3, Algorithm 1) ---------------------------------------
    train_ratio: int = field(512, "replayed steps per agent step: one update per B·T·repeat/ratio frames")
    batch_size: int = field(16, "B, replay sequences per update")
    batch_length: int = field(64, "T, steps per replay sequence")
    action_repeat: int = field(2, "frames per agent step")
    image_size: int = field(64, "rendered image side (a multiple of 16; the paper uses 64)")
    replay_capacity: int = field(500_000, "replay transitions kept (about 22 KB each at 12M)")
    pretrain: int = field(0, "updates at the first training iteration (the official pretrain)")
    # --- world model and representation (paper §2–3) --------------------------------------------
    rep_loss: str = field("r2", "representation loss: r2 (R2-Dreamer), dreamer (DreamerV3's decoder), "
                          "infonce (Dreamer-InfoNCE) or dreamerpro (DreamerPro); paper §4",
                          choices=("r2", "dreamer", "infonce", "dreamerpro"))
    augment: str = field("none", "shift: train on images shifted by up to --shift-pad px (the augmentation "
                         "ablation, paper §5)", choices=("none", "shift"))
    shift_pad: int = field(3, "largest shift in pixels, of --augment shift and of DreamerPro's two views")
    r2_lambda: float = field(5e-4, "λ, weight of the off-diagonal term of L_R2 (paper §2)")
    free_nats: float = field(1.0, "KL free bits, in nats (DreamerV3)")
    unimix: float = field(0.01, "uniform mixture of the latent and discrete-action categoricals (DreamerV3)")
    bins: int = field(255, "two-hot bins of the reward and critic heads (DreamerV3)")
    # --- loss scales (paper §3: L = Σ scale · term) ---------------------------------------------
    scale_dyn: float = field(1.0, "scale of L_dyn, KL(sg(q) ‖ p)")
    scale_rep: float = field(0.1, "scale of L_rep, KL(q ‖ sg(p))")
    scale_r2: float = field(0.05, "scale of L_R2 (paper §2)")
    scale_reward: float = field(1.0, "scale of the reward NLL")
    scale_cont: float = field(1.0, "scale of the continue NLL")
    scale_policy: float = field(1.0, "scale of the actor loss")
    scale_value: float = field(1.0, "scale of the critic loss on imagination")
    scale_repval: float = field(0.3, "scale of the critic loss on replay (official repval)")
    # --- behaviour learning in imagination (paper §3; DreamerV3) --------------------------------
    horizon: int = field(15, "imagination horizon H")
    discount_horizon: float = field(333.0, "γ = 1 − 1/discount_horizon")
    return_lambda: float = field(0.95, "λ of the λ-returns")
    entropy: float = field(3e-4, "η, actor entropy bonus")
    actor_layers: int = field(3, "hidden layers of the actor MLP")
    critic_layers: int = field(3, "hidden layers of the critic MLP")
    min_std: float = field(0.1, "smallest std of the bounded-normal policy")
    max_std: float = field(1.0, "largest std of the bounded-normal policy")
    slow_critic_fraction: float = field(0.02, "slow critic θ' ← f θ + (1 − f) θ'")
    slow_critic_every: int = field(1, "updates between slow-critic steps")
    return_low: float = field(0.05, "lower percentile of the return scale S")
    return_high: float = field(0.95, "upper percentile of the return scale S")
    return_decay: float = field(0.99, "EMA decay of the return percentiles")
    # --- DreamerPro, the prototype baseline (paper §4; its official settings) ------------------
    pro_prototypes: int = field(2500, "DreamerPro: number of prototypes")
    pro_dim: int = field(32, "DreamerPro: prototype dimension")
    pro_temperature: float = field(0.1, "DreamerPro: softmax temperature of the prototype scores")
    pro_sinkhorn_eps: float = field(0.05, "DreamerPro: Sinkhorn-Knopp ε")
    pro_sinkhorn_iters: int = field(3, "DreamerPro: Sinkhorn-Knopp iterations")
    pro_ema: float = field(0.05, "DreamerPro: EMA fraction of the target encoder and projection")
    pro_freeze: int = field(10_000, "DreamerPro: updates during which the prototypes are frozen")
    # --- optimisation (paper §3) ----------------------------------------------------------------
    lr: float = field(4e-5, "LaProp learning rate (one for all modules)")
    beta1: float = field(0.9, "LaProp β₁")
    beta2: float = field(0.999, "LaProp β₂")
    eps: float = field(1e-20, "LaProp ε")
    agc: float = field(0.3, "adaptive gradient clipping: ‖g‖ ≤ agc · max(‖θ‖, agc_pmin) per tensor")
    agc_pmin: float = field(1e-3, "the smallest ‖θ‖ AGC uses")
    warmup: int = field(1000, "updates of linear learning-rate warm-up")
    # --- model sizes: filled from the --size preset unless given (paper §4) ----------------------
    size: str = field("12M", "model size preset", choices=tuple(SIZES))
    deter: int = field(2048, "RSSM deterministic size D")
    hidden: int = field(256, "RSSM hidden width")
    stoch: int = field(32, "latent variables S")
    classes: int = field(16, "classes per latent variable K")
    blocks: int = field(8, "block-GRU blocks G")
    depth: int = field(16, "CNN depth (channels of the first stage / 2)")
    units: int = field(256, "MLP width U")
    # --- engineering: the same method, faster or safer (docs/speed.md, docs/runs.md) -------------
    threads: int = field(0, "torch threads of the update (0: torch's default, one per core); with several runs "
                         "on one machine give each cores / runs (tools/sweep.py --local does)")
    fast: bool = field(True, "exact speed rewrites (fast/; --no-fast runs the plain forms the code defines)")
    compile: bool | None = field(None, "torch.compile the model (default: on for CUDA)")
    amp: bool | None = field(None, "bf16 autocast for the update (default: on for CUDA and for CPUs with bf16 "
                             "matrix units, AMX or AVX512-BF16; off otherwise, where it is slower)")
    replay_on_device: bool = field(True, "keep the replay on the training device (GPU memory on CUDA); "
                                   "--no-replay-on-device keeps it in host memory and copies each batch")
    keep_freed_memory: bool = field(True, "CPU: glibc keeps freed buffers for the next update (~1.3x faster updates here)")
    fast_render: bool = field(False, "MuJoCo: no shadows/AA/reflections (faster, changes the images)")
    video_every: int = field(10, "write a video of one eval episode every N evaluations (0: never)")
    video_size: int = field(256, "pixels of the larger render beside the agent's view in the videos")
    dry_run: bool = field(False, "build everything, render one observation, time two updates on a batch of it, "
                          "exit (fails if a loss is not finite)")
    max_skips: int = field(10, "stop after this many consecutive updates with a non-finite loss or gradient")
    # --- Distracting Control Suite (docs/benchmarks.md) ------------------------------------------
    distraction: str = field("color,camera", "dcs_<task> only: distraction types, comma-separated: color, camera, "
                             "background (needs --distraction-videos), or none")
    distraction_difficulty: str = field("easy", "dcs_<task> only: the suite's preset: the colour range, camera "
                                        "angles and zoom, background videos grow with it",
                                        choices=("easy", "medium", "hard"))
    distraction_dynamic: bool = field(False, "dcs_<task> only: distractions also move within an episode (colour "
                                      "and camera random walks, the background video plays), not only at resets")
    distraction_videos: str = field("", "dcs_<task> only: folder of background videos, <video>/<frame>.jpg: DAVIS "
                                    "2017's JPEGImages/480p (default: none)")


def build_agent(cfg: Config, obs_space: dict, action_dim: int, device: torch.device,
                discrete: bool = False) -> Agent:
    """The agent of ``cfg``: the Config's numbers become the modules' keyword arguments
    (``discrete``: the env's actions are one-hot over ``action_dim`` choices)."""
    model = {name: getattr(cfg, name) for name in MODEL_FIELDS}
    model.update(rep_loss=cfg.rep_loss, r2_lambda=cfg.r2_lambda, free_nats=cfg.free_nats, unimix=cfg.unimix,
                 bins=cfg.bins)
    if cfg.rep_loss == "dreamerpro":
        model["dreamerpro"] = dict(num_prototypes=cfg.pro_prototypes, proto_dim=cfg.pro_dim,
                                   temperature=cfg.pro_temperature, sinkhorn_eps=cfg.pro_sinkhorn_eps,
                                   sinkhorn_iters=cfg.pro_sinkhorn_iters, ema_fraction=cfg.pro_ema,
                                   freeze_prototypes=cfg.pro_freeze, shift=cfg.shift_pad)
    behavior = dict(horizon=cfg.horizon, gamma=1 - 1 / cfg.discount_horizon, lam=cfg.return_lambda,
                    entropy=cfg.entropy, slow_fraction=cfg.slow_critic_fraction, slow_every=cfg.slow_critic_every,
                    unimix=cfg.unimix, bins=cfg.bins, ret_decay=cfg.return_decay, ret_low=cfg.return_low,
                    ret_high=cfg.return_high, actor_layers=cfg.actor_layers, critic_layers=cfg.critic_layers,
                    min_std=cfg.min_std, max_std=cfg.max_std)
    names = ("dyn", "rep", "r2", "reward", "cont", "policy", "value", "repval")
    scales = {name: getattr(cfg, f"scale_{name}") for name in names if not (name == "r2" and cfg.rep_loss != "r2")}
    amp = cfg.amp if cfg.amp is not None else bf16_is_fast(device)
    agent = Agent(obs_space, action_dim, discrete, model=model, behavior=behavior, lr=cfg.lr, betas=(cfg.beta1, cfg.beta2),
                  eps=cfg.eps, agc=cfg.agc, agc_pmin=cfg.agc_pmin, warmup=cfg.warmup, amp=amp,
                  loss_scales=scales, augment=cfg.augment, shift_pad=cfg.shift_pad).to(device)
    if cfg.compile if cfg.compile is not None else device.type == "cuda":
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
    if not cfg.logdir:
        cfg = dataclasses.replace(cfg, logdir=default_logdir(cfg, RECIPES, SIZES, suite_settings))
        print(f"run folder: {cfg.logdir}", file=sys.stderr)
    with Run(cfg, build_agent, RESUME_MUST_MATCH) as run:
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
                    metrics, stoch, deter = agent.update(run.to_device(sample))
                    if run.updated(metrics, sample):  # False: skipped for a NaN/Inf (counted)
                        replay.write_latents(sample, stoch, deter)  # fresh context latents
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
    r"""Mean return (and Meta-World success rate, and the env's ``log_*`` statistics at each
    episode's end) of the greedy policy over ``episodes`` (paper §4).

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
    result = {"eval/return": float(np.mean(returns)), "eval/length": float(np.mean(lengths)),
              **{f"eval/{key}": float(np.mean(values)) for key, values in stats.items()}}
    if "success" in obs:
        result["eval/success"] = float(np.mean(successes))
    if renders:
        result["frames"], result["renders"] = (np.stack(frames) if frames else None), np.stack(renders)
    return result


# ------------------------------------------------------------------------------- entry points
def parse_args(argv=None) -> Config:
    """Config from the command line: defaults, the task suite's protocol (``SUITE_SETTINGS``), the
    --recipe, the --size preset, then the flags."""
    def list_tasks(args):
        if args.get("list_tasks"):
            import envs
            print(envs.list_tasks())
            raise SystemExit(0)
    return _parse_args(Config, SIZES, MODEL_FIELDS, argv, "Train R2-Dreamer.", extra=list_tasks, recipes=RECIPES,
                       protocols=suite_settings)


def main(cfg: Config) -> dict:
    """Check ``cfg``, set up the process (fast forms, allocator, seeds), then train or dry-run."""
    check_config(cfg, MODEL_FIELDS)
    device = resolve_device(cfg.device)
    fast.enable(cfg.fast)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if device.type == "cpu" and cfg.fast and cfg.keep_freed_memory:
        keep_freed_memory()
    seed_everything(cfg.seed)
    protocol = suite_settings(cfg.task)
    if protocol:  # shown, since they differ from the DMC defaults of --help
        print(f"benchmark protocol of {cfg.task}: " + ", ".join(f"{k} {v}" for k, v in protocol.items())
              + " (a --recipe and explicit flags override it)", file=sys.stderr)
    if cfg.dry_run:
        return dry_run(cfg, build_agent)
    return train(cfg)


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
