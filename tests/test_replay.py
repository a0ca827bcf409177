"""Tests of replay.py: slice alignment, the ring's wrap-around, latent write-back (paper §3)."""

import numpy as np
import pytest
import torch

from replay import Replay

ENVS = 3


def spec(stoch=(3, 4), deter=5, action=2, image=(4, 4, 3)):
    return {"image": (image, torch.uint8), "action": ((action,), torch.float32), "reward": ((), torch.float32),
            "is_first": ((), torch.bool), "is_last": ((), torch.bool), "is_terminal": ((), torch.bool),
            "stoch": (stoch, torch.float32), "deter": ((deter,), torch.float32)}


def step_encoding(t):
    """Step t of every env, each field encoding (t, env): reward = t + 1000·env, action = (t, env)."""
    env = torch.arange(ENVS, dtype=torch.float32)
    return {"image": torch.full((ENVS, 4, 4, 3), t % 256, dtype=torch.uint8),
            "action": torch.stack([torch.full((ENVS,), float(t)), env], -1),
            "reward": t + 1000 * env,
            "is_first": torch.full((ENVS,), t % 7 == 0), "is_last": torch.zeros(ENVS, dtype=torch.bool),
            "is_terminal": torch.zeros(ENVS, dtype=torch.bool),
            "stoch": torch.full((ENVS, 3, 4), float(t)), "deter": torch.full((ENVS, 5), float(t))}


def filled(steps, length=20, seed=0):
    replay = Replay(length * ENVS, ENVS, spec(), seed=seed)
    for t in range(steps):
        replay.add(step_encoding(t))
    return replay


def test_sample_positions_are_consecutive_per_env():
    replay = filled(15)
    assert len(replay) == 15 * ENVS and replay.can_sample(14) and not replay.can_sample(15)
    sample = replay.sample(64, 5)
    assert sample["reward"].shape == (64, 6) and sample["action"].shape == (64, 6, 2)
    assert sample["image"].shape == (64, 6, 4, 4, 3) and sample["stoch"].shape == (64, 6, 3, 4)
    assert sample["time_index"].shape == (64, 6) and sample["env_index"].shape == (64,)
    step = sample["action"][..., 0]  # stored step index t
    env = sample["action"][..., 1]
    for b in range(64):
        assert torch.equal(step[b], step[b, 0] + torch.arange(6, dtype=torch.float32)), "consecutive steps"
        assert (env[b] == sample["env_index"][b]).all(), "one env per slice"
        assert torch.equal(sample["reward"][b], step[b] + 1000 * env[b])
        assert torch.equal(sample["time_index"][b].float(), step[b])  # no wrap yet: index = step
        assert (sample["is_first"][b] == (step[b] % 7 == 0)).all()
        assert (sample["image"][b, :, 0, 0, 0].float() == step[b]).all()


def test_update_convention_prev_action_is_stored_action_one_step_earlier():
    """Agent.update feeds o_t with a_{t−1}: batch = positions 1..T, prev_action = action[:, :-1]."""
    replay = filled(15)
    sample = replay.sample(32, 6)
    batch = {name: value[:, 1:] for name, value in sample.items() if name not in ("time_index", "env_index")}
    prev_action = sample["action"][:, :-1]  # as in Agent.update
    data_step = batch["reward"] - 1000 * sample["env_index"][:, None].float()  # step t of data position j
    assert torch.equal(prev_action[..., 0], data_step - 1), "prev_action at data j = stored action of step t−1"
    assert torch.equal(batch["action"][..., 0], data_step)
    context_step = sample["stoch"][:, 0, 0, 0]
    assert torch.equal(context_step, data_step[:, 0] - 1), "position 0 is the context latent"


