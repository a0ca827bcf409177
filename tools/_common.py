"""What the commands in tools/ share: the repository root, one-line errors, reading run folders.

A run folder is what ``python train.py --logdir DIR`` leaves behind (README, "Train"):
``config.json`` (the run's ``train.Config`` as a dict) and ``metrics.jsonl`` (one JSON object a
line, ``{"step": <frames>, ...}``), a run in progress with a partial ``metrics.jsonl``, and
maybe ``evaluation.json``, the final checkpoint evaluated again on more episodes
(``tools/evaluate.py --save``). The helpers here only read run folders; no tool changes what a
run wrote.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent  # the repository root (tools/..)

CONFIG, METRICS = "config.json", "metrics.jsonl"
EVALUATION = "evaluation.json"  # tools/evaluate.py --save: the checkpoint's re-evaluation


class ToolError(Exception):
    """Bad input to a tool: printed as one ``error: ...`` line on stderr, exit code 2."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose usage errors are one ``error: ...`` line and exit code 2 (no usage dump)."""

    def error(self, message):
        raise ToolError(message)


def run_tool(main, argv=None) -> int:
    """Call ``main(argv)``; a ToolError becomes ``error: <message>`` on stderr and exit code 2."""
    try:
        return main(argv) or 0
    except ToolError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def is_run(folder: Path) -> bool:
    return (folder / CONFIG).is_file() and (folder / METRICS).is_file()


def find_runs(paths) -> list[Path]:
    """The run folders named by ``paths``: each one a run folder or a folder holding run folders
    at any depth (e.g. ``runs/dmc``). A run folder's own subfolders (its replay) are not searched.

    Raises:
        ToolError: a path that does not exist, is not a folder, is a folder with config.json but
            no metrics.jsonl (or the reverse), or holds no run folder at all.
    """
    runs = []
    for name in paths:
        path = Path(name)
        if not path.exists():
            raise ToolError(f"{name}: no such folder")
        if not path.is_dir():
            raise ToolError(f"{name}: not a folder (give run folders, or folders that hold them)")
        has_config, has_metrics = (path / CONFIG).is_file(), (path / METRICS).is_file()
        if has_config or has_metrics:
            if not (has_config and has_metrics):
                missing = METRICS if has_config else CONFIG
                raise ToolError(f"{name}: not a run folder: it has no {missing}"
                                + (" (no evaluation written yet?)" if missing == METRICS else ""))
            runs.append(path)
            continue
        found = []
        for root, dirs, files in os.walk(path):
            dirs.sort()
            if CONFIG in files and METRICS in files:
                found.append(Path(root))
                dirs[:] = []  # a run's subfolders are its own (replay/)
        if not found:
            raise ToolError(f"{name}: not a run folder (no {CONFIG} and {METRICS}) and holds none")
        runs += found
    unique = []
    for run in runs:
        if run.resolve() not in {other.resolve() for other in unique}:
            unique.append(run)
    return unique


def read_config(run: Path) -> dict:
    """The run's config.json as a dict (needs at least ``task``)."""
    try:
        config = json.loads((run / CONFIG).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ToolError(f"{run / CONFIG}: not readable as JSON ({exc})") from None
    if not isinstance(config, dict) or not isinstance(config.get("task"), str):
        raise ToolError(f"{run / CONFIG}: not a run config (no \"task\")")
    return config


def read_metrics(run: Path) -> list[dict]:
    """The records of metrics.jsonl, in file order: dicts with an integer-valued ``step``.

    A last line without its newline is being written by a run in progress: it is skipped when it
    does not parse. Any other line that does not parse (or has no ``step``) is skipped with a
    warning.
    """
    path = run / METRICS
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ToolError(f"{path}: not readable ({exc})") from None
    records = []
    lines = text.split("\n")
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            step = record["step"]
            if isinstance(step, bool) or not isinstance(step, (int, float)) or not math.isfinite(step):
                raise ValueError
        except (ValueError, KeyError, TypeError):
            if number < len(lines):  # complete lines only; the unterminated last one is in flight
                warn(f"{path}:{number}: not a metrics record, skipped")
            continue
        records.append(record)
    return records


def read_evaluation(run: Path) -> dict | None:
    """The run's ``evaluation.json`` (``tools/evaluate.py --save``) as a dict, None when there is
    none. It holds at least ``frames`` (the checkpoint's frame), ``episodes``, ``return`` and
    ``success`` (Meta-World; else null)."""
    path = run / EVALUATION
    if not path.is_file():
        return None
    try:
        evaluation = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ToolError(f"{path}: not readable as JSON ({exc})") from None
    if not isinstance(evaluation, dict) or not all(key in evaluation for key in ("frames", "episodes", "return")):
        raise ToolError(f"{path}: not a tools/evaluate.py evaluation (needs frames, episodes, return); "
                        f"write it again with `python tools/evaluate.py {run} --save`")
    return evaluation


def last_eval_step(run: Path) -> int | None:
    """Frame of the run's last ``eval/return`` record, None when there is none (or no file)."""
    if not (run / METRICS).is_file():
        return None
    steps = [record["step"] for record in read_metrics(run) if "eval/return" in record]
    return int(max(steps)) if steps else None


def is_finished(run: Path, steps: int) -> bool:
    """A run is finished when metrics.jsonl holds an ``eval/return`` at a frame ≥ ``steps``: the
    training loop's last act is that final evaluation (train.py, paper Algorithm 1)."""
    last = last_eval_step(run)
    return last is not None and last >= steps


@contextlib.contextmanager
def no_rendering():
    """Within the block ``MUJOCO_GL`` is ``disable`` (when unset), then put back as it was.

    A tool that only reads task lists or checks a config must not touch rendering, and the
    training runs it starts must choose their OpenGL backend themselves. With
    ``MUJOCO_GL=disable`` nothing imported in the block (``envs``, or dm_control when a task name
    outside ``envs.TASKS`` is looked up) loads an OpenGL library or probes for a display, and
    no ``MUJOCO_GL`` chosen here leaks into the environment of the jobs.
    """
    saved = os.environ.get("MUJOCO_GL")
    os.environ["MUJOCO_GL"] = saved or "disable"
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop("MUJOCO_GL", None)
        else:
            os.environ["MUJOCO_GL"] = saved


def import_envs_quietly():
    """The project's ``envs`` module (for ``envs.TASKS``), imported under ``no_rendering()``."""
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    with no_rendering():
        import envs
    return envs
