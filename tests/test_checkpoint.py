"""checkpoint.py and the replay's files: atomic writes, loading errors, generator states, signals,
the replay's chunk files and latents snapshot, and that a restored agent + replay continue
bit-exactly (the same next batch, the same next update)."""

import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

from infra import checkpoint, files, signals
import train
from infra.replay_files import PersistentReplay
from replay import replay_spec

ENVS = 2


# ------------------------------------------------------------------------------ files
def test_atomic_write_keeps_the_old_file_when_the_writer_fails(tmp_path):
    path = tmp_path / "file.bin"
    files.atomic_write(path, lambda handle: handle.write(b"old"))

    def broken(handle):
        handle.write(b"half of the new")
        raise OSError("disk full")

    with pytest.raises(OSError):
        files.atomic_write(path, broken)
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.bin"]  # no temporary file left


def test_truncate_and_fsync_file(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 0}\n{"step": 2}\n')
    assert files.fsync_file(path) == 24 and files.fsync_file(tmp_path / "absent") == 0
    files.truncate(path, 12)
    assert path.read_text() == '{"step": 0}\n'


@pytest.mark.parametrize("content", [np.random.default_rng(0).bytes(3000), b"", b"PK\x03\x04 not a zip"],
                         ids=["random", "empty", "zip-magic"])
def test_load_refuses_bytes_that_are_not_a_checkpoint(tmp_path, content):
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(content)
    with pytest.raises(checkpoint.CheckpointError) as info:
        checkpoint.load(path)
    message = str(info.value)
    assert "not a readable checkpoint" in message and "\n" not in message
    reason = "(empty)" if not content else "(truncated or not a torch file)"
    assert message == f"{path} is not a readable checkpoint {reason}: {checkpoint.ADVICE}"  # torch's advice never


def test_load_refuses_a_foreign_torch_file(tmp_path):
    path = tmp_path / "checkpoint.pt"
    torch.save({"weight": torch.randn(3, 3)}, path)
    with pytest.raises(checkpoint.CheckpointError, match="not written by this train.py"):
        checkpoint.load(path)
    torch.save([1, 2, 3], path)
    with pytest.raises(checkpoint.CheckpointError, match="not written by this train.py"):
        checkpoint.load(path)


def test_config_conflicts_lists_only_the_given_fields():
    saved = {"task": "walker_walk", "steps": 10, "deter": 64}
    current = {"task": "walker_run", "steps": 20, "deter": 64}
    assert checkpoint.config_conflicts(saved, current, ["task", "deter"]) == ["--task 'walker_walk' → 'walker_run'"]


# ------------------------------------------------------------------------------ generators
def test_rng_state_round_trip_restores_every_generator():
    state = checkpoint.rng_state()
    first = (np.random.rand(), torch.rand(3), __import__("random").random())
    checkpoint.set_rng_state(state)
    again = (np.random.rand(), torch.rand(3), __import__("random").random())
    assert first[0] == again[0] and torch.equal(first[1], again[1]) and first[2] == again[2]


# ------------------------------------------------------------------------------ signals
def test_stop_signals_set_a_flag_then_a_second_signal_interrupts():
    before = signal.getsignal(signal.SIGTERM)
    with signals.StopSignals() as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.signal == signal.SIGTERM  # the process is still here
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGTERM) is before  # handlers restored


def test_a_repeated_sigterm_changes_nothing_a_second_ctrl_c_interrupts():
    """A SIGTERM to the process group that a wrapper (timeout, a job scheduler) passes on again
    arrives twice: the stop must still save its checkpoint. Ctrl-C twice aborts."""
    with signals.StopSignals() as stop:
        try:
            for _ in range(3):
                os.kill(os.getpid(), signal.SIGTERM)
        except KeyboardInterrupt:
            pytest.fail("a repeated SIGTERM interrupted the stop")
        assert stop.signal == signal.SIGTERM
    with signals.StopSignals() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.signal == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)


