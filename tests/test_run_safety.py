"""How a run folder survives (docs/runs.md), at the debug size on synthetic_dot:

- the folder is locked before its checkpoint is read;
- a folder with a run's data but no checkpoint.pt is refused, not wiped;
- a SIGTERM delivered twice (process group + a forwarding wrapper), and again while saving, still
  ends with a checkpoint and exit 143; a kill -9 leaves the env workers quiet;
- a checkpoint followed only by skipped updates leaves the one before it as the way back;
- a torn last line of metrics.jsonl is cut back on resume;
- a stop inside the frame-0 evaluation resumes to the same records as the uninterrupted run;
- a full disk ends with one line, the previous checkpoint intact and no temporary files;
- a skipped update leaves the slow critic as it was.
"""

import errno
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import envs
import train
from infra import checkpoint, files
from infra.replay_files import PersistentReplay
from infra.run import Stopped
from replay import Replay, replay_spec

ROOT = Path(__file__).resolve().parents[1]
PREVIOUS = "checkpoint-previous.pt"  # the checkpoint kept beside checkpoint.pt (docs/runs.md)
# One env (in-process), 16×16 images; updates from frame 22 on, one per 8 frames.
TINY = ["--task", "synthetic_dot", "--size", "debug", "--envs", "1", "--batch-size", "4", "--batch-length", "8",
        "--train-ratio", "8", "--eval-episodes", "1", "--log-every", "20", "--image-size", "16",
        "--replay-capacity", "400", "--video-every", "0"]


@pytest.fixture(autouse=True)
def one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def tiny_config(logdir: Path, steps: int, **overrides) -> train.Config:
    values = dict(task="synthetic_dot", size="debug", steps=steps, envs=1, batch_size=4, batch_length=8,
                  train_ratio=8, eval_every=20, eval_episodes=1, log_every=20, image_size=16,
                  replay_capacity=400, video_every=0, logdir=str(logdir), **train.SIZES["debug"])
    return train.Config(**{**values, **overrides})


