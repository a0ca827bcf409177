r"""Crash-safe checkpoints and the pieces a resumed run needs (docs/runs.md).

A checkpoint is one torch file, written atomically: temporary file, flush, fsync, rename. A crash
at any moment (kill -9 included) leaves the previous checkpoint or the new one, never a torn file.
``write`` fills it with:

    format         FORMAT below; a file without it was not written by train.py
    agent          Agent.state_dict(): weights, slow critic, return normaliser, update/skip counts
    optimizer      LaProp state (per-parameter moments, step counts; AGC keeps no state)
    counters       the loop's Progress: frames, iterations, episodes, updates owed, next eval/log
    rng            python, numpy and torch (CPU and CUDA) generator states
    replay         Replay.state_dict() (ring position, fill, steps added, sampling generator) and
                   the name of the latents snapshot written just before; the steps themselves
                   are in the replay's chunk files
    metrics_bytes  length of metrics.jsonl at the checkpoint: a resumed run truncates it there
    config         the run's Config as a dict

Also here: the run folder around it (``check_logdir``, ``read`` to resume, ``prepare`` to bring a
folder back to its checkpoint). Depends on numpy and torch only; the agent and the replay
(``infra.replay_files.PersistentReplay``) are used through their methods (state_dict, flush,
save_latents, load, prune).
"""

from __future__ import annotations

import json
import random
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from infra.files import atomic_write, fsync_file, truncate

FORMAT = 1
KEYS = ("format", "agent", "optimizer", "counters", "rng", "replay", "metrics_bytes", "config")


class CheckpointError(ValueError):
    """A checkpoint or run folder that cannot be used; the message is one line."""


ADVICE = "move it away to start afresh in this folder, or use another --logdir"


# ---------------------------------------------------------------------------------- files
def save(path: Path, state: dict) -> None:
    """Write a checkpoint dict atomically (see ``atomic_write``)."""
    assert set(state) == set(KEYS), f"checkpoint keys {sorted(state)} != {sorted(KEYS)}"
    atomic_write(path, lambda handle: torch.save(state, handle))


def load(path: Path) -> dict:
    """Read a checkpoint; raise CheckpointError (one line) for a corrupt or foreign file.

    ``weights_only=True``: the file is unpickled without running code, so a foreign file cannot
    do anything worse than fail to load.
    """
    advice = ADVICE
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise CheckpointError(f"{path} is not a readable checkpoint ({reason}): {advice}") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT or not set(KEYS) <= set(state):
        found = sorted(state)[:5] if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"{path} was not written by this train.py (format {FORMAT}; found {found}): {advice}")
    return state


# ---------------------------------------------------------------------------------- run folder
def check_logdir(logdir: Path) -> Path:
    """Refuse a --logdir that is a file, lies inside a file or cannot be written; creates nothing."""
    if logdir.exists() and not logdir.is_dir():
        raise CheckpointError(f"--logdir {logdir} is a file: give a folder")
    probe = logdir.absolute()
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise CheckpointError(f"--logdir {logdir} lies inside {probe}, which is a file: give a folder")
    try:
        with tempfile.TemporaryFile(dir=probe):  # leaves no name behind (O_TMPFILE on Linux)
            pass
    except OSError as exc:
        raise CheckpointError(f"--logdir {logdir} is not writable ({exc.strerror} in {probe})") from None
    return logdir


def read(logdir: Path, config: dict, must_match, counters) -> dict | None:
    """The checkpoint in ``logdir`` to resume from, or None for a fresh run; reads only.

    Raises CheckpointError for a corrupt or foreign file or for one whose run differs in a field
    of ``must_match``, or whose counters lack a name of ``counters``; prints the other changed
    settings (a longer --steps, say), which a resume accepts.
    """
    path = logdir / "checkpoint.pt"
    if not path.is_file():
        return None
    saved = load(path)
    conflicts = config_conflicts(saved["config"], config, must_match)
    if conflicts:
        raise CheckpointError(f"{path} is from a different run ({'; '.join(conflicts)}): "
                              "resume with the saved settings, or use another --logdir")
    if not isinstance(saved["counters"], dict) or not set(counters) <= set(saved["counters"]):
        raise CheckpointError(f"{path} was not written by this train.py (its counters differ): {ADVICE}")
    changed = config_conflicts(saved["config"], config, [name for name in config
                                                         if name not in (*must_match, "logdir")])
    if changed:
        print(f"resuming with changed settings: {'; '.join(changed)}", file=sys.stderr)
    return saved