# ------------------------------------------------------------------------------ replay files
def spec():
    return {"image": ((4, 4, 3), torch.uint8), "action": ((2,), torch.float32), "reward": ((), torch.float32),
            "is_first": ((), torch.bool), "is_last": ((), torch.bool), "is_terminal": ((), torch.bool),
            "stoch": ((3, 4), torch.float32), "deter": ((5,), torch.float32)}


def random_step(rng):
    return {"image": torch.as_tensor(rng.integers(0, 256, (ENVS, 4, 4, 3)), dtype=torch.uint8),
            "action": torch.as_tensor(rng.uniform(-1, 1, (ENVS, 2)), dtype=torch.float32),
            "reward": torch.as_tensor(rng.normal(size=ENVS), dtype=torch.float32),
            "is_first": torch.as_tensor(rng.random(ENVS) < 0.1), "is_last": torch.zeros(ENVS, dtype=torch.bool),
            "is_terminal": torch.zeros(ENVS, dtype=torch.bool),
            "stoch": torch.as_tensor(rng.normal(size=(ENVS, 3, 4)), dtype=torch.float32),
            "deter": torch.as_tensor(rng.normal(size=(ENVS, 5)), dtype=torch.float32)}


def filled_replay(directory, steps, length=20, chunk_steps=6, seed=0):
    """A replay on disk with ``steps`` random steps and a few latent write-backs, then saved."""
    rng = np.random.default_rng(seed)
    replay = PersistentReplay(length * ENVS, ENVS, spec(), seed=seed, directory=directory, chunk_steps=chunk_steps)
    for _ in range(steps):
        replay.add(random_step(rng))
    for _ in range(3):
        sample = replay.sample(3, 4)
        replay.write_latents(sample, torch.randn(3, 4, 3, 4), torch.randn(3, 4, 5))
    replay.flush()
    return replay, replay.save_latents()


def valid_rows(replay):
    """Every field over the filled part of the ring, oldest step first."""
    slots = (torch.arange(replay.added - replay.size, replay.added)) % replay.length
    return {name: store[slots] for name, store in replay.data.items()}


def assert_same_rows(a, b):
    rows_a, rows_b = valid_rows(a), valid_rows(b)
    for name in rows_a:
        assert torch.equal(rows_a[name], rows_b[name]), name


@pytest.mark.parametrize("steps", [7, 20, 33])  # part-filled, exactly full, wrapped around
def test_replay_reloads_exactly_with_latents_and_generator(tmp_path, steps):
    replay, latents = filled_replay(tmp_path, steps)
    state = replay.state_dict()
    fresh = PersistentReplay(20 * ENVS, ENVS, spec(), seed=99, directory=tmp_path, chunk_steps=6)
    assert fresh.load(state, latents) == []
    assert (fresh.pos, fresh.size, fresh.added) == (replay.pos, replay.size, replay.added)
    assert_same_rows(replay, fresh)
    a, b = replay.sample(5, 4), fresh.sample(5, 4)  # the sampling generator continues identically
    assert all(torch.equal(a[name], b[name]) for name in a)


def test_replay_keeps_the_newest_steps_before_an_unreadable_chunk(tmp_path):
    replay, latents = filled_replay(tmp_path, 18, chunk_steps=6)  # chunks 0-6, 6-12, 12-18
    (tmp_path / f"chunk-{6:012d}-{12:012d}.npz").write_bytes(b"torn")
    fresh = PersistentReplay(20 * ENVS, ENVS, spec(), directory=tmp_path, chunk_steps=6)
    warnings = fresh.load(replay.state_dict(), latents)
    assert len(warnings) == 1 and "unreadable" in warnings[0]
    assert fresh.size == 6 and fresh.added == 18  # only the newest chunk, contiguous with now
    assert_same_rows(replay_tail(replay, 6), fresh)