def snapshot(folder: Path) -> dict:
    """Every file under ``folder`` (relative path → bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def records(logdir: Path) -> list:
    return [json.loads(line) for line in (logdir / "metrics.jsonl").read_text().splitlines()]


def error_lines(capsys) -> list:
    return [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]


def named_latents(logdir: Path) -> set:
    """The latents files the kept checkpoints name."""
    names = set()
    for name in ("checkpoint.pt", PREVIOUS):
        if (logdir / name).exists():
            prefix = checkpoint.load(logdir / name)["replay"]["latents"]
            names |= {f"{prefix}-stoch.npy", f"{prefix}-deter.npy"}
    return names


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    """A finished tiny run: checkpoints at frames 20 (checkpoint-previous.pt) and 40, replay chunks,
    train and evaluation records."""
    logdir = tmp_path_factory.mktemp("run_safety") / "run"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train.main(tiny_config(logdir, 40))
    finally:
        torch.set_num_threads(threads)
    return logdir


def copy_of(run_folder: Path, tmp_path: Path) -> Path:
    logdir = tmp_path / "run"
    shutil.copytree(run_folder, logdir)
    return logdir


# ------------------------------------------------------------------------------ lock, then read
def test_a_second_trainer_is_refused_before_it_reads_the_checkpoint(run_folder, tmp_path, monkeypatch, capsys):
    """Were the checkpoint read before the lock was tried, the trainer holding the folder could stop
    in between (writing a newer checkpoint), and the second one would then take the lock, resume
    from the older checkpoint and cut the first one's later records and replay files. Here the
    holder lets go the moment anything reads the checkpoint: nothing may read it."""
    logdir = copy_of(run_folder, tmp_path)
    before = snapshot(logdir)
    holder = open(logdir / ".lock", "a")
    fcntl.flock(holder, fcntl.LOCK_EX | fcntl.LOCK_NB)  # a running trainer
    reads, real_read = [], checkpoint.read

    def read(*args, **kwargs):
        reads.append(args[0])
        holder.close()  # the running trainer stops right after the read
        return real_read(*args, **kwargs)

    monkeypatch.setattr(checkpoint, "read", read)
    code = train.cli([*TINY, "--steps", "80", "--eval-every", "20", "--logdir", str(logdir)])
    errors = error_lines(capsys)
    holder.close()
    assert code == 2 and len(errors) == 1 and "another train.py is running" in errors[0], errors
    assert reads == [] and snapshot(logdir) == before


def test_bad_input_for_a_new_folder_creates_nothing(tmp_path, capsys):
    """The lock is taken first, creating the folder and .lock; a refusal takes both back."""
    logdir = tmp_path / "new" / "run"
    assert train.cli([*TINY, "--steps", "80", "--replay-capacity", "1e12", "--logdir", str(logdir)]) == 2
    errors = error_lines(capsys)
    assert len(errors) == 1 and "lower --replay-capacity" in errors[0], errors
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------ no checkpoint.pt
@pytest.mark.parametrize("damage, message", [
    ("missing", "holds a run's data (2 replay chunk files, metrics.jsonl with records up to frame 40, "
                "checkpoint-previous.pt) but no checkpoint.pt: rename checkpoint-previous.pt to checkpoint.pt"),
    ("both-missing", "holds a run's data (2 replay chunk files, metrics.jsonl with records up to frame 40) but no "
                     "checkpoint.pt: put its checkpoint.pt back to resume"),
    ("a-folder", "checkpoint.pt is not a file"),
], ids=["missing", "both-missing", "a-folder"])
def test_a_run_folder_without_its_checkpoint_is_refused_not_wiped(run_folder, tmp_path, capsys, damage, message):
    logdir = copy_of(run_folder, tmp_path)
    (logdir / "checkpoint.pt").unlink()
    if damage == "both-missing":
        (logdir / PREVIOUS).unlink(missing_ok=True)
    if damage == "a-folder":
        (logdir / "checkpoint.pt").mkdir()
    before = snapshot(logdir)
    code = train.cli([*TINY, "--steps", "80", "--eval-every", "20", "--logdir", str(logdir)])
    errors = error_lines(capsys)
    assert code == 2 and len(errors) == 1 and message in errors[0], errors
    assert snapshot(logdir) == before and (logdir / "checkpoint.pt").is_dir() == (damage == "a-folder")


def test_a_folder_stopped_before_its_first_checkpoint_starts_afresh(tmp_path):
    """Only the frame-0 records and an empty latents snapshot: nothing of a run to keep."""
    (tmp_path / "replay").mkdir()
    (tmp_path / "replay" / "latents-000000000000-stoch.npy").write_bytes(b"")
    (tmp_path / "metrics.jsonl").write_text('{"step": 0, "eval/return": -50.0}\n')
    assert checkpoint.read(tmp_path, {}, (), ()) is None
    (tmp_path / "metrics.jsonl").write_text('{"step": 0, "eval/return": -50.0}\n{"step": 30, "train/x": 1}\n')
    with pytest.raises(checkpoint.CheckpointError, match="records up to frame 30"):
        checkpoint.read(tmp_path, {}, (), ())


# ------------------------------------------------------------------------------ signals, kill -9
# train.py whose os.replace is slow and noted (a signal can then land while a checkpoint is written);
# under the main guard, as the env workers (spawned) import this file too.
SLOW_REPLACE = r'''
import os, sys, time
sys.path.insert(0, {root!r})
if __name__ == "__main__":
    with open({pid!r}, "w") as handle:
        handle.write(str(os.getpid()))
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


def wait_until(condition, proc, log: Path, timeout=180.0):
    deadline = time.time() + timeout
    while not condition():
        assert proc.poll() is None, f"exited early ({proc.returncode}):\n{log.read_text()[-3000:]}"
        assert time.time() < deadline, f"timed out:\n{log.read_text()[-3000:]}"
        time.sleep(0.02)


def test_a_sigterm_forwarded_again_and_one_while_saving_still_checkpoint(tmp_path):
    """``timeout`` passes a SIGTERM to the process group on to train.py once more, and a third comes
    while the checkpoint is being written (its renames are slowed down): the save finishes, exit 143."""
    logdir, log = tmp_path / "run", tmp_path / "stderr.txt"
    marker, pid, script = tmp_path / "replaced.txt", tmp_path / "pid.txt", tmp_path / "slow_replace.py"
    marker.write_text("")
    script.write_text(SLOW_REPLACE.format(root=str(ROOT), pid=str(pid), marker=str(marker)))
    args = [*TINY, "--envs", "2", "--steps", "2000", "--eval-every", "40", "--logdir", logdir]
    proc = subprocess.Popen(["timeout", "-s", "TERM", "600", sys.executable, str(script), *map(str, args)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=open(log, "w"), start_new_session=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        wait_until(lambda: marker.read_text().split().count("checkpoint.pt") >= 2, proc, log)  # frame 40
        time.sleep(0.5)  # the loop goes on past it: the stop has a frame to save
        renames = len(marker.read_text().splitlines())
        os.killpg(proc.pid, signal.SIGTERM)  # train.py gets it, and timeout sends it on
        wait_until(lambda: len(marker.read_text().splitlines()) > renames, proc, log)  # the stop's save is under way
        os.kill(int(pid.read_text()), signal.SIGTERM)
        assert proc.wait(timeout=180) == 143, log.read_text()[-3000:]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    text = log.read_text()
    assert "stopped by SIGTERM" in text and "interrupted" not in text, text[-3000:]
    saved = checkpoint.load(logdir / "checkpoint.pt")
    assert saved["metrics_bytes"] == (logdir / "metrics.jsonl").stat().st_size
    assert max(r["step"] for r in records(logdir)) <= saved["counters"]["step"]
    assert saved["counters"]["step"] > 0 and not list(logdir.rglob("*.tmp"))


def children(pid: int) -> list:
    """The live processes whose parent is ``pid``."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry.name))
    return found


def alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


# The envs of a train.py with --envs 2, stepped, then waiting (a worker waits for its next command).
TWO_ENVS = r'''
import sys, time
sys.path.insert(0, {root!r})
from envs import VectorEnv
if __name__ == "__main__":
    env = VectorEnv("synthetic_dot", 0, 2, size=(16, 16))
    env.reset()
    for _ in range(3):
        env.step([[0.0, 0.0]] * 2)
    print("ready", flush=True)
    time.sleep(600)
'''


def test_env_workers_exit_quietly_when_the_main_process_is_killed(tmp_path):
    log, script = tmp_path / "stderr.txt", tmp_path / "two_envs.py"
    script.write_text(TWO_ENVS.format(root=str(ROOT)))
    proc = subprocess.Popen([sys.executable, str(script)], cwd=ROOT, stdout=subprocess.PIPE, stderr=open(log, "w"),
                            text=True)
    try:
        assert proc.stdout.readline() == "ready\n", log.read_text()[-3000:]
        helpers = children(proc.pid)  # two env workers and multiprocessing's resource tracker
        assert len(helpers) >= 2, helpers
    finally:
        proc.kill()  # kill -9 of the main process
        proc.wait()
    deadline = time.time() + 60
    while any(alive(pid) for pid in helpers):
        assert time.time() < deadline, "the env workers outlived the main process"
        time.sleep(0.05)
    text = log.read_text()
    for noise in ("Traceback", "BrokenPipeError", "EOFError", "leaked semaphore"):
        assert noise not in text, text[-3000:]


