r"""Train R2-Dreamer: ``python train.py --task walker_walk`` (paper Algorithm 1, Algorithm 1).

    initialise replay, world model, actor, critic (all from zero data)
    repeat until `steps` environment frames:
        act in every env with π on the filtered posterior; store (o_t, a_t, r_t, z_t, h_t)
        every B·T·repeat/train_ratio frames (once each env has more than T + 1 steps of frames):
            sample B × (T+1) slices; one update of the world model and the actor-critic
            write the fresh posteriors back into the replay
        at frame 0 and every `eval_every` frames: evaluate the greedy policy, checkpoint

A run folder with a checkpoint.pt resumes where that checkpoint left off (checkpoint.py): the
weights, optimiser, replay (kept on disk in <logdir>/replay), counters and random generators come
back; the envs start new episodes. SIGTERM/SIGINT save a checkpoint before exiting.

Everything configurable lives in the frozen ``Config`` below; ``--flags`` are generated from its
fields, and the ``--size`` preset is applied before explicit flags. Importing this file has no
side effects.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import random
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch

import checkpoint

# Model sizes (paper §4). `debug` is a tiny model for tests and CPU smoke runs.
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
# A resumed run must agree with its checkpoint on these; other settings (steps, eval_every, lr…) may change.
RESUME_MUST_MATCH = ("task", "obs", "size", "rep_loss", "image_size", "envs", "action_repeat", *MODEL_FIELDS)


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
    train_ratio: int = _field(512, "replayed steps per agent step (Algorithm 1)")
    batch_size: int = _field(16, "B, replay sequences per update")
    batch_length: int = _field(64, "T, steps per replay sequence")
    action_repeat: int = _field(2, "frames per agent step")
    image_size: int = _field(64, "rendered image side (a multiple of 16; the paper uses 64)")
    eval_every: int = _field(10_000, "frames between evaluations (also at frame 0)")
    eval_episodes: int = _field(10, "greedy episodes per evaluation")
    log_every: int = _field(5_000, "frames between train metric logs")
    replay_capacity: int = _field(500_000, "replay transitions kept (about 22 KB each at 12M)")
    pretrain: int = _field(0, "updates at the first training iteration (then one per B·T·repeat/train_ratio frames)")
    lr: float = _field(4e-5, "LaProp learning rate (one for all modules)")
    warmup: int = _field(1000, "updates of linear learning-rate warm-up")
    horizon: int = _field(15, "imagination horizon H")
    rep_loss: str = _field("r2", "representation loss: r2 (R2-Dreamer), dreamer (DreamerV3's decoder), "
                           "infonce (Dreamer-InfoNCE) or dreamerpro (DreamerPro)",
                           choices=("r2", "dreamer", "infonce", "dreamerpro"))
    augment: str = _field("none", "shift: train on images shifted by up to 3 px (the augmentation ablation)",
                          choices=("none", "shift"))
    fast_render: bool = _field(False, "MuJoCo: no shadows/AA/reflections (faster, changes the images)")
    compile: bool | None = _field(None, "torch.compile the model (default: on for CUDA)")
    amp: bool | None = _field(None, "bf16 autocast for the update (default: on for CUDA)")
    replay_on_device: bool = _field(True, "keep the replay on the training device (GPU memory on CUDA); "
                                    "--no-replay-on-device keeps it in host memory and copies each batch")
    keep_freed_memory: bool = _field(True, "CPU: glibc keeps freed buffers for the next update (~1.3x faster updates here)")
    dry_run: bool = _field(False, "build everything, render one observation, run one update, exit")
    max_skips: int = _field(10, "stop after this many consecutive updates with a non-finite loss or gradient")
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
                "eval_every", "eval_episodes", "log_every", "replay_capacity", "horizon", "warmup", "max_skips",
                *MODEL_FIELDS)
    for name in positive:
        if getattr(cfg, name) <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(cfg, name)}")
    if cfg.pretrain < 0:
        raise ConfigError(f"--pretrain must be 0 or more updates, got {cfg.pretrain}")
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
    parser = _Parser(description="Train R2-Dreamer.", argument_default=argparse.SUPPRESS)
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


class _Parser(argparse.ArgumentParser):
    """argparse whose errors (unknown flag, bad choice, bad number) are a ConfigError: one line."""

    def error(self, message):
        raise ConfigError(message)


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
def keep_freed_memory() -> bool:
    r"""Ask glibc to keep freed memory for reuse instead of returning it to the kernel.

    One update allocates and frees gigabytes of activations. By default glibc serves blocks
    above a threshold (at most 32 MiB) with mmap and unmaps them on free, so every update
    page-faults the same buffers in again, and trimming the heap does the same to the rest.
    With mmap off (M_MMAP_MAX = 0) and no trimming (M_TRIM_THRESHOLD at its maximum) the freed
    buffers are reused by the next update. On the 2-core CPU of the README's speed table this
    took the 12M fp32 update from 6.8–8.8 s to 5.4–6.7 s; the price is that the process keeps
    its peak memory until it exits. On by default on CPU (``--no-keep-freed-memory`` turns it off);
    a no-op where libc is not glibc. Returns whether the setting was applied.
    """
    import ctypes
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_max = -1, -4  # from glibc's malloc.h
    return bool(mallopt(m_mmap_max, 0)) and bool(mallopt(m_trim_threshold, 2**31 - 1))


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def replay_spec(obs_space: dict, action_dim: int, cfg: Config) -> dict:
    """What the replay stores per step (paper §3): obs, action a_t, reward, flags and (z_t, h_t)."""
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
                  horizon=cfg.horizon, amp=amp, augment=cfg.augment).to(device)
    compile_on = cfg.compile if cfg.compile is not None else device.type == "cuda"
    if compile_on:
        from infra.compile import compile_agent
        compile_agent(agent)
    return agent


class Logger:
    """metrics.jsonl (+ TensorBoard when installed) and a one-line console progress bar.

    A resumed run passes ``start`` (the checkpoint's frame): the bar's rate counts from there, and
    TensorBoard drops the events after it that the interrupted run had written.
    """

    def __init__(self, logdir: Path, total: int, start: int = 0):
        self.path = logdir / "metrics.jsonl"
        self.total, self.start_step, self.start_time = total, start, time.time()
        self.last_eval = None
        try:
            from torch.utils.tensorboard import SummaryWriter
            self.writer = SummaryWriter(str(logdir), purge_step=start + 1 if start else None)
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


@dataclasses.dataclass
class Progress:
    """The loop's counters (the update count lives in the agent); saved in every checkpoint."""

    step: int = 0  # environment frames so far, action repeat included
    iteration: int = 0  # loop iterations: one agent step in every env
    episodes: int = 0  # finished training episodes
    training: bool = False  # the update schedule has started (``updates_due``)
    last_update_frame: float = -1.0  # frame the train-ratio schedule last counted from (−1: not yet)
    next_eval: int = 0  # frame of the next evaluation and checkpoint
    next_log: int = 0  # frame of the next train-metrics record
    skips_in_a_row: int = 0  # consecutive updates skipped for a non-finite loss or gradient


def save_checkpoint(logdir: Path, agent, replay, progress: Progress, cfg: Config) -> None:
    """Checkpoint the agent, the replay, the counters and the random generators (checkpoint.write)."""
    counters = {**dataclasses.asdict(progress), "updates": int(agent.updates)}
    checkpoint.write(logdir, agent, replay, counters, dataclasses.asdict(cfg), logdir / "metrics.jsonl")


def check_replay_memory(cfg: Config, spec: dict, device: torch.device) -> None:
    """Stop now if the full replay cannot fit (it fills lazily, so the OOM would come hours later)."""
    from replay import Replay, available_memory
    per_step = Replay.bytes_per_step(spec)
    needed, free = cfg.replay_capacity // cfg.envs * cfg.envs * per_step, available_memory(device)
    if free is not None and needed > free:
        raise ConfigError(
            f"the replay needs {needed / 2**30:.1f} GiB ({cfg.replay_capacity:,} transitions × {per_step:,} bytes) "
            f"but {free / 2**30:.1f} GiB is available on {device}: lower --replay-capacity to at most "
            f"{free // per_step:,} (or use --obs state, a smaller --image-size or --size)")


def open_envs(cfg: Config, seed: int, count: int):
    """``count`` envs of the task, env i seeded seed + i; their worker processes ignore SIGINT and
    SIGTERM (the main process checkpoints, then closes them)."""
    import envs
    kwargs = dict(obs=cfg.obs, size=(cfg.image_size, cfg.image_size), action_repeat=cfg.action_repeat,
                  fast_render=cfg.fast_render)
    with env_setup_errors(), checkpoint.IgnoreStopSignals():
        return envs.VectorEnv(cfg.task, seed, count, **kwargs)


@contextlib.contextmanager
def env_setup_errors():
    """A failure to start the envs or render their first frame (envs.py says which packages or
    MUJOCO_GL a missing rendering backend needs, in one line) becomes a ConfigError."""
    try:
        yield
    except (RuntimeError, ImportError, OSError) as exc:
        raise ConfigError((str(exc).strip().splitlines() or [type(exc).__name__])[0]) from None


def env_seed(cfg: Config, step: int) -> int:
    """Seed of env 0: ``seed`` for a fresh run. The envs' state cannot be checkpointed, so a run
    resumed at frame ``step`` starts new episodes, from a seed drawn from (seed, step) so that
    it does not replay the episodes the run began with."""
    if step == 0:
        return cfg.seed
    return int(np.random.SeedSequence([cfg.seed, step]).generate_state(1)[0] % 2**30)


def evaluate(agent, env, episodes: int, device: torch.device, stop=None) -> dict | None:
    r"""Mean return (and Meta-World success rate) of the greedy policy over ``episodes`` (Algorithm 1).

    Runs rounds of one episode per env; after its first is_last an env's later data is ignored.
    Returns None as soon as ``stop.signal`` is set (the run is being stopped).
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
            if stop is not None and stop.signal is not None:
                return None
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
class Stopped(Exception):
    """SIGINT/SIGTERM arrived; a checkpoint was saved. ``exit_code`` is 128 + the signal number."""

    def __init__(self, signum: int, step: int, logdir: Path):
        super().__init__(f"stopped by {signal.Signals(signum).name} at frame {step}: checkpoint saved in "
                         f"{logdir}; run the same command again to resume")
        self.exit_code = 128 + signum


class NonFiniteUpdates(RuntimeError):
    """Too many consecutive updates had a NaN/Inf loss or gradient; the run stopped."""


def main(cfg: Config) -> dict:
    """Run training (or the dry run) for ``cfg``; returns the last evaluation's metrics.

    A checkpoint.pt in the logdir is resumed from. Nothing in the logdir is written before the
    checkpoint, the envs, the model and the replay have all been checked, so bad input leaves an
    earlier run's files as they were.
    """
    from replay import Replay

    check_config(cfg)
    device = resolve_device(cfg.device)
    if device.type == "cpu" and cfg.keep_freed_memory:
        keep_freed_memory()
    seed_everything(cfg.seed)
    if cfg.dry_run:
        return dry_run(cfg, device)
    logdir = checkpoint.check_logdir(Path(cfg.logdir or f"runs/{cfg.task}/{datetime.datetime.now():%Y%m%d-%H%M%S}"))
    counter_names = [field.name for field in dataclasses.fields(Progress)]
    saved = checkpoint.read(logdir, dataclasses.asdict(cfg), RESUME_MUST_MATCH, counter_names)  # None: fresh
    progress = Progress(next_log=cfg.log_every)
    if saved:
        progress = Progress(**{name: saved["counters"][name] for name in counter_names})
        if progress.step >= cfg.steps:
            print(f"the run in {logdir} is complete ({progress.step} frames): raise --steps to train longer",
                  file=sys.stderr)
            return {}
    train_envs = open_envs(cfg, env_seed(cfg, progress.step), cfg.envs)
    eval_envs = None
    try:
        eval_envs = open_envs(cfg, env_seed(cfg, progress.step), min(cfg.eval_episodes, cfg.envs))
        with env_setup_errors():
            obs = train_envs.reset()  # new episodes, after a resume too (the envs' state is not saved)
        agent = build_agent(cfg, train_envs.obs_space, train_envs.action_dim, device)
        report_model(cfg, agent)
        spec = replay_spec(train_envs.obs_space, train_envs.action_dim, cfg)
        replay_device = device if cfg.replay_on_device else torch.device("cpu")
        check_replay_memory(cfg, spec, replay_device)
        replay = Replay(cfg.replay_capacity, cfg.envs, spec, device=replay_device, seed=cfg.seed,
                        directory=logdir / "replay")
        if saved:
            for warning in checkpoint.restore(saved, agent, replay, logdir / "checkpoint.pt"):
                print(f"warning: {warning}", file=sys.stderr)
            print(f"resuming at frame {progress.step} ({int(agent.updates)} updates, {len(replay)} replay steps); "
                  "the envs start new episodes", file=sys.stderr)
        checkpoint.prepare(logdir, dataclasses.asdict(cfg), saved, replay)  # the first write to the logdir
        logger = Logger(logdir, cfg.steps, start=progress.step)
        return train(cfg, agent, replay, train_envs, eval_envs, obs, progress, logger, logdir, device,
                     rng=saved["rng"] if saved else None)
    finally:
        train_envs.close()
        if eval_envs is not None:
            eval_envs.close()


def train(cfg: Config, agent, replay, train_envs, eval_envs, obs: dict, progress: Progress, logger: Logger,
          logdir: Path, device: torch.device, rng: dict | None = None) -> dict:
    """The loop of Algorithm 1 from ``progress`` on: collect → update → evaluate → checkpoint."""
    frames_per_update = cfg.batch_size * cfg.batch_length * cfg.action_repeat / cfg.train_ratio
    p = progress
    result = {}
    scores = np.zeros(cfg.envs)
    state = agent.initial_state(cfg.envs, device)
    if rng is not None:
        checkpoint.set_rng_state(rng)  # last: nothing since the checkpoint has drawn from them
    with checkpoint.StopSignals() as stop:
        while True:
            saved_now = False
            if p.step >= p.next_eval or p.step >= cfg.steps:
                result = evaluate(agent, eval_envs, cfg.eval_episodes, device, stop)
                if result is not None:  # None: a signal arrived during the evaluation
                    logger.write(p.step, result)
                    while p.next_eval <= p.step:
                        p.next_eval += cfg.eval_every
                    save_checkpoint(logdir, agent, replay, p, cfg)
                    saved_now = True
                    if p.step >= cfg.steps:
                        break
            if stop.signal is not None:  # a safe point: the counters, replay and agent agree
                if not saved_now:
                    save_checkpoint(logdir, agent, replay, p, cfg)
                raise Stopped(stop.signal, p.step, logdir)
            # Act on the batch of envs; the action stored with o_t is the one taken after it.
            obs_t = to_torch(obs, device)
            action, state = agent.act(obs_t, state, explore=True)
            action = action * (~obs_t["is_last"]).unsqueeze(-1)  # zeroed on an episode's last step
            replay.add({**obs_t, "action": action, "stoch": state[0], "deter": state[1]})
            # Frames: an env that returned its reset observation added none this iteration.
            new_frames = cfg.action_repeat * int((~obs["is_first"]).sum())
            p.step += new_frames
            p.iteration += 1
            scores += obs["reward"]
            for index in np.flatnonzero(obs["is_last"]):
                p.episodes += 1
                logger.write(p.step, {"episode/return": float(scores[index])})
                scores[index] = 0.0
            # Train once every env holds more than T + 1 steps' frames (see ``updates_due``).
            if p.step // (cfg.envs * cfg.action_repeat) > cfg.batch_length + 1 and replay.can_sample(cfg.batch_length):
                for _ in range(updates_due(p, frames_per_update, cfg.pretrain)):
                    sample = replay.sample(cfg.batch_size, cfg.batch_length)
                    batch = {name: value.to(device, non_blocking=True) for name, value in sample.items()}
                    log_now = p.step >= p.next_log
                    metrics, stoch, deter = agent.update(batch)
                    if metrics["opt/finite"]:
                        replay.write_latents(sample, stoch, deter)
                        p.skips_in_a_row = 0
                    else:  # agent.update skipped the step; its latents stay out of the replay too
                        p.skips_in_a_row += 1
                        logger.write(p.step, {"opt/skipped": int(agent.skipped), "opt/skips_in_a_row": p.skips_in_a_row})
                        if p.skips_in_a_row >= cfg.max_skips:
                            raise non_finite_stop(sample, logdir, p, int(agent.updates))
                    if log_now:
                        if cfg.rep_loss in ("r2", "infonce"):  # the collapse monitor, on this batch
                            metrics[f"wm/{cfg.rep_loss}/effective_rank"] = agent.projection_rank(batch)
                        logger.write(p.step, {f"train/{k}": v for k, v in metrics.items()}
                                     | {"opt/updates": int(agent.updates), "opt/skipped": int(agent.skipped)})
                        while p.next_log <= p.step:
                            p.next_log += cfg.log_every
            logger.progress(p.step, int(agent.updates))
            obs = train_envs.step(action.cpu().numpy())
    logger.progress(p.step, int(agent.updates), force=True)
    print(file=sys.stderr)
    return result


def updates_due(progress: Progress, frames_per_update: float, pretrain: int = 0) -> int:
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


def non_finite_stop(sample: dict, logdir: Path, progress: Progress, updates: int) -> NonFiniteUpdates:
    """Save the offending batch for inspection; the last checkpoint (before the skips) stays."""
    path = logdir / "nonfinite_batch.pt"
    checkpoint.atomic_write(path, lambda handle: torch.save({k: v.cpu() for k, v in sample.items()}, handle))
    return NonFiniteUpdates(
        f"{progress.skips_in_a_row} consecutive updates had a non-finite loss or gradient (frame {progress.step}, "
        f"after {updates} good updates): saved the last batch to {path}; {logdir / 'checkpoint.pt'} "
        "is the last good checkpoint (a lower --lr may help)")


def report_model(cfg: Config, agent) -> None:
    """Print the config and the parameter counts to stderr."""
    print(json.dumps(dataclasses.asdict(cfg)), file=sys.stderr)
    counts = agent.parameter_counts()
    print("parameters: " + ", ".join(f"{name} {count:,}" for name, count in counts.items()), file=sys.stderr)


def dry_run(cfg: Config, device: torch.device) -> dict:
    """Render one observation, run one full update on a batch made of it, report the time."""
    from replay import Replay
    env = open_envs(cfg, cfg.seed, 1)
    try:
        with env_setup_errors():
            obs = env.reset()
    finally:
        env.close()
    agent = build_agent(cfg, env.obs_space, env.action_dim, device)
    report_model(cfg, agent)
    spec = replay_spec(env.obs_space, env.action_dim, cfg)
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