def test_uniform_sampling_reaches_every_valid_start_and_the_newest_step():
    replay = filled(15)
    sample = replay.sample(4000, 5)
    starts = sample["action"][:, 0, 0]
    assert set(starts.long().tolist()) == set(range(0, 15 - 5))
    counts = np.bincount(starts.long().numpy(), minlength=10)
    assert counts.min() > 300 and counts.max() < 500  # ≈ 400 each
    assert set(sample["env_index"].tolist()) == set(range(ENVS))
    assert sample["action"][:, -1, 0].max() == 14  # the newest step can be drawn


def test_ring_wraparound_keeps_newest_steps_and_never_crosses_the_write_head():
    length = 10
    replay = filled(27, length=length)
    assert len(replay) == length * ENVS and replay.pos == 27 % length
    for e in range(ENVS):
        kept = sorted((replay.data["reward"][:, e] - 1000 * e).long().tolist())
        assert kept == list(range(17, 27)), "only the newest L steps are kept"
    sample = replay.sample(3000, 4)
    step = sample["action"][..., 0]
    assert (torch.diff(step, dim=1) == 1).all(), "a slice never jumps from the newest to the oldest step"
    assert step.min() == 17 and step.max() == 26
    assert set(step[:, 0].long().tolist()) == set(range(17, 27 - 4))


def same(a, b) -> bool:
    """Equality that holds for unfilled slots too: they hold whatever the memory held, and a NaN
    there is not torch.equal to itself."""
    return torch.equal(a, b) if not a.is_floating_point() else torch.equal(a.nan_to_num(7.0), b.nan_to_num(7.0))


def test_write_latents_writes_exactly_positions_1_to_T():
    replay = filled(15)
    before = {name: store.clone() for name, store in replay.data.items()}
    sample = replay.sample(5, 4)
    stoch = torch.arange(5 * 4 * 12, dtype=torch.float32).reshape(5, 4, 3, 4) + 1000
    deter = torch.arange(5 * 4 * 5, dtype=torch.float32).reshape(5, 4, 5) + 5000
    replay.write_latents(sample, stoch, deter)
    # Expected contents cell by cell: the writers of each (time, env) cell among positions 1..T.
    writers = {}
    for b in range(5):
        env = int(sample["env_index"][b])
        for k in range(1, 5):
            writers.setdefault((int(sample["time_index"][b, k]), env), []).append((b, k - 1))
    for t in range(replay.length):
        for e in range(ENVS):
            if (t, e) in writers:
                options = writers[(t, e)]
                assert any(torch.equal(replay.data["stoch"][t, e], stoch[b, k]) and
                           torch.equal(replay.data["deter"][t, e], deter[b, k]) for b, k in options)
            else:
                assert same(replay.data["stoch"][t, e], before["stoch"][t, e])
                assert same(replay.data["deter"][t, e], before["deter"][t, e])
    for name in before:
        if name not in ("stoch", "deter"):
            assert same(replay.data[name], before[name]), name
    # position 0 of each slice is the context and is not written (unless another slice covers it)
    b = 0
    t0, e0 = int(sample["time_index"][b, 0]), int(sample["env_index"][b])
    if (t0, e0) not in writers:
        assert same(replay.data["deter"][t0, e0], before["deter"][t0, e0])


def test_bytes_per_step():
    full = spec(stoch=(32, 16), deter=2048, action=6, image=(64, 64, 3))
    expected = 64 * 64 * 3 * 1 + 6 * 4 + 4 + 3 * 1 + 32 * 16 * 4 + 2048 * 4
    assert Replay.bytes_per_step(full) == expected
    assert 64 * 64 * 3 + 2048 * 4 + 32 * 16 * 4 == 22528  # ≈ 22 KB: image, h, z (paper §3)


def test_capacity_checks():
    with pytest.raises(ValueError):
        Replay(3, ENVS, spec())
    replay = filled(3)
    with pytest.raises(AssertionError):
        replay.sample(2, 3)