# ------------------------------------------------------------------------------ a poisoned checkpoint
def test_a_checkpoint_followed_only_by_skipped_updates_leaves_the_one_before(tmp_path, capsys):
    """At --lr 1e30 the first update is finite and blows the weights up to ~1e27; the frame-40
    evaluation checkpoints them, and every update after is skipped. The stop names the checkpoint
    before (frame 0), and resuming from it as the message says works at a sane --lr."""
    args = [*TINY, "--eval-every", "40", "--max-skips", "3", "--logdir", str(tmp_path)]
    assert train.cli([*args, "--steps", "400", "--lr", "1e30"]) == 3
    errors = error_lines(capsys)
    assert len(errors) == 1 and f"{tmp_path / PREVIOUS} (frame 0), by renaming that file to checkpoint.pt" \
        in errors[0], errors
    poisoned = checkpoint.load(tmp_path / "checkpoint.pt")
    assert poisoned["counters"]["step"] == 40
    assert max(float(v.abs().max()) for v in poisoned["agent"].values() if v.is_floating_point()) > 1e20
    os.replace(tmp_path / PREVIOUS, tmp_path / "checkpoint.pt")
    assert train.cli([*args, "--steps", "60"]) == 0
    assert "resuming at frame 0" in capsys.readouterr().err
    final = checkpoint.load(tmp_path / "checkpoint.pt")
    assert final["counters"]["step"] == 60 and final["counters"]["skips_in_a_row"] == 0
    assert int(final["agent"]["updates"]) > 0 and int(final["agent"]["skipped"]) == 0
    assert all(bool(torch.isfinite(v).all()) for v in final["agent"].values() if v.is_floating_point())
    assert [r["step"] for r in records(tmp_path) if "eval/return" in r] == [0, 40, 60]


# ------------------------------------------------------------------------------ metrics.jsonl
def test_a_torn_last_line_of_metrics_is_cut_back_on_resume(run_folder, tmp_path, capsys):
    logdir = copy_of(run_folder, tmp_path)
    text = (logdir / "metrics.jsonl").read_bytes()
    saved = checkpoint.load(logdir / "checkpoint.pt")
    assert saved["metrics_bytes"] == len(text)
    (logdir / "metrics.jsonl").write_bytes(text[:-10])  # a torn final write
    train.main(tiny_config(logdir, 60))
    assert "shorter than at the checkpoint" in capsys.readouterr().err
    lines = (logdir / "metrics.jsonl").read_text().splitlines()
    assert all(isinstance(json.loads(line), dict) for line in lines)  # every line is valid JSON
    kept = text[:text[:-10].rfind(b"\n") + 1].decode().splitlines()
    assert lines[:len(kept)] == kept and max(json.loads(line)["step"] for line in lines) == 60


# ------------------------------------------------------------------------------ a stop inside an evaluation
def test_a_stop_inside_the_frame_0_evaluation_resumes_to_the_same_records(tmp_path, monkeypatch):
    train.main(tiny_config(tmp_path / "whole", 60))
    real_step, calls = envs.SyntheticDot.step, []

    def step(self, action):  # the first env steps are the frame-0 evaluation's
        calls.append(None)
        if len(calls) == 5:
            os.kill(os.getpid(), signal.SIGTERM)
        return real_step(self, action)

    monkeypatch.setattr(envs.SyntheticDot, "step", step)
    with pytest.raises(Stopped):
        train.main(tiny_config(tmp_path / "split", 60))
    assert checkpoint.load(tmp_path / "split" / "checkpoint.pt")["counters"]["step"] == 0
    monkeypatch.setattr(envs.SyntheticDot, "step", real_step)
    train.main(tiny_config(tmp_path / "split", 60))
    whole, split = ((tmp_path / name / "metrics.jsonl").read_text() for name in ("whole", "split"))
    assert "train/loss/total" in whole and whole == split


# ------------------------------------------------------------------------------ a full disk
def test_too_little_free_space_for_a_checkpoint_stops_with_one_line(tmp_path, monkeypatch, capsys):
    real = shutil.disk_usage

    def disk_usage(path):  # full once the frame-0 checkpoint is written
        usage = real(path)
        return usage._replace(free=0) if (tmp_path / "checkpoint.pt").exists() else usage

    monkeypatch.setattr(shutil, "disk_usage", disk_usage)
    assert train.cli([*TINY, "--steps", "60", "--eval-every", "20", "--logdir", str(tmp_path)]) == 2
    errors = error_lines(capsys)
    assert len(errors) == 1 and "not enough free disk space" in errors[0] and \
        f"{tmp_path / 'checkpoint.pt'} (frame 0) is intact" in errors[0], errors
    assert checkpoint.load(tmp_path / "checkpoint.pt")["counters"]["step"] == 0
    assert not list(tmp_path.rglob("*.tmp"))
    assert {p.name for p in (tmp_path / "replay").glob("latents-*")} == named_latents(tmp_path)