def agent_state(agent) -> dict:
    """agent.state_dict() without torch.compile's ``_orig_mod.`` in the names, so that a checkpoint
    loads whether or not either run compiled."""
    return {name.replace("_orig_mod.", ""): value for name, value in agent.state_dict().items()}


def restore(saved: dict, agent, replay, path: Path) -> list[str]:
    """Load weights, optimiser state and replay from ``saved``; returns the replay's warnings.

    Raises CheckpointError when the weights, optimiser or replay state do not fit (a damaged
    replay chunk is only a warning: the replay then holds fewer steps).
    """
    names = {name.replace("_orig_mod.", ""): name for name in agent.state_dict()}
    try:
        if set(saved["agent"]) != set(names):
            different = sorted(set(names) ^ set(saved["agent"]))[:3]
            raise ValueError(f"parameter names differ: {', '.join(different)}")
        agent.load_state_dict({names[name]: value for name, value in saved["agent"].items()})
        agent.optimizer.load_state_dict(saved["optimizer"])
        return replay.load(saved["replay"], saved["replay"].get("latents"))
    except (RuntimeError, ValueError, KeyError, TypeError, AttributeError) as exc:
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[-1].strip()[:200]
        raise CheckpointError(f"{path} does not fit this model ({reason}): {ADVICE}") from None


def write(logdir: Path, agent, replay, counters: dict, config: dict, metrics: Path) -> None:
    """Save all a resume needs, consistent at every instant of a crash.

    Order: the replay's unsaved steps, a latents snapshot, then checkpoint.pt naming both (its
    atomic rename is the commit point), then the replay files the new checkpoint does not need.
    """
    replay.flush()
    latents = replay.save_latents()
    save(logdir / "checkpoint.pt", {
        "format": FORMAT, "agent": agent_state(agent), "optimizer": agent.optimizer.state_dict(),
        "counters": counters, "rng": rng_state(), "replay": {**replay.state_dict(), "latents": latents},
        "metrics_bytes": fsync_file(metrics), "config": config})
    replay.prune(keep_latents=latents)


def prepare(logdir: Path, config: dict, saved: dict | None, replay) -> None:
    """Create the run folder, or bring a resumed one back to its checkpoint (the run's first write).

    metrics.jsonl is cut to its length at the checkpoint (no record after it is duplicated, none
    before it lost); replay files the checkpoint does not name and temporary files are removed. A
    folder without a checkpoint starts afresh: earlier records there are dropped.
    """
    logdir.mkdir(parents=True, exist_ok=True)
    atomic_write(logdir / "config.json", lambda handle: handle.write(json.dumps(config, indent=2).encode()))
    metrics, keep = logdir / "metrics.jsonl", saved["metrics_bytes"] if saved else 0
    if metrics.exists() and metrics.stat().st_size < keep:
        print(f"warning: {metrics} is shorter than at the checkpoint; records may be missing", file=sys.stderr)
    elif metrics.exists() and metrics.stat().st_size > keep:
        truncate(metrics, keep)
    replay.prune(keep_latents=saved["replay"].get("latents") if saved else None)
    (logdir / "checkpoint.pt.tmp").unlink(missing_ok=True)


# ---------------------------------------------------------------------------------- config
def config_conflicts(saved: dict, current: dict, fields) -> list[str]:
    """``name saved → current`` for every field in ``fields`` whose value differs."""
    return [f"--{name.replace('_', '-')} {saved.get(name)!r} → {current[name]!r}"
            for name in fields if saved.get(name) != current[name]]


# ---------------------------------------------------------------------------------- RNG
def rng_state() -> dict:
    """Every generator the agent draws from: python, numpy's global one, torch CPU and CUDA."""
    np_state = np.random.get_state(legacy=False)
    np_state["state"]["key"] = np_state["state"]["key"].tolist()  # plain ints: loadable with weights_only
    return {"python": random.getstate(), "numpy": np_state, "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def set_rng_state(state: dict) -> None:
    """Restore what ``rng_state`` returned (the CUDA states only when GPUs are visible)."""
    random.setstate(state["python"])
    np_state = dict(state["numpy"])
    np_state["state"] = {**np_state["state"], "key": np.asarray(np_state["state"]["key"], dtype=np.uint32)}
    np.random.set_state(np_state)
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])