@pytest.mark.parametrize("damage", ["missing", "truncated", "garbage"])
def test_a_damaged_newest_chunk_keeps_the_older_steps_and_deletes_no_file(tmp_path, damage):
    replay, latents = filled_replay(tmp_path, 18, chunk_steps=6)  # chunks 0-6, 6-12, 12-18
    state, rows = replay.state_dict(), valid_rows(replay)
    newest = tmp_path / f"chunk-{12:012d}-{18:012d}.npz"
    content = newest.read_bytes()
    if damage == "missing":
        newest.unlink()
    else:
        newest.write_bytes(content[:len(content) // 2] if damage == "truncated" else os.urandom(len(content)))
    damaged = newest.read_bytes() if newest.exists() else None
    fresh = PersistentReplay(20 * ENVS, ENVS, spec(), directory=tmp_path, chunk_steps=6)
    warnings = fresh.load(state, latents)
    assert len(warnings) == 1 and "keeping steps 0–11 (12 of 18 per env), so the ring ends at step 12 instead of 18" \
        in warnings[0], warnings
    assert (fresh.size, fresh.added, fresh.pos) == (12, 12, 12)
    for name, values in valid_rows(fresh).items():  # the older steps, latents included, as saved
        assert torch.equal(values, rows[name][:12]), name
    fresh.prune([{**state, "latents": latents}])
    names = sorted(p.name for p in tmp_path.glob("chunk-*"))
    assert names == [f"chunk-{0:012d}-{6:012d}.npz", f"chunk-{6:012d}-{12:012d}.npz"]
    unused = tmp_path / "unused" / newest.name
    assert (unused.read_bytes() if unused.exists() else None) == damaged  # set aside, not deleted
    rng = np.random.default_rng(9)  # the ring goes on from step 12 and reloads exactly from its new files
    for _ in range(5):
        fresh.add(random_step(rng))
    fresh.flush()
    new_latents = fresh.save_latents()
    again = PersistentReplay(20 * ENVS, ENVS, spec(), directory=tmp_path, chunk_steps=6)
    assert again.load(fresh.state_dict(), new_latents) == []
    assert again.added == 17 and again.size == 17
    assert_same_rows(fresh, again)


def replay_tail(replay, size):
    """A view of ``replay`` as if only its newest ``size`` steps were filled."""
    replay.size = size
    return replay


def test_replay_ignores_temporary_files_and_steps_after_the_checkpoint(tmp_path):
    replay, latents = filled_replay(tmp_path, 12, chunk_steps=6)
    state = replay.state_dict()
    (tmp_path / f"chunk-{12:012d}-{18:012d}.npz.tmp").write_bytes(b"partial write of a crash")
    rng = np.random.default_rng(5)
    for _ in range(6):  # steps collected after the checkpoint by a run that then crashed
        replay.add(random_step(rng))
    assert (tmp_path / f"chunk-{12:012d}-{18:012d}.npz").exists()
    fresh = PersistentReplay(20 * ENVS, ENVS, spec(), directory=tmp_path, chunk_steps=6)
    assert fresh.load(state, latents) == [] and fresh.added == 12 and fresh.size == 12
    fresh.prune([{**state, "latents": latents}])
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == [f"chunk-{0:012d}-{6:012d}.npz", f"chunk-{6:012d}-{12:012d}.npz",
                     f"{latents}-deter.npy", f"{latents}-stoch.npy"]


def test_replay_loads_into_a_smaller_capacity_keeping_the_newest_steps(tmp_path):
    replay, latents = filled_replay(tmp_path, 20, chunk_steps=6)
    small = PersistentReplay(8 * ENVS, ENVS, spec(), directory=tmp_path, chunk_steps=6)
    assert small.load(replay.state_dict(), latents) == []
    assert small.size == 8 and small.pos == 20 % 8
    assert_same_rows(replay_tail(replay, 8), small)


def test_old_chunks_are_pruned_once_outside_the_ring(tmp_path):
    replay, latents = filled_replay(tmp_path, 45, length=20, chunk_steps=5)
    replay.prune([{**replay.state_dict(), "latents": latents}])
    ends = sorted(end for _, end, _ in replay._chunk_files())
    assert ends == [30, 35, 40, 45]  # the ring holds steps 25 … 44: the chunk 25-30 is still needed


# ------------------------------------------------------------------------------ agent + replay
def debug_config(tmp_path):
    return train.Config(task="synthetic_dot", size="debug", envs=1, batch_size=3, batch_length=6, image_size=16,
                        logdir=str(tmp_path), **train.SIZES["debug"])


def test_restored_agent_and_replay_continue_bit_exactly(tmp_path):
    """What a resume restores is identical to what was saved: weights, optimiser state, replay
    (with write-back latents) and generators; so the next batch and the next update are identical."""
    cfg = debug_config(tmp_path)
    obs_space = {"image": ((16, 16, 3), np.dtype(np.uint8))}
    device = torch.device("cpu")
    spec_ = replay_spec(obs_space, 2, cfg.stoch, cfg.classes, cfg.deter)
    torch.manual_seed(0)
    agent = train.build_agent(cfg, obs_space, 2, device)
    replay = PersistentReplay(40, 1, spec_, directory=tmp_path / "replay", chunk_steps=8)
    rng = np.random.default_rng(0)
    state = agent.initial_state(1, device)
    for t in range(30):
        obs = {"image": torch.as_tensor(rng.integers(0, 256, (1, 16, 16, 3)), dtype=torch.uint8),
               "reward": torch.tensor([float(t % 3)]), "is_first": torch.tensor([t == 0]),
               "is_last": torch.tensor([False]), "is_terminal": torch.tensor([False])}
        action, state = agent.act(obs, state)
        replay.add({**obs, "action": action, "stoch": state[0], "deter": state[1]})
    for _ in range(2):
        sample = replay.sample(cfg.batch_size, cfg.batch_length)
        result = agent.update(sample)
        metrics, stoch, deter = result.floats(), result.stoch, result.deter
        replay.write_latents(sample, stoch, deter)
    checkpoint.write(tmp_path, agent, replay, {"step": 60}, {"task": cfg.task}, tmp_path / "metrics.jsonl")

    saved = checkpoint.load(tmp_path / "checkpoint.pt")
    torch.manual_seed(1)  # a differently initialised agent, as in a new process
    other = train.build_agent(cfg, obs_space, 2, device)
    other_replay = PersistentReplay(40, 1, spec_, seed=7, directory=tmp_path / "replay", chunk_steps=8)
    assert checkpoint.restore(saved, other, other_replay, tmp_path / "checkpoint.pt") == []

    for name, value in agent.state_dict().items():
        assert torch.equal(value, other.state_dict()[name]), name
    assert other.updates == 2 and other.behavior.ret_norm.high == agent.behavior.ret_norm.high
    mine, theirs = agent.optimizer.state_dict(), other.optimizer.state_dict()
    for index, moments in mine["state"].items():
        for key, value in moments.items():
            assert torch.equal(torch.as_tensor(value), torch.as_tensor(theirs["state"][index][key])), (index, key)
    assert_same_rows(replay, other_replay)

    results = []
    for model, memory in ((agent, replay), (other, other_replay)):
        checkpoint.set_rng_state(saved["rng"])
        sample = memory.sample(cfg.batch_size, cfg.batch_length)
        metrics = model.update(sample).floats()
        results.append((sample, metrics, model.state_dict()))
    (sample_a, metrics_a, weights_a), (sample_b, metrics_b, weights_b) = results
    assert all(torch.equal(sample_a[name], sample_b[name]) for name in sample_a)
    assert metrics_a == metrics_b
    assert all(torch.equal(weights_a[name], weights_b[name]) for name in weights_a)


def test_restore_refuses_weights_of_another_shape(tmp_path):
    cfg = debug_config(tmp_path)
    obs_space = {"image": ((16, 16, 3), np.dtype(np.uint8))}
    agent = train.build_agent(cfg, obs_space, 2, torch.device("cpu"))
    replay = PersistentReplay(40, 1, replay_spec(obs_space, 2, cfg.stoch, cfg.classes, cfg.deter), directory=tmp_path / "replay")
    state = checkpoint.agent_state(agent)
    name = next(iter(state))
    saved = {"agent": {**state, name: torch.zeros(3)}, "optimizer": agent.optimizer.state_dict(),
             "replay": replay.state_dict()}
    with pytest.raises(checkpoint.CheckpointError, match="does not fit this model") as info:
        checkpoint.restore(saved, agent, replay, Path("checkpoint.pt"))
    assert "\n" not in str(info.value)
