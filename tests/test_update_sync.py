"""The update that never waits on the host (fast/update.py, the fast form of ``Agent.update``,
paper §3's update) against the plain update, the definition (agent.py), where the host reads the
update count and the skip flag: the same losses and metrics, weights, LaProp state, slow critic,
return-scale EMAs, DreamerPro's EMA, counters, skips and latents, bit for bit, over updates with
a NaN reward and an Inf gradient; a checkpoint of the plain form resumes identically in the fast
one; an unlogged update and the loop step around it call none of the tensor methods that read a
value on the host, where the plain update does."""

import copy
import math
import types

import pytest
import torch

import fast
from agent import Agent
from baselines import representation_term
from infra.run import NonFiniteUpdates, Progress, Run
from infra.skips import SkipGuard
from test_agent import DEBUG, OBS, A, B, T, random_replay

DEVICE_SIDE = ("Agent.update", "LaProp.step")  # the update's fast form and the LaProp step it needs


# ------------------------------------------------------------------------ the runs compared
KINDS = ["ok", "ok", "nan_reward", "ok", "inf_grad", "inf_grad", "ok", "nan_reward", "ok", "ok"]
# case: (term, behavior options, whether the other fast forms are in place in both agents)
CASES = {"r2": ({}, {}, False), "r2-fast-slow-every-2": ({}, {"slow_every": 2}, True),
         "dreamerpro": ({"rep_loss": "dreamerpro", "pro_freeze": 2}, {}, True)}


def build(case, device_side=True):
    """An agent of ``case`` with the update that never waits (``device_side``) or the plain update;
    the modules' other fast forms in both or neither, as the case says; the same initial weights."""
    term, behavior, others = CASES[case]
    torch.manual_seed(0)
    model = {**DEBUG, **({"representation": representation_term(term)} if term else {})}
    agent = Agent(OBS, A, model=model, behavior=behavior, lr=1e-3, warmup=4)
    chosen = {name for name in fast.names() if name in DEVICE_SIDE and device_side or name not in DEVICE_SIDE and others}
    return fast.apply(agent, skip=[name for name in fast.names() if name not in chosen])


def updated(agent, sample, kind):
    """One update of ``kind`` (a NaN reward in a data position, or an Inf gradient of one weight);
    the same random draws for every agent."""
    sample = dict(sample)
    if kind == "nan_reward":
        sample["reward"] = sample["reward"].clone()
        sample["reward"][1, 3] = float("nan")
    hook = agent.behavior.actor.net[-1].weight.register_hook(lambda g: g * float("inf")) \
        if kind == "inf_grad" else None
    torch.manual_seed(7)
    try:
        return agent.update(sample)
    finally:
        if hook is not None:
            hook.remove()


def assert_same_state(agent, reference):
    ours, theirs = agent.state_dict(), reference.state_dict()
    assert ours.keys() == theirs.keys()
    for name in ours:  # weights, slow critic, return-scale EMAs, DreamerPro's EMA, the counters
        assert ours[name].dtype == theirs[name].dtype and torch.equal(ours[name], theirs[name]), name
    ours, theirs = agent.optimizer.state_dict()["state"], reference.optimizer.state_dict()["state"]
    assert ours.keys() == theirs.keys()
    for index, state in theirs.items():
        assert type(ours[index]["step"]) is type(state["step"]) is int and type(ours[index]["lr_sum"]) is float
        assert ours[index]["step"] == state["step"] and ours[index]["lr_sum"] == state["lr_sum"]
        assert torch.equal(ours[index]["exp_avg"], state["exp_avg"])
        assert torch.equal(ours[index]["exp_avg_sq"], state["exp_avg_sq"])


