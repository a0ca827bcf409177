r"""Evaluate a run's checkpoint again, on more episodes than its training evaluations played.

    python tools/evaluate.py RUN_DIR [RUN_DIR ...] [--episodes 20] [--envs 4] [--seed S] [--json FILE] [--save]

A training run evaluates its greedy policy (the mode of π on the filtering posterior, paper §4;
``train.evaluate``) on a few episodes (10 in the paper's runs, 5 in the cpu recipe's), so one
evaluation's mean carries the spread of its episodes. This tool replays the same evaluation
from the run's checkpoint on ``--episodes`` episodes in envs seeded from ``--seed`` (by default
seeds the run never played, its seed + 1,000,000; torch's generator, which draws the filtering
posterior's latent samples, is seeded with the same number, so a rerun repeats the numbers), and
prints for each run the mean return, its standard deviation over the episodes and a 95 %
interval for the mean (mean ± 1.96·std/√n, a normal approximation), beside the run's last logged evaluation. Meta-World runs also get their
success rate. The checkpoint is the run's last (written at each evaluation), so a finished run
is evaluated as it ended. ``--json`` writes the numbers as a list of objects, one per run.
``--save`` writes each run's numbers into its own folder as ``evaluation.json``, where
``tools/experiments.py report`` takes them in place of the run's logged evaluation at that frame
(on a task whose episodes score near 0 or near 1000, such as reacher_easy, five episodes cannot
tell agents apart). Nothing else in a run folder is written.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from pathlib import Path

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

import torch  # noqa: E402

from tools import _common  # noqa: E402
from tools import _run  # noqa: E402
from tools._common import ToolError  # noqa: E402

UNPLAYED_SEEDS = 1_000_000  # the default env seed: the run's seed plus this (seeds its envs never had)


def evaluate_run(path: Path, episodes: int, envs: int, seed: int | None, device: str) -> dict:
    r"""``episodes`` greedy episodes of the run's checkpoint (``train.evaluate``); returns a dict of
    the run, the env seed of env 0, the mean return, its std over the episodes, the 95 % interval
    for the mean (mean ± 1.96·std/√n), the success rate (Meta-World) and the last logged return."""
    import train
    from infra.cli import ConfigError
    from infra.run_envs import env_setup_errors, eval_env_count

    run = _run.load_run(path, device)
    cfg = dataclasses.replace(run.cfg, eval_episodes=episodes)
    env_seed = cfg.seed + UNPLAYED_SEEDS if seed is None else seed
    try:
        with env_setup_errors():
            env = train.open_envs(cfg, env_seed, eval_env_count(episodes, envs), evaluation=True)
    except ConfigError as exc:
        raise ToolError(f"cannot make the run's env {cfg.task!r}: {exc}") from None
    torch.manual_seed(env_seed)  # the posterior's latent samples: the same seed, the same numbers
    try:
        with torch.no_grad():
            result = train.evaluate(run.agent, env, episodes, run.device)
    finally:
        env.close()
    mean, std = result["eval/return"], result["eval/return_std"]
    half = 1.96 * std / math.sqrt(episodes)
    logged = [row for row in _common.read_metrics(path) if "eval/return" in row]
    return {"run": str(path), "task": cfg.task, "rep_loss": cfg.rep_loss, "seed": cfg.seed,
            "frames": int(run.saved["counters"]["step"]), "updates": int(run.agent.updates),
            "episodes": episodes, "env_seed": env_seed, "return": mean, "return_std": std,
            "return_ci95": [mean - half, mean + half], "success": result.get("eval/success"),
            "logged_return": logged[-1]["eval/return"] if logged else None,
            "logged_step": logged[-1]["step"] if logged else None}


def summary(row: dict) -> str:
    """One line: the run, its checkpoint, the evaluation and the run's own last one."""
    low, high = row["return_ci95"]
    line = (f"{row['run']}: {row['task']} ({row['rep_loss']}, seed {row['seed']}), {row['frames']:,} frames, "
            f"{row['updates']:,} updates; {row['episodes']} greedy episodes (env seed {row['env_seed']}): "
            f"return {row['return']:.1f}, std {row['return_std']:.1f}, 95 % interval [{low:.1f}, {high:.1f}]")
    if row["success"] is not None:
        line += f", success {row['success']:.2f}"
    if row["logged_return"] is not None:
        line += f"; the run's last evaluation (frame {row['logged_step']:,}): {row['logged_return']:.1f}"
    return line


def build_parser():
    parser = _common.ArgumentParser(
        prog="python tools/evaluate.py",
        description="Evaluate run checkpoints on more greedy episodes: mean return, its std and a 95 % interval.")
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR", help="train.py run folders (config.json, checkpoint.pt)")
    parser.add_argument("--episodes", type=int, default=20, help="greedy episodes per run (default 20)")
    parser.add_argument("--envs", type=int, default=4, help="envs played at once, each in its own process (default 4)")
    parser.add_argument("--seed", type=int, default=None,
                        help=f"seed of env 0 (env i: seed + i; default the run's seed + {UNPLAYED_SEEDS:,})")
    parser.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N or auto")
    parser.add_argument("--json", default=None, help="also write the numbers to this .json file")
    parser.add_argument("--save", action="store_true",
                        help=f"also write each run's numbers to RUN_DIR/{_common.EVALUATION} "
                             "(tools/experiments.py report uses them as the run's final score)")
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    for name in ("episodes", "envs"):
        if getattr(args, name) < 1:
            raise ToolError(f"--{name} must be a positive integer, got {getattr(args, name)}")
    paths = [_run.check_run_folder(run) for run in args.runs]
    out = None
    for path in paths if args.json else ():
        out = _run.check_out(args.json, path, (".json",), option="--json")
    rows = []
    for path in paths:
        rows.append(evaluate_run(path, args.episodes, args.envs, args.seed, args.device))
        print(summary(rows[-1]), flush=True)
        if args.save:
            (path / _common.EVALUATION).write_text(json.dumps(rows[-1], indent=1) + "\n")
            print(f"wrote {path / _common.EVALUATION}")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(rows, indent=1) + "\n")
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(_common.run_tool(main))