class FullDisk:
    """A file whose writes fail with ENOSPC after ``room`` bytes."""

    def __init__(self, handle, room=1000):
        self.handle, self.room = handle, room

    def write(self, data):
        self.room -= len(data)
        if self.room < 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self.handle.write(data)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.handle.close()

    def __getattr__(self, name):
        return getattr(self.handle, name)


def test_a_disk_that_fills_during_a_checkpoint_leaves_the_previous_one(tmp_path, monkeypatch, capsys):
    real_open = open

    def full_open(path, *args, **kwargs):  # the checkpoint file after the frame-0 one hits a full disk
        handle = real_open(path, *args, **kwargs)
        full = str(path).endswith("checkpoint.pt.tmp") and (tmp_path / "checkpoint.pt").exists()
        return FullDisk(handle) if full else handle

    monkeypatch.setattr(files, "open", full_open, raising=False)
    assert train.cli([*TINY, "--steps", "60", "--eval-every", "20", "--logdir", str(tmp_path)]) == 2
    errors = error_lines(capsys)
    assert len(errors) == 1 and "could not write a checkpoint" in errors[0] and "No space left on device" in \
        errors[0] and "(frame 0) is intact" in errors[0], errors
    assert checkpoint.load(tmp_path / "checkpoint.pt")["counters"]["step"] == 0
    assert not list(tmp_path.rglob("*.tmp")) and not (tmp_path / PREVIOUS).exists()
    assert {p.name for p in (tmp_path / "replay").glob("latents-*")} == named_latents(tmp_path)


class TornWrite(FullDisk):
    """A file whose first write stores 10 bytes, then fails with ENOSPC (a disk full mid-record)."""

    def write(self, data):
        self.handle.write(data[:10])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_a_disk_that_fills_while_appending_metrics_is_one_line_and_the_run_resumes(tmp_path, monkeypatch, capsys):
    from infra import logger
    real_open, appends = open, []

    def full_open(path, *args, **kwargs):  # the 4th record (after the first checkpoint) hits a full disk
        handle = real_open(path, *args, **kwargs)
        if str(path).endswith("metrics.jsonl") and args[:1] == ("a",):
            appends.append(path)
            return TornWrite(handle) if len(appends) == 4 else handle
        return handle

    monkeypatch.setattr(logger, "open", full_open, raising=False)
    args = [*TINY, "--steps", "60", "--eval-every", "20", "--logdir", str(tmp_path)]
    assert train.cli(args) == 2
    errors = error_lines(capsys)
    assert len(errors) == 1 and "could not append to" in errors[0] and "No space left on device" in errors[0] and \
        "run the same command again to resume" in errors[0], errors
    torn = (tmp_path / "metrics.jsonl").read_text()
    whole = [json.loads(line) for line in torn.splitlines()[:-1]]
    last_eval = max(r["step"] for r in whole if "eval/return" in r)  # each evaluation is followed by a checkpoint
    assert checkpoint.load(tmp_path / "checkpoint.pt")["counters"]["step"] == last_eval == 20
    assert not torn.endswith("\n")  # the record the disk cut short
    monkeypatch.undo()
    assert train.cli(args) == 0  # space again: the same command resumes and finishes
    done = records(tmp_path)  # every line whole JSON again
    assert [r["step"] for r in done if "eval/return" in r] == [0, 20, 40, 60]