@pytest.mark.parametrize("case", list(CASES))
def test_the_device_side_update_equals_the_plain_update(case):
    agent, reference, resumed = build(case), build(case, device_side=False), None
    assert "Agent.update" in fast.applied(agent) and "Agent.update" not in fast.applied(reference)
    replay = random_replay(agent, steps=24)
    for index, kind in enumerate(KINDS):
        if index == 4:  # a checkpoint of the plain form (t and L_t numbers) resumes identically
            resumed = build(case)
            saved = copy.deepcopy({"agent": reference.state_dict(), "optimizer": reference.optimizer.state_dict()})
            resumed.load_state_dict(saved["agent"])
            resumed.optimizer.load_state_dict(saved["optimizer"])
        sample = replay.sample(B, T)
        expected_result = updated(reference, sample, kind)
        expected = expected_result.floats()
        for other in (agent, resumed) if resumed is not None else (agent,):
            result = updated(other, sample, kind)
            have = result.floats()
            assert have.keys() == expected.keys()  # every loss and metric, opt/lr and opt/finite, to the bit
            assert all(have[k] == expected[k] or math.isnan(have[k]) and math.isnan(expected[k]) for k in have), kind
            assert result.finite.dtype == torch.bool and bool(result.finite) == bool(expected_result.finite)
            assert torch.equal(result.stoch, expected_result.stoch) and torch.equal(result.deter, expected_result.deter)
            assert_same_state(other, reference)
        assert expected["opt/finite"] == (kind == "ok"), (index, kind)
        if kind != "ok":  # the stored latents: writing them back leaves the replay as it was
            assert torch.equal(expected_result.stoch, sample["stoch"][:, 1:])
    assert int(agent.skipped) == KINDS.count("nan_reward") + KINDS.count("inf_grad")
    assert int(agent.updates) == KINDS.count("ok")
    if case == "dreamerpro":  # the EMA steps at every update, skipped or not (the official order)
        assert int(agent.world_model.dreamerpro.ema_updates) == len(KINDS)


# ------------------------------------------------------------------------ no host read
READS = ("item", "tolist", "numpy", "__bool__", "__float__", "__int__", "__index__")


@pytest.fixture
def no_host_reads(monkeypatch):
    """Within ``with no_host_reads():`` every tensor method that reads a value on the host raises."""
    import contextlib

    @contextlib.contextmanager
    def forbidden():
        with monkeypatch.context() as patch:
            for name in READS:
                def read(self, *args, _name=name, **kwargs):
                    raise AssertionError(f"Tensor.{_name}: a host read")
                patch.setattr(torch.Tensor, name, read)
            yield
    return forbidden


def device_run(agent, tmp_path, max_skips=3):
    """A ``Run`` around ``agent`` as on a GPU with the replay there (no host read of the flag)."""
    run = Run.__new__(Run)
    run.cfg = types.SimpleNamespace(max_skips=max_skips, log_every=10**9, rep_loss="r2")
    run.progress, run.agent, run.device, run.logdir = Progress(next_log=10**9), agent, torch.device("cpu"), tmp_path
    run.replay = types.SimpleNamespace(device=torch.device("cuda"))
    run.current = run.previous = run._clock = None
    run.skips = SkipGuard(run)
    run.logger = types.SimpleNamespace(records=[], write=lambda step, record: run.logger.records.append(record),
                                       progress=lambda step, updates: None)
    return run


@pytest.mark.parametrize("case", ["r2", "dreamerpro"])
def test_an_unlogged_update_reads_nothing_on_the_host(case, no_host_reads, tmp_path):
    agent = build(case)
    replay = random_replay(agent, steps=24)
    run = device_run(agent, tmp_path)
    agent.update(replay.sample(B, T))  # the first one makes the optimiser state
    for kind in ("ok", "nan_reward"):
        sample = replay.sample(B, T)
        if kind == "nan_reward":
            sample["reward"][1, 3] = float("nan")
        with no_host_reads():  # the loop's update lines, as train.train runs them
            result = agent.update(run.to_device(sample))
            run.updated(result, sample)
            replay.write_latents(sample, result.stoch, result.deter)
    assert int(agent.updates) == 2 and int(agent.skipped) == 1 and not run.logger.records


def test_the_check_fails_on_the_plain_update(no_host_reads):
    agent = build("r2", device_side=False)
    sample = random_replay(agent).sample(B, T)
    with no_host_reads(), pytest.raises(AssertionError, match="a host read"):
        agent.update(sample)


def test_skips_counted_on_the_device_stop_the_run_when_read(tmp_path):
    agent = build("r2")
    replay = random_replay(agent, steps=24)
    run = device_run(agent, tmp_path)

    def book(kind, logged=False):
        sample = replay.sample(B, T)
        if kind == "nan_reward":
            sample["reward"][1, 3] = float("nan")
        run.progress.next_log = 0 if logged else 10**9
        return run.updated(agent.update(sample), sample)

    for kind in ("ok", "nan_reward", "nan_reward", "ok"):
        book(kind)
    book("ok", logged=True)  # two in a row at most: no stop; the count is read
    assert run.progress.skips_in_a_row == 0 and run.logger.records[-1]["opt/skipped"] == 2
    for kind in ("nan_reward", "nan_reward", "nan_reward", "ok"):  # three in a row, then a good one
        book(kind)
    assert not (tmp_path / "nonfinite_batch.pt").exists()  # nothing read yet
    with pytest.raises(NonFiniteUpdates, match="3 consecutive updates"):
        book("ok", logged=True)  # the run of three stops the run where it is read
    assert (tmp_path / "nonfinite_batch.pt").exists()
