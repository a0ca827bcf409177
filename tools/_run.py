r"""Loading a trained run for the tools that look inside the agent (saliency.py, correlation.py).

A run folder is what ``python train.py --logdir DIR`` leaves behind (README, "Train"):
``config.json`` (the run's ``train.Config`` as a dict), ``checkpoint.pt`` (``infra.checkpoint``:
the agent's weights, the replay's ring state) and ``replay/`` (the replay's chunk files and its
latents snapshot). ``load_run`` rebuilds the agent of the checkpoint, ``load_replay`` the replay
ring it trained on; both only read the folder (the replay's ``prune`` and ``flush``, which write,
are never called).

    run = load_run("runs/reacher_subtle/seed0", device="cpu")   # run.cfg, run.agent, run.saved
    replay = load_replay(run, max_steps=20_000, seed=0)         # replay.sample(B, T)
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

import torch  # noqa: E402

from tools._common import ToolError, read_config as read_run_config, warn  # noqa: E402

CONFIG, CHECKPOINT, REPLAY = "config.json", "checkpoint.pt", "replay"


@dataclasses.dataclass
class LoadedRun:
    """A run folder's agent, ready to evaluate (``agent.eval()``, no gradients needed).

    Attributes:
        path: the run folder.
        cfg: its ``train.Config`` (compile and amp off, ``device`` the tool's).
        agent: ``agent.Agent`` with the checkpoint's weights, on ``device``.
        obs_space, action_dim: the task's, from ``envs.make_env``.
        saved: the checkpoint dict (``infra.checkpoint.load``).
        device: torch.device the agent lives on.
    """

    path: Path
    cfg: object
    agent: object
    obs_space: dict
    action_dim: int
    saved: dict
    device: torch.device


def resolve_device(name: str) -> torch.device:
    """``--device`` (cpu, cuda, cuda:N, auto) → torch.device; a ToolError for one that is not there."""
    from infra.cli import ConfigError
    from infra.device import resolve_device as resolve
    try:
        return resolve(name)
    except ConfigError as exc:
        raise ToolError(str(exc)) from None


def check_run_folder(path) -> Path:
    """The folder as a Path, or a ToolError when it is not a run folder with a checkpoint."""
    path = Path(path)
    if not path.is_dir():
        raise ToolError(f"{path}: no such folder" if not path.exists() else f"{path}: not a folder")
    if not (path / CONFIG).is_file():
        raise ToolError(f"{path}: not a run folder (no {CONFIG}; give the --logdir of a train.py run)")
    if not (path / CHECKPOINT).is_file():
        raise ToolError(f"{path}: no {CHECKPOINT} (train.py writes it at each evaluation, the first at frame 0)")
    return path


def read_config(path: Path, device: str = "cpu"):
    """The run's ``train.Config`` from config.json, for evaluation: no torch.compile, no autocast.

    Keys that this train.py's Config does not have (an older or newer run) are dropped with a
    warning; fields the file lacks take today's defaults.
    """
    import train
    config = read_run_config(path)  # the JSON, checked as the other tools check it
    names = {item.name for item in dataclasses.fields(train.Config)}
    unknown = sorted(set(config) - names)
    if unknown:
        warn(f"{path / CONFIG}: ignoring settings this train.py does not know: {', '.join(unknown)}")
    try:
        cfg = train.Config(**{name: value for name, value in config.items() if name in names})
    except TypeError as exc:
        raise ToolError(f"{path / CONFIG}: not a run config ({exc})") from None
    return dataclasses.replace(cfg, compile=False, amp=False, device=device)


def make_env(cfg, seed: int):
    """One env of the run's task as train.py makes it (``envs.make_env`` with the run's env
    settings, ``envs.env_kwargs``: rendering, distraction); a ToolError when it cannot start."""
    import envs
    try:
        return envs.make_env(cfg.task, seed, **envs.env_kwargs(cfg))
    except (ValueError, RuntimeError, ImportError, OSError) as exc:
        raise ToolError(f"cannot make the run's env {cfg.task!r}: "
                        f"{(str(exc).strip().splitlines() or [type(exc).__name__])[0]}") from None


def task_spaces(cfg) -> tuple[dict, int, bool]:
    """(obs_space, action_dim, discrete) of the run's task, from a freshly made env (closed again)."""
    env = make_env(cfg, cfg.seed)
    try:
        return dict(env.obs_space), int(env.action_dim), bool(env.discrete)
    finally:
        env.close()