def test_a_replay_chunk_that_cannot_be_written_is_one_line(tmp_path, monkeypatch):
    spec = {"image": ((4, 4, 3), torch.uint8), "action": ((2,), torch.float32), "reward": ((), torch.float32),
            "is_first": ((), torch.bool), "is_last": ((), torch.bool), "is_terminal": ((), torch.bool),
            "stoch": ((3, 4), torch.float32), "deter": ((5,), torch.float32)}
    replay = PersistentReplay(40, 1, spec, directory=tmp_path, chunk_steps=2)

    def full(handle, **arrays):
        handle.write(b"part of a chunk")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(np, "savez_compressed", full)
    step = {name: torch.zeros((1, *shape), dtype=dtype) for name, (shape, dtype) in spec.items()}
    replay.add(step)
    with pytest.raises(checkpoint.CheckpointError, match="could not write a replay chunk") as info:
        replay.add(step)
    assert "\n" not in str(info.value) and "No space left on device" in str(info.value)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------ the slow critic
def test_a_skipped_update_keeps_the_critic_and_moves_the_slow_critic_before_the_losses(tmp_path):
    """The slow critic's EMA step comes before the losses (the official order), so a skipped
    update has taken it: θ' ← 0.02 θ + 0.98 θ' with the critic θ it kept; the weights, the
    optimiser state and the update count stay as they were."""
    cfg = tiny_config(tmp_path, 100, batch_size=3, batch_length=6)
    obs_space = {"image": ((16, 16, 3), np.dtype(np.uint8))}
    torch.manual_seed(0)
    agent = train.build_agent(cfg, obs_space, 2, torch.device("cpu"))
    with torch.no_grad():  # a critic away from its slow copy, so that an EMA step would move it
        for weight in agent.behavior.critic.parameters():
            weight.add_(0.1 * torch.randn_like(weight))
    replay = Replay(40, 1, replay_spec(obs_space, 2, cfg.stoch, cfg.classes, cfg.deter))
    rng, state = np.random.default_rng(0), agent.initial_state(1, torch.device("cpu"))
    for t in range(20):
        obs = {"image": torch.as_tensor(rng.integers(0, 256, (1, 16, 16, 3)), dtype=torch.uint8),
               "reward": torch.tensor([1.0]), "is_first": torch.tensor([t == 0]),
               "is_last": torch.tensor([False]), "is_terminal": torch.tensor([False])}
        action, state = agent.act(obs, state)
        replay.add({**obs, "action": action, "stoch": state[0], "deter": state[1]})
    params = lambda module: [p.detach().clone() for p in module.parameters()]  # noqa: E731
    slow_before, critic_before = params(agent.behavior.slow_critic), params(agent.behavior.critic)
    moments_before = {i: {k: v.clone() for k, v in m.items()} for i, m in agent.optimizer.state_dict()["state"].items()}
    sample = replay.sample(cfg.batch_size, cfg.batch_length)
    bad = {**sample, "reward": torch.full_like(sample["reward"], float("nan"))}
    metrics = agent.update(bad).floats()
    assert metrics["opt/finite"] == 0.0 and int(agent.skipped) == 1 and int(agent.updates) == 0
    assert all(torch.equal(a, b) for a, b in zip(critic_before, params(agent.behavior.critic)))
    moments = agent.optimizer.state_dict()["state"]
    assert all(torch.equal(torch.as_tensor(v), torch.as_tensor(moments[i][k]))
               for i, m in moments_before.items() for k, v in m.items())
    fraction = agent.behavior.slow_fraction
    expected = [slow + fraction * (critic - slow) for slow, critic in zip(slow_before, critic_before)]
    for a, b in zip(expected, params(agent.behavior.slow_critic)):
        torch.testing.assert_close(b, a, rtol=0, atol=1e-6)
    assert not all(torch.equal(a, b) for a, b in zip(slow_before, params(agent.behavior.slow_critic)))
    metrics = agent.update(sample).floats()
    assert metrics["opt/finite"] == 1.0 and int(agent.updates) == 1
    assert not all(torch.equal(a, b) for a, b in zip(critic_before, params(agent.behavior.critic)))
