r"""Train R2-Dreamer: ``python train.py --task walker_walk`` (paper Algorithm 1, SPEC §9).

    initialise replay, world model, actor, critic (all from zero data)
    repeat until `steps` environment frames:
        act in every env with π on the filtered posterior; store (o_t, a_t, r_t, z_t, h_t)
        every B·T·repeat/train_ratio frames (once 66 iterations are collected):
            sample B × (T+1) slices; one update of the world model and the actor-critic
            write the fresh posteriors back into the replay
        at frame 0 and every `eval_every` frames: evaluate the greedy policy, checkpoint

Everything configurable lives in the frozen ``Config`` below; ``--flags`` are generated from its
fields, and the ``--size`` preset is applied before explicit flags. Importing this file has no
side effects.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch

# Model sizes (SPEC §11). `debug` is a tiny model for tests and CPU smoke runs.
SIZES = {
    "debug": dict(deter=64, hidden=32, stoch=8, classes=4, blocks=4, depth=4, units=32),
    "12M": dict(deter=2048, hidden=256, stoch=32, classes=16, blocks=8, depth=16, units=256),
    "25M": dict(deter=3072, hidden=384, stoch=32, classes=24, blocks=8, depth=24, units=384),
    "50M": dict(deter=4096, hidden=512, stoch=32, classes=32, blocks=8, depth=32, units=512),
    "100M": dict(deter=6144, hidden=768, stoch=32, classes=48, blocks=8, depth=48, units=768),
    "200M": dict(deter=8192, hidden=1024, stoch=32, classes=64, blocks=8, depth=64, units=1024),
    "400M": dict(deter=12288, hidden=1536, stoch=32, classes=96, blocks=8, depth=96, units=1536),
}
MODEL_FIELDS = ("deter", "hidden", "stoch", "classes", "blocks", "depth", "units")


def _field(default, help_text, **kw):
    return dataclasses.field(default=default, metadata={"help": help_text, **kw})


@dataclasses.dataclass(frozen=True)
class Config:
    """Every hyperparameter of a run (defaults: the official dmc_vision / size12M config)."""

    task: str = _field("walker_walk", "task name; --list-tasks prints them all")
    obs: str = _field("pixels", "observation type", choices=("pixels", "state"))
    size: str = _field("12M", "model size preset", choices=tuple(SIZES))
    steps: int = _field(1_010_000, "environment frames to train for (action repeat included)")
    seed: int = _field(0, "random seed; env i gets seed + i")
    logdir: str = _field("", "run folder (default runs/<task>/<timestamp>)")
    device: str = _field("auto", "auto, cpu, cuda or cuda:N")
    envs: int = _field(16, "parallel training environments (separate processes)")
    train_ratio: int = _field(512, "replayed steps per agent step (SPEC §9)")
    batch_size: int = _field(16, "B, replay sequences per update")
    batch_length: int = _field(64, "T, steps per replay sequence")
    action_repeat: int = _field(2, "frames per agent step")
    image_size: int = _field(64, "rendered image side (a multiple of 16; the paper uses 64)")
    eval_every: int = _field(10_000, "frames between evaluations (also at frame 0)")
    eval_episodes: int = _field(10, "greedy episodes per evaluation")
    log_every: int = _field(5_000, "frames between train metric logs")
    replay_capacity: int = _field(500_000, "replay transitions kept (about 22 KB each at 12M)")
    lr: float = _field(4e-5, "LaProp learning rate (one for all modules)")
    warmup: int = _field(1000, "updates of linear learning-rate warm-up")
    horizon: int = _field(15, "imagination horizon H")
    rep_loss: str = _field("r2", "representation loss: r2 (R2-Dreamer) or dreamer (DreamerV3 decoder baseline)",
                           choices=("r2", "dreamer"))
    fast_render: bool = _field(False, "MuJoCo: no shadows/AA/reflections (faster, changes the images)")
    compile: bool | None = _field(None, "torch.compile the model (default: on for CUDA)")
    amp: bool | None = _field(None, "bf16 autocast for the update (default: on for CUDA)")
    dry_run: bool = _field(False, "build everything, render one observation, run one update, exit")
    # Model sizes: filled from the --size preset unless given explicitly.
    deter: int = _field(2048, "RSSM deterministic size D")
    hidden: int = _field(256, "RSSM hidden width")
    stoch: int = _field(32, "latent variables S")
    classes: int = _field(16, "classes per latent variable K")
    blocks: int = _field(8, "block-GRU blocks G")
    depth: int = _field(16, "CNN depth (channels of the first stage / 2)")
    units: int = _field(256, "MLP width U")


class ConfigError(ValueError):
    """A bad command line or config; printed as one line, without a traceback."""


def check_config(cfg: Config) -> None:
    """Raise ConfigError with one clear line for a value that cannot work."""
    positive = ("steps", "envs", "train_ratio", "batch_size", "batch_length", "action_repeat", "image_size",
                "eval_every", "eval_episodes", "log_every", "replay_capacity", "horizon", "warmup", *MODEL_FIELDS)
    for name in positive:
        if getattr(cfg, name) <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(cfg, name)}")
    if cfg.batch_size * cfg.batch_length < 2:
        raise ConfigError("--batch-size × --batch-length must be at least 2: the R2 correlation needs samples")
    if cfg.image_size % 16:
        raise ConfigError(f"--image-size must be a multiple of 16 (four 2× poolings), got {cfg.image_size}")
    if cfg.deter % cfg.blocks:
        raise ConfigError(f"--deter {cfg.deter} must be divisible by --blocks {cfg.blocks}")
    if cfg.replay_capacity // cfg.envs < cfg.batch_length + 1:
        raise ConfigError(f"--replay-capacity must hold at least batch_length + 1 steps per env")
    import envs
    try:
        envs.check_task(cfg.task)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"unknown --device {name!r}: use auto, cpu, cuda or cuda:N") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {name} asked for CUDA, but no GPU is visible: use --device cpu")
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"unsupported --device {name!r}: use auto, cpu, cuda or cuda:N")
    return device


def parse_args(argv=None) -> Config:
    """Build a Config from the command line: defaults, then the --size preset, then flags."""
    parser = argparse.ArgumentParser(description="Train R2-Dreamer.", argument_default=argparse.SUPPRESS)
    parser.add_argument("--list-tasks", action="store_true", help="print every task by suite and exit")
    for field in dataclasses.fields(Config):
        flag = "--" + field.name.replace("_", "-")
        meta = field.metadata
        default = f" (default {field.default})" if field.name not in MODEL_FIELDS else " (default: from --size)"
        if field.type in ("bool", "bool | None"):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, help=meta["help"] + default)
        else:
            kind = {"int": int, "float": float, "str": str}[field.type]
            parser.add_argument(flag, type=_typed(kind, flag), choices=meta.get("choices"),
                                help=meta["help"] + default)
    args = vars(parser.parse_args(argv))
    if args.pop("list_tasks", False):
        import envs
        print(envs.list_tasks())
        raise SystemExit(0)
    preset = SIZES[args.get("size", Config.size)]
    return Config(**{**preset, **args})


def _typed(kind, flag):
    def convert(text):
        try:
            value = float(text) if kind is int else kind(text)  # ints may be written 1e6
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} expects a number, got {text!r}") from None
        if kind is int:
            if value != int(value):
                raise argparse.ArgumentTypeError(f"{flag} expects an integer, got {text!r}")
            value = int(value)
        return value
    return convert


# ----------------------------------------------------------------------------------- helpers
def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def replay_spec(obs_space: dict, action_dim: int, cfg: Config) -> dict:
    """What the replay stores per step (SPEC §8): obs, action a_t, reward, flags and (z_t, h_t)."""
    dtypes = {np.dtype(np.uint8): torch.uint8, np.dtype(np.float32): torch.float32}
    spec = {key: (tuple(shape), dtypes[np.dtype(dtype)]) for key, (shape, dtype) in obs_space.items()}
    spec.update({"action": ((action_dim,), torch.float32), "reward": ((), torch.float32),
                 "is_first": ((), torch.bool), "is_last": ((), torch.bool), "is_terminal": ((), torch.bool),
                 "stoch": ((cfg.stoch, cfg.classes), torch.float32), "deter": ((cfg.deter,), torch.float32)})
    return spec


def to_torch(obs: dict, device: torch.device) -> dict:
    """Env numpy observations → tensors on the device (images stay uint8)."""
    return {key: torch.as_tensor(value, device=device) for key, value in obs.items()}


def build_agent(cfg: Config, obs_space: dict, action_dim: int, device: torch.device):
    from agent import Agent
    amp = cfg.amp if cfg.amp is not None else device.type == "cuda"
    model = {name: getattr(cfg, name) for name in MODEL_FIELDS} | {"rep_loss": cfg.rep_loss}
    agent = Agent(obs_space, action_dim, model=model, lr=cfg.lr, warmup=cfg.warmup,
                  horizon=cfg.horizon, amp=amp).to(device)
    compile_on = cfg.compile if cfg.compile is not None else device.type == "cuda"
    if compile_on:
        # The per-step modules run many small kernels; compiling them fuses those.
        rssm = agent.world_model.rssm
        rssm.core = torch.compile(rssm.core)
        agent.world_model.encoder = torch.compile(agent.world_model.encoder)
    return agent


class Logger:
    """metrics.jsonl (+ TensorBoard when installed) and a one-line console progress bar."""

    def __init__(self, logdir: Path, total: int, start: int = 0):
        self.path = logdir / "metrics.jsonl"
        self.total, self.start_step, self.start_time = total, start, time.time()
        self.last_eval = None
        try:
            from torch.utils.tensorboard import SummaryWriter
            self.writer = SummaryWriter(str(logdir))
        except Exception:  # tensorboard is optional
            self.writer = None
        self.tty = sys.stderr.isatty()
        self.last_print = 0.0

    def write(self, step: int, metrics: dict) -> None:
        with open(self.path, "a") as handle:
            handle.write(json.dumps({"step": step, **metrics}) + "\n")
        if self.writer is not None:
            for name, value in metrics.items():
                self.writer.add_scalar(name, value, step)
            self.writer.flush()
        if "eval/return" in metrics:
            self.last_eval = metrics["eval/return"]

    def progress(self, step: int, updates: int, force: bool = False) -> None:
        now = time.time()
        if not force and now - self.last_print < (1.0 if self.tty else 60.0):
            return
        self.last_print = now
        fps = (step - self.start_step) / max(now - self.start_time, 1e-6)
        eta = datetime.timedelta(seconds=int((self.total - step) / fps)) if fps > 0 else "?"
        bar = int(30 * step / self.total)
        evaluation = f" eval {self.last_eval:.1f}" if self.last_eval is not None else ""
        line = (f"[{'#' * bar}{'.' * (30 - bar)}] {step}/{self.total} frames {fps:.1f} fps "
                f"{updates} updates ETA {eta}{evaluation}")
        print(("\r" + line) if self.tty else line, end="" if self.tty else "\n", file=sys.stderr, flush=True)


def save_checkpoint(path: Path, agent, counters: dict, cfg: Config) -> None:
    """Write the checkpoint atomically: temp file, flush, fsync, rename (never a torn file)."""
    state = {"agent": agent.state_dict(), "optimizer": agent.optimizer.state_dict(),
             "counters": counters, "config": dataclasses.asdict(cfg)}
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as handle:
        torch.save(state, handle)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def evaluate(agent, env, episodes: int, device: torch.device) -> dict:
    r"""Mean return (and Meta-World success rate) of the greedy policy over ``episodes`` (SPEC §9).

    Runs rounds of one episode per env; after its first is_last an env's later data is ignored.
    """
    returns, lengths, successes = [], [], []
    while len(returns) < episodes:
        obs = env.reset()
        state = agent.initial_state(env.num_envs, device)
        score = np.zeros(env.num_envs)
        length = np.zeros(env.num_envs, dtype=np.int64)
        success = np.zeros(env.num_envs, dtype=bool)
        done = np.zeros(env.num_envs, dtype=bool)
        while not done.all():
            action, state = agent.act(to_torch(obs, device), state, explore=False)
            obs = env.step(action.cpu().numpy())
            live = ~done
            score[live] += obs["reward"][live]
            length[live] += 1
            if "success" in obs:
                success[live] |= obs["success"][live]
            done |= obs["is_last"]
        take = min(env.num_envs, episodes - len(returns))
        returns += score[:take].tolist()
        lengths += length[:take].tolist()
        successes += success[:take].tolist()
    result = {"eval/return": float(np.mean(returns)), "eval/length": float(np.mean(lengths))}
    if "success" in obs:
        result["eval/success"] = float(np.mean(successes))
    return result


# ----------------------------------------------------------------------------------- main
def main(cfg: Config) -> dict:
    """Run training (or the dry run) for ``cfg``; returns the last evaluation's metrics."""
    import envs
    from replay import Replay

    check_config(cfg)
    device = resolve_device(cfg.device)
    seed_everything(cfg.seed)
    logdir = Path(cfg.logdir or f"runs/{cfg.task}/{datetime.datetime.now():%Y%m%d-%H%M%S}")
    if logdir.exists() and not logdir.is_dir():
        raise ConfigError(f"--logdir {logdir} is a file: give a folder")
    logdir.mkdir(parents=True, exist_ok=True)
    if not os.access(logdir, os.W_OK):
        raise ConfigError(f"--logdir {logdir} is not writable")

    env_kwargs = dict(obs=cfg.obs, size=(cfg.image_size, cfg.image_size), action_repeat=cfg.action_repeat,
                      fast_render=cfg.fast_render)
    train_envs = envs.VectorEnv(cfg.task, cfg.seed, 1 if cfg.dry_run else cfg.envs, **env_kwargs)
    obs_space, action_dim = train_envs.obs_space, train_envs.action_dim
    agent = build_agent(cfg, obs_space, action_dim, device)
    print(json.dumps(dataclasses.asdict(cfg)), file=sys.stderr)
    counts = agent.parameter_counts()
    print("parameters: " + ", ".join(f"{name} {count:,}" for name, count in counts.items()), file=sys.stderr)
    spec = replay_spec(obs_space, action_dim, cfg)

    if cfg.dry_run:
        return dry_run(cfg, agent, train_envs, spec, device)

    (logdir / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
    replay = Replay(cfg.replay_capacity, cfg.envs, spec, device=device, seed=cfg.seed)
    eval_envs = envs.VectorEnv(cfg.task, cfg.seed, min(cfg.eval_episodes, cfg.envs), **env_kwargs)
    logger = Logger(logdir, cfg.steps)
    frames_per_update = cfg.batch_size * cfg.batch_length * cfg.action_repeat / cfg.train_ratio
    step = updates_due = iteration = episodes = 0
    next_eval, next_log = 0, cfg.log_every
    metrics, result = {}, {}
    scores = np.zeros(cfg.envs)
    obs = train_envs.reset()
    state = agent.initial_state(cfg.envs, device)
    try:
        while True:
            if step >= next_eval or step >= cfg.steps:
                result = evaluate(agent, eval_envs, cfg.eval_episodes, device)
                logger.write(step, result)
                counters = {"step": step, "updates": int(agent.updates), "episodes": episodes}
                save_checkpoint(logdir / "checkpoint.pt", agent, counters, cfg)
                next_eval += cfg.eval_every
                if step >= cfg.steps:
                    break
            # Act on the batch of envs; the action stored with o_t is the one taken after it.
            obs_t = to_torch(obs, device)
            action, state = agent.act(obs_t, state, explore=True)
            action = action * (~obs_t["is_last"]).unsqueeze(-1)  # zeroed on an episode's last step
            replay.add({**obs_t, "action": action, "stoch": state[0], "deter": state[1]})
            # Frames: an env that returned its reset observation added none this iteration.
            new_frames = cfg.action_repeat * int((~obs["is_first"]).sum())
            step += new_frames
            iteration += 1
            scores += obs["reward"]
            for index in np.flatnonzero(obs["is_last"]):
                episodes += 1
                logger.write(step, {"episode/return": float(scores[index])})
                scores[index] = 0.0
            # Train once 66 iterations are collected, one update per frames_per_update frames.
            if iteration > 65 and replay.can_sample(cfg.batch_length):
                updates_due += new_frames / frames_per_update
                while updates_due >= 1:
                    sample = replay.sample(cfg.batch_size, cfg.batch_length)
                    log_now = step >= next_log
                    metrics, stoch, deter = agent.update(sample, with_rank=log_now)
                    replay.write_latents(sample, stoch, deter)
                    updates_due -= 1
                    if log_now:
                        logger.write(step, {f"train/{k}": v for k, v in metrics.items()}
                                     | {"opt/updates": int(agent.updates), "opt/skipped": int(agent.skipped)})
                        next_log += cfg.log_every
            logger.progress(step, int(agent.updates))
            obs = train_envs.step(action.cpu().numpy())
    finally:
        train_envs.close()
        eval_envs.close()
    logger.progress(step, int(agent.updates), force=True)
    print(file=sys.stderr)
    return result


def dry_run(cfg: Config, agent, env, spec: dict, device: torch.device) -> dict:
    """Render one observation, run one full update on a batch made of it, report the time."""
    from replay import Replay
    obs = env.reset()
    env.close()
    if "image" in obs:
        image = obs["image"][0]
        print(f"rendered one observation: image {image.shape} {image.dtype}, mean {image.mean():.1f}", file=sys.stderr)
    replay = Replay(cfg.batch_length + 1, 1, spec, device=device, seed=cfg.seed)
    state = agent.initial_state(1, device)
    obs_t = to_torch(obs, device)
    for _ in range(cfg.batch_length + 1):
        action, state = agent.act(obs_t, state)
        replay.add({**obs_t, "action": action, "stoch": state[0], "deter": state[1]})
    sample = replay.sample(cfg.batch_size, cfg.batch_length)
    times = []
    for _ in range(2):  # the first update includes one-time allocation (and compilation)
        start = time.perf_counter()
        metrics, _, _ = agent.update(sample)
        times.append(time.perf_counter() - start)
    print(f"update time: first {times[0]:.2f} s, second {times[1]:.2f} s "
          f"(B={cfg.batch_size}, T={cfg.batch_length}, device {device}); loss {metrics['loss/total']:.3f}",
          file=sys.stderr)
    return {"update_seconds": times[-1], **metrics}


def cli(argv=None) -> int:
    """Command-line entry: one clear line on stderr and exit code 2 for bad input."""
    try:
        main(parse_args(argv))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(cli())