def load_run(path, device: str = "cpu", cfg=None) -> LoadedRun:
    r"""Rebuild the agent of a run folder from its config.json and checkpoint.pt (reads only).

    Args:
        path: the run folder (train.py's ``--logdir``).
        device: cpu (default), cuda, cuda:N or auto.
        cfg: the run's config when already read (``read_config``; its ``device`` is replaced).
    Returns:
        LoadedRun with the agent in eval mode.
    Raises:
        ToolError: not a run folder, no checkpoint, a checkpoint that does not load or does not
            fit the config's model.
    """
    import train
    from infra import checkpoint

    path = check_run_folder(path)
    torch_device = resolve_device(device)
    cfg = read_config(path) if cfg is None else cfg
    cfg = dataclasses.replace(cfg, compile=False, amp=False, device=str(torch_device))
    try:
        saved = checkpoint.load(path / CHECKPOINT)  # torch.load(weights_only=True), map_location cpu
    except checkpoint.CheckpointError as exc:
        raise ToolError(str(exc).split(": move it away")[0]) from None
    obs_space, action_dim, discrete = task_spaces(cfg)
    try:
        agent = train.build_agent(cfg, obs_space, action_dim, torch_device, discrete)
        weights = {name.replace("_orig_mod.", ""): value for name, value in saved["agent"].items()}
        agent.load_state_dict(weights)
    except (RuntimeError, ValueError, KeyError, TypeError, AttributeError) as exc:
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise ToolError(f"{path / CHECKPOINT} does not fit the model of {path / CONFIG} ({reason})") from None
    agent.eval()
    return LoadedRun(path, cfg, agent, obs_space, action_dim, saved, torch_device)


def load_replay(run: LoadedRun, max_steps: int = 0, seed: int = 0):
    r"""The replay ring of the checkpoint, rebuilt from the run's chunk files (reads only).

    The agent's replay (``replay.Replay``, paper §3) holds o_t, a_t, r_t, the flags and the
    stored posteriors (z_t, h_t) that give each slice its context latent. This rebuilds the ring as
    the checkpoint names it (``infra.replay_files.PersistentReplay.load``), in host memory.

    Args:
        run: from ``load_run``.
        max_steps: keep only the newest ``max_steps`` steps per env (0: all that the ring held).
            A paper-sized ring (500k steps of 64×64 images and 12M latents) needs about 11 GB.
        seed: seed of the sampling generator (the run's own generator state is not used).
    Returns:
        A ``replay.Replay`` whose ``sample(B, T)`` draws slices as the agent's training did.
    Raises:
        ToolError: the checkpoint names no replay or the chunk files are gone.
    """
    import numpy as np

    from infra.replay_files import PersistentReplay
    from replay import replay_spec

    cfg, state = run.cfg, run.saved.get("replay")
    if not isinstance(state, dict) or "size" not in state:
        raise ToolError(f"{run.path / CHECKPOINT}: names no replay state")
    steps = int(state["size"])
    if max_steps > 0:
        steps = min(steps, max_steps)
    if steps < 2:
        raise ToolError(f"{run.path}: the replay at the checkpoint holds {int(state['size'])} steps per env: "
                        "train longer first")
    spec = replay_spec(run.obs_space, run.action_dim, cfg.stoch, cfg.classes, cfg.deter)
    # A ring of exactly the steps to keep (torch.empty: memory only for those), never written to disk.
    replay = PersistentReplay(steps * cfg.envs, cfg.envs, spec, device="cpu", seed=seed,
                              directory=run.path / REPLAY)
    for message in replay.load(state, state.get("latents")):
        warn(message)
    replay.directory = None  # nothing may write there: flush and prune are no-ops without a folder
    replay.rng = np.random.default_rng(seed)
    return replay


PICTURES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")


def check_out(out, run_path: Path, suffixes=PICTURES, option: str = "--out") -> Path:
    """--out as a Path; a ToolError when it lies inside the run folder (the tools never write there)."""
    out = Path(out)
    if out.suffix.lower() not in suffixes:
        names = [suffix for suffix in suffixes if suffix != ".jpeg"]
        kinds = names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"
        raise ToolError(f"{option} {out}: give a {kinds} file")
    run_real, out_real = run_path.resolve(), out.resolve()
    if out_real == run_real or run_real in out_real.parents:
        raise ToolError(f"{option} {out} lies inside the run folder {run_path}: the tools never write there")
    if out.exists() and out.is_dir():
        raise ToolError(f"{option} {out} is a folder: give a file name")
    return out


def pyplot():
    """matplotlib.pyplot with the Agg backend (no display needed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, out: Path, dpi: int) -> None:
    """Write the figure to --out (its folder created when missing)."""
    plt = pyplot()
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(out, dpi=dpi)
    except OSError as exc:
        raise ToolError(f"--out {out}: cannot write ({exc.strerror or exc})") from None
    finally:
        plt.close(fig)