LAZY_CHECK = r"""
import sys, torch
sys.path.insert(0, {root!r})
from replay import Replay
def resident():
    with open("/proc/self/statm") as handle:
        return int(handle.read().split()[1]) * 4096
debug = {spec!r}
debug = {{name: (shape, getattr(torch, dtype)) for name, (shape, dtype) in debug.items()}}
before = resident()
replay = Replay(500_000, 16, debug)
built = resident() - before
step = {{name: torch.ones((16, *shape), dtype=dtype) for name, (shape, dtype) in debug.items()}}
for _ in range(2000):
    replay.add(step)
print(built, resident() - before, Replay.bytes_per_step(debug))
"""


@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/statm"), reason="needs Linux /proc")
def test_storage_fills_lazily_resident_memory_grows_as_the_ring_fills():
    """A debug-size replay of the default 500k capacity (~6.3 GB when full) takes almost no
    resident memory when built: no page is touched before a step is stored in it (in a fresh
    process, whose allocator has no freed pages to hand out)."""
    import subprocess
    import sys
    from pathlib import Path
    debug = {name: (shape, str(dtype).replace("torch.", ""))
             for name, (shape, dtype) in spec(stoch=(8, 4), deter=64, action=6, image=(64, 64, 3)).items()}
    script = LAZY_CHECK.format(root=str(Path(__file__).resolve().parents[1]), spec=debug)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    built, filled_2000, per_step = (int(x) for x in done.stdout.split())
    assert per_step * 500_000 > 6e9
    assert built < 0.5 * 2**30, f"building the replay took {built / 2**30:.2f} GiB resident"
    assert filled_2000 > 2000 * 16 * 12288 * 0.9  # stored steps do take memory


# ------------------------------------------------------------------ replay on the device or in host memory
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(),
                                                                 reason="the CUDA case needs a GPU (tools/gpu_check.sh runs it)"))]


@pytest.mark.parametrize("device", DEVICES)
def test_replay_on_device_and_in_host_memory_give_the_same_batches(tmp_path, device):
    """``--replay-on-device`` samples on the training device; ``--no-replay-on-device`` samples in host
    memory and copies the batch over (``infra.device.to_device``), and the update's posteriors are written
    back across devices. Both must give the same batches, bit for bit, through wrap-around and write-back."""
    from infra.replay_files import PersistentReplay
    from infra.device import to_device

    device = torch.device(device)
    length, batch, steps = 30, 5, 8
    on_device = PersistentReplay(length * ENVS, ENVS, spec(), device=device, seed=3, directory=tmp_path / "a")
    in_host = PersistentReplay(length * ENVS, ENVS, spec(), device="cpu", seed=3, directory=tmp_path / "b")
    rng = torch.Generator().manual_seed(0)
    for t in range(70):  # more than the ring holds: the oldest steps are overwritten
        step = {name: (torch.randint(0, 256, (ENVS, *shape), generator=rng, dtype=torch.uint8) if dtype == torch.uint8
                       else torch.rand((ENVS, *shape), generator=rng) < 0.1 if dtype == torch.bool
                       else torch.randn((ENVS, *shape), generator=rng))
                for name, (shape, dtype) in spec().items()}
        on_device.add(step)
        in_host.add({name: value.numpy() for name, value in step.items()})  # the envs hand over numpy arrays
        if t < steps + 1 or t % 4:
            continue
        a = on_device.sample(batch, steps)
        b = to_device(in_host.sample(batch, steps), device)
        assert a.keys() == b.keys()
        for name in a:
            assert a[name].device == b[name].device and a[name].dtype == b[name].dtype, name
            assert torch.equal(a[name], b[name]), name
        # The update's detached posteriors (on the training device) go back into both stores.
        stoch = torch.randn((batch, steps, 3, 4), generator=rng).to(device)
        deter = torch.randn((batch, steps, 5), generator=rng).to(device)
        on_device.write_latents(a, stoch, deter)
        in_host.write_latents(b, stoch, deter)
        filled = on_device.size  # the slots written so far (the rest is uninitialised storage)
        for name in ("stoch", "deter"):
            assert torch.equal(on_device.data[name][:filled].cpu(), in_host.data[name][:filled]), name
