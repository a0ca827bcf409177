"""Runs that survive (docs/runs.md), at the debug size on synthetic_dot with one in-process env:

- kill -9 at random moments (one of them while a checkpoint file is being renamed into place),
  SIGTERM and SIGINT, then a rerun completes with continuous counters and readable files;
- a run stopped at an evaluation and resumed gives the same metrics, record for record, as the
  same run uninterrupted;
- the same seed and command give identical metrics;
- bad input: one `error:` line, exit code 2, no traceback, the logdir's files byte-identical;
- an injected NaN is skipped, counted and logged, never written back, and stops the run.
"""

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from infra import checkpoint
import envs
import train
from replay import Replay

ROOT = Path(__file__).resolve().parents[1]
# One env (SyncVectorEnv, in-process), 16×16 images; an update every 4 iterations after the first 66.
TINY = ["--task", "synthetic_dot", "--size", "debug", "--envs", "1", "--batch-size", "4", "--batch-length", "8",
        "--train-ratio", "8", "--eval-episodes", "1", "--log-every", "20", "--image-size", "16",
        "--replay-capacity", "400"]
# Runs os.replace slowly and notes each destination: a kill can then land mid-checkpoint.
SLOW_REPLACE = r'''
import os, sys, time
sys.path.insert(0, {root!r})
real_replace = os.replace
def replace(source, destination, *args, **kwargs):
    with open({marker!r}, "a") as handle:
        handle.write(os.path.basename(os.fspath(destination)) + "\n")
    time.sleep(0.3)
    return real_replace(source, destination, *args, **kwargs)
os.replace = replace
import train
sys.exit(train.cli(sys.argv[1:]))
'''


@pytest.fixture(autouse=True)
def one_torch_thread():
    """In-process runs on one intra-op thread, like the subprocesses (OMP_NUM_THREADS=1): the debug
    model is too small to gain from more, and on a shared machine extra threads only contend."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def child_env(**extra):
    return {**os.environ, "OMP_NUM_THREADS": "1", **extra}


def run_cli(*args, timeout=300, **extra_env):
    """``python train.py ARGS`` to completion; returns the CompletedProcess."""
    return subprocess.run([sys.executable, "train.py", *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=child_env(**extra_env))


def start(args, stderr_path: Path, script: Path | None = None) -> subprocess.Popen:
    """Start ``python train.py ARGS`` (or ``script`` ARGS) in the background, stderr to a file."""
    command = [sys.executable, str(script) if script else "train.py", *map(str, args)]
    return subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=open(stderr_path, "w"),
                            env=child_env())


def wait_until(condition, proc: subprocess.Popen, stderr_path: Path, timeout=120.0):
    deadline = time.time() + timeout
    while not condition():
        assert proc.poll() is None, f"run exited early ({proc.returncode}):\n{stderr_path.read_text()[-3000:]}"
        assert time.time() < deadline, f"timed out:\n{stderr_path.read_text()[-3000:]}"
        time.sleep(0.01)


def records(logdir: Path) -> list:
    path = logdir / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def checkpoint_step(logdir: Path) -> int:
    path = logdir / "checkpoint.pt"
    return checkpoint.load(path)["counters"]["step"] if path.exists() else -1


class CheckpointWatch:
    """How many checkpoints past frame ``step`` this logdir has seen, polled cheaply (a checkpoint is
    renamed into place, so a new one is a new inode). Unlike metrics.jsonl, which may still hold
    records a killed run wrote after its last checkpoint until the next run truncates it, only the
    running process can write a checkpoint past ``step``; and it writes them inside the training
    loop, where SIGINT/SIGTERM are handled."""

    def __init__(self, logdir: Path, step: int):
        self.path, self.step, self.seen, self.count = logdir / "checkpoint.pt", step, None, 0

    def __call__(self) -> int:
        try:
            stat = self.path.stat()
        except FileNotFoundError:
            return self.count
        if (stat.st_ino, stat.st_mtime_ns) != self.seen:
            self.seen = (stat.st_ino, stat.st_mtime_ns)
            if checkpoint.load(self.path)["counters"]["step"] > self.step:
                self.count += 1
        return self.count


def strictly_increasing(values) -> bool:
    return all(a < b for a, b in zip(values, values[1:]))


def snapshot(folder: Path) -> dict:
    """Every file under ``folder`` (relative path → bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------------------ kill and resume
def test_killed_and_stopped_run_resumes_to_completion_with_continuous_counters(tmp_path):
    rng = random.Random(2024)
    logdir, log = tmp_path / "run", tmp_path / "stderr.txt"
    args = [*TINY, "--steps", 800, "--eval-every", 40, "--logdir", logdir]

    # 1. kill -9 while a checkpoint is being committed (its replay chunk, its latents snapshot, or
    #    checkpoint.pt itself): the complete temporary file is written but not yet renamed.
    marker, script = tmp_path / "replaced.txt", tmp_path / "slow_replace.py"
    script.write_text(SLOW_REPLACE.format(root=str(ROOT), marker=str(marker)))
    for target in ("chunk-", "-stoch.npy", "checkpoint.pt"):
        marker.write_text("")
        proc = start(args, log, script)
        wait_until(lambda: sum(target in line for line in marker.read_text().splitlines()) >= 2, proc, log)
        proc.kill()
        proc.wait()
        assert list(logdir.rglob("*.tmp")), "the kill should have landed between write and rename"
        assert checkpoint_step(logdir) >= 0  # the previous checkpoint is intact

    # 2. kill -9 at random moments.
    for _ in range(2):
        before = checkpoint_step(logdir)
        proc = start(args, log)
        wanted, watch = rng.randint(1, 2), CheckpointWatch(logdir, before)
        wait_until(lambda: watch() >= wanted, proc, log)
        time.sleep(rng.uniform(0.0, 0.4))
        proc.kill()
        proc.wait()

    # 3. SIGTERM and SIGINT: a checkpoint at the current frame, then exit 143 / 130.
    for signum, code in ((signal.SIGTERM, 143), (signal.SIGINT, 130)):
        before = checkpoint_step(logdir)
        proc, watch = start(args, log), CheckpointWatch(logdir, before)
        wait_until(lambda: watch() >= 1, proc, log)
        time.sleep(rng.uniform(0.0, 0.3))
        proc.send_signal(signum)
        assert proc.wait(timeout=120) == code, log.read_text()[-3000:]
        assert f"stopped by {signal.Signals(signum).name}" in log.read_text()
        saved = checkpoint.load(logdir / "checkpoint.pt")
        assert saved["metrics_bytes"] == (logdir / "metrics.jsonl").stat().st_size
        assert max(r["step"] for r in records(logdir)) <= saved["counters"]["step"]

    # 4. Run to the end.
    result = run_cli(*args)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "resuming at frame" in result.stderr
    history = records(logdir)
    assert [r["step"] for r in history if "eval/return" in r] == list(range(0, 801, 40))
    for key in ("train/loss/total", "episode/return"):
        assert strictly_increasing([r["step"] for r in history if key in r]), key
    updates = [r["opt/updates"] for r in history if "train/loss/total" in r]
    assert updates and strictly_increasing(updates)
    final = checkpoint.load(logdir / "checkpoint.pt")
    assert final["counters"]["step"] == 800 and final["agent"]["updates"] == final["counters"]["updates"]
    assert not list(logdir.rglob("*.tmp"))
    for chunk in (logdir / "replay").glob("chunk-*.npz"):
        with np.load(chunk) as arrays:
            assert arrays["image"].dtype == np.uint8
    # Rerunning a finished run changes nothing.
    before = snapshot(logdir)
    again = run_cli(*args)
    assert again.returncode == 0 and "complete" in again.stderr and snapshot(logdir) == before


# ------------------------------------------------------------------------------ equivalence
@pytest.fixture
def same_start_dot(monkeypatch):
    """synthetic_dot with every episode starting at the same position: at an episode boundary a
    freshly started env is then indistinguishable from one that went on, as a restorable env would
    be. (Our envs cannot be checkpointed; a resumed run restarts them, see the README.)"""
    real_reset = envs.SyntheticDot.reset

    def reset(self):
        self._rng = np.random.default_rng(7)
        return real_reset(self)

    monkeypatch.setattr(envs.SyntheticDot, "reset", reset)


def tiny_config(logdir: Path, steps: int, **overrides) -> train.Config:
    values = dict(task="synthetic_dot", size="debug", steps=steps, envs=1, batch_size=4, batch_length=8,
                  train_ratio=8, eval_every=200, eval_episodes=1, log_every=20, image_size=16,
                  replay_capacity=400, logdir=str(logdir), **train.SIZES["debug"])
    return train.Config(**{**values, **overrides})


def test_run_stopped_at_an_evaluation_and_resumed_equals_the_uninterrupted_run(tmp_path, same_start_dot):
    """Frame 400 is an evaluation and (episodes of 100 frames, one env) an episode boundary, so
    everything else (weights, optimiser, replay with its write-back latents and sampling
    generator, counters, owed updates, torch/numpy/python generators) must carry over exactly."""
    train.main(tiny_config(tmp_path / "whole", 800))
    train.main(tiny_config(tmp_path / "split", 400))
    train.main(tiny_config(tmp_path / "split", 800))  # resumes: a longer --steps is allowed
    whole = (tmp_path / "whole" / "metrics.jsonl").read_text().splitlines()
    split = (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()
    train_steps = [json.loads(line)["step"] for line in whole if "train/loss/total" in line]
    assert min(train_steps) < 400 < max(train_steps)  # updates on both sides of the resume
    assert whole == split
    weights = [checkpoint.load(tmp_path / name / "checkpoint.pt")["agent"] for name in ("whole", "split")]
    assert all(torch.equal(weights[0][name], weights[1][name]) for name in weights[0])


def test_same_seed_and_command_give_identical_metrics(tmp_path):
    args = [*TINY, "--steps", 240, "--eval-every", 120]
    for name in ("a", "b"):
        result = run_cli(*args, "--logdir", tmp_path / name)
        assert result.returncode == 0, result.stderr[-3000:]
    first, second = ((tmp_path / name / "metrics.jsonl").read_text() for name in ("a", "b"))
    assert "train/loss/total" in first and first == second


# ------------------------------------------------------------------------------ bad input
@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A real (tiny) run folder: checkpoint, replay files, metrics."""
    logdir = tmp_path_factory.mktemp("finished") / "run"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train.main(tiny_config(logdir, 4, eval_every=2))
    finally:
        torch.set_num_threads(threads)
    return logdir


def assert_one_error_line(result, message: str, code: int = 2):
    assert result.returncode == code, result.stderr[-3000:]
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and message in errors[0], result.stderr[-3000:]


TINY_RUN = [*TINY, "--steps", "8", "--eval-every", "2"]


@pytest.mark.parametrize("args, message", [
    (["--task", "walker_wlak"], "walker_walk"),
    (["--size", "huge"], "invalid choice: 'huge'"),
    (["--steps", "-5"], "--steps must be a positive integer"),
    (["--batch-size", "0"], "--batch-size must be a positive integer"),
    (["--batch-length", "2.5"], "--batch-length: expects an integer"),
    (["--eval-every", "ten"], "--eval-every: expects a number"),
    (["--batch-size", "1", "--batch-length", "1"], "at least 2"),
    (["--device", "tpu"], "--device"),
    (["--device", "cuda"], "no GPU is visible"),
    (["--replay-capacity", "1e12"], "lower --replay-capacity"),
    (["--obs", "state"], "is from a different run (--obs 'pixels' → 'state')"),
    (["--deter", "128"], "is from a different run (--deter 64 → 128)"),
], ids=["unknown-task", "unknown-size", "negative-steps", "zero-batch", "fractional-length", "word-number",
        "batch-times-length", "unknown-device", "cuda-without-gpu", "replay-exceeds-memory", "other-obs",
        "other-model"])
def test_bad_input_leaves_the_run_folder_untouched(tmp_path, finished_run, args, message):
    if "cuda" in args and torch.cuda.is_available():
        pytest.skip("a GPU is visible")
    logdir = tmp_path / "run"
    shutil.copytree(finished_run, logdir)
    before = snapshot(logdir)
    assert_one_error_line(run_cli(*TINY_RUN, "--logdir", logdir, *args), message)
    assert snapshot(logdir) == before


def corrupt(path: Path):
    path.write_bytes(os.urandom(4096))


def foreign(path: Path):
    torch.save({"weight": torch.randn(4, 4)}, path)


def reshaped(path: Path):
    saved = torch.load(path, weights_only=True)
    name = next(iter(saved["agent"]))
    saved["agent"][name] = torch.zeros(3, 3)
    torch.save(saved, path)


@pytest.mark.parametrize("damage, message", [
    (corrupt, "is not a readable checkpoint"),
    (foreign, "was not written by this train.py"),
    (reshaped, "does not fit this model"),
], ids=["random-bytes", "foreign-torch-file", "other-shapes"])
def test_unusable_checkpoint_is_refused(tmp_path, finished_run, damage, message):
    logdir = tmp_path / "run"
    shutil.copytree(finished_run, logdir)
    damage(logdir / "checkpoint.pt")
    before = snapshot(logdir)
    assert_one_error_line(run_cli(*TINY_RUN, "--logdir", logdir), message)
    assert snapshot(logdir) == before


def test_logdir_that_is_a_file_or_inside_one_or_not_writable(tmp_path):
    file = tmp_path / "notes.txt"
    file.write_text("keep me")
    assert_one_error_line(run_cli(*TINY_RUN, "--logdir", file), "is a file")
    assert_one_error_line(run_cli(*TINY_RUN, "--logdir", file / "run"), "which is a file")
    assert file.read_text() == "keep me"
    if os.geteuid() == 0:  # root writes anywhere a mode allows nothing; /sys refuses even root
        assert_one_error_line(run_cli(*TINY_RUN, "--logdir", "/sys/r2dreamer-test-run"), "is not writable")
    else:
        locked = tmp_path / "locked"
        locked.mkdir()
        (locked / "keep.txt").write_text("keep me")
        locked.chmod(0o500)
        try:
            assert_one_error_line(run_cli(*TINY_RUN, "--logdir", locked), "is not writable")
        finally:
            locked.chmod(0o700)
        assert sorted(p.name for p in locked.iterdir()) == ["keep.txt"]


def test_missing_rendering_backend_is_one_line_naming_the_packages(tmp_path):
    """EGL with no vendor library behaves as a machine without a usable EGL driver."""
    (tmp_path / "keep.txt").write_text("keep me")
    result = run_cli("--task", "walker_walk", "--size", "debug", "--envs", "1", "--steps", "10",
                     "--logdir", tmp_path, MUJOCO_GL="egl", __EGL_VENDOR_LIBRARY_FILENAMES="/nonexistent.json")
    assert_one_error_line(result, "MUJOCO_GL")
    assert "apt-get install" in result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]


# ------------------------------------------------------------------------------ non-finite
def test_injected_nan_is_skipped_logged_kept_out_of_the_replay_and_stops_the_run(tmp_path, monkeypatch, capsys):
    real_sample, real_write = Replay.sample, Replay.write_latents
    samples, written = [], []

    def sample(self, batch, length):  # from the 4th update on, every batch has a NaN reward
        out = real_sample(self, batch, length)
        samples.append(out)
        if len(samples) > 3:
            out["reward"] = torch.full_like(out["reward"], float("nan"))
        return out

    def write_latents(self, sample, stoch, deter):  # (finite batch, finite latents, the stored latents)
        written.append((bool(torch.isfinite(sample["reward"]).all()),
                        all(bool(torch.isfinite(x).all()) for x in (stoch, deter)),
                        torch.equal(stoch, sample["stoch"][:, 1:]) and torch.equal(deter, sample["deter"][:, 1:])))
        return real_write(self, sample, stoch, deter)

    monkeypatch.setattr(Replay, "sample", sample)
    monkeypatch.setattr(Replay, "write_latents", write_latents)
    # Updates from frame 22 on, one per 8 frames: good ones at 22, 30, 38, the evaluation and
    # checkpoint at 40, then skips at 46, 54, 62 (the run stops before the next evaluation).
    code = train.cli([*TINY, "--steps", "600", "--eval-every", "40", "--max-skips", "3", "--logdir", str(tmp_path)])
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert code == 3 and len(errors) == 1 and "3 consecutive updates" in errors[0], errors
    # the good updates wrote fresh posteriors; the skipped ones gave the stored latents back (no
    # change), and the third skip stopped the run before its write-back
    assert written == [(True, True, False)] * 3 + [(False, True, True)] * 2
    batch = torch.load(tmp_path / "nonfinite_batch.pt", weights_only=True)
    assert torch.isnan(batch["reward"]).all()
    skips = [r for r in records(tmp_path) if "opt/skips_in_a_row" in r]
    assert [r["opt/skips_in_a_row"] for r in skips] == [1, 2, 3] and skips[-1]["opt/skipped"] == 3
    saved = checkpoint.load(tmp_path / "checkpoint.pt")  # the last good one, before the skips
    assert saved["counters"]["step"] == 40 and int(saved["agent"]["skipped"]) == 0
    assert all(bool(torch.isfinite(value.float()).all()) for value in saved["agent"].values())
