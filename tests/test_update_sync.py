"""The update never waits on the host (agent.py, paper §3's update): the NaN/Inf skip is decided on
the device and the metrics stay there until asked for. Checked against a frozen copy of the
update as it was when the host decided (``frozen_update``, with LaProp's t and L_t as python
numbers): the same losses and metrics, weights, LaProp state, slow critic, return-scale EMAs,
DreamerPro's EMA, counters and skips, over updates with a NaN reward and an Inf gradient; a
checkpoint of the old form resumes identically; an unlogged update and the loop step around it
call none of the tensor methods that read a value on the host."""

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
from optim import clip_grad_agc_, warmup_lr
from test_agent import DEBUG, OBS, A, B, T, random_replay


# ------------------------------------------------------------------------ the update as it was
class FrozenLaProp(torch.optim.Optimizer):
    """``optim.LaProp`` as it was: t and L_t python numbers, the step always taken."""

    def __init__(self, params, lr, betas=(0.9, 0.999), eps=1e-20):
        super().__init__(params, dict(lr=lr, betas=tuple(betas), eps=eps))

    @torch.no_grad()
    def step(self):
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            lr, eps = group["lr"], group["eps"]
            for param in group["params"]:
                if param.grad is None:
                    continue
                grad, state = param.grad, self.state[param]
                if not state:
                    state.update(step=0, lr_sum=0.0, exp_avg=torch.zeros_like(param),
                                 exp_avg_sq=torch.zeros_like(param))
                state["step"] += 1
                step, exp_avg, exp_avg_sq = state["step"], state["exp_avg"], state["exp_avg_sq"]
                exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
                normed = grad / ((exp_avg_sq / (1 - beta2 ** step)).sqrt() + eps)
                exp_avg.mul_(beta1).add_(normed, alpha=(1 - beta1) * lr)
                state["lr_sum"] = beta1 * state["lr_sum"] + (1 - beta1) * lr
                param.add_(exp_avg, alpha=-lr / state["lr_sum"])


def frozen_update(self, optimizer, sample):
    """``Agent.update`` as it was, on agent ``self`` with a ``FrozenLaProp``: the host reads the
    flag (``bool(finite)``) and the metrics (``.tolist()``)."""
    batch, stoch0, deter0 = self.split_sample(sample)
    term = self.world_model.term
    slow_before = self.behavior.update_slow_critic(int(self.updates))
    norm_before = [stat.clone() for stat in self.behavior.ret_norm.buffers()]
    term_before = term.before_losses(self.world_model) if term is not None else None
    wm_losses, wm_metrics, post = self.world_model.loss(batch, stoch0, deter0)
    start_stoch = post["stoch"].detach().reshape(-1, *post["stoch"].shape[2:])
    start_deter = post["deter"].detach().reshape(-1, post["deter"].shape[-1])
    traj = self.behavior.imagine(self.world_model, start_stoch, start_deter)
    scale = self.behavior.ret_norm.update(traj["ret"])
    ac_losses, ac_metrics = self.behavior.loss(traj, scale, post["feat"], batch)
    losses = {**wm_losses, **ac_losses}
    total = sum(self.scales[name] * value.to(torch.promote_types(value.dtype, torch.float32))
                for name, value in losses.items())
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    if term is not None:
        term.after_backward()
    grad_norms = clip_grad_agc_(self.trained, self.agc, self.agc_pmin)
    finite = torch.isfinite(total) & torch.isfinite(grad_norms).all()
    if bool(finite):
        for group in optimizer.param_groups:
            group["lr"] = warmup_lr(int(self.updates), self.lr, self.warmup)
        optimizer.step()
        self.updates += 1
    else:
        self.behavior.restore_slow_critic(slow_before)
        for stat, old in zip(self.behavior.ret_norm.buffers(), norm_before):
            stat.copy_(old)
        if term is not None:
            term.undo(term_before)
        self.skipped += 1
    optimizer.zero_grad(set_to_none=True)
    metrics = {f"loss/{name}": value for name, value in losses.items()}
    metrics.update({f"wm/{k}": v for k, v in wm_metrics.items()})
    metrics.update({f"ac/{k}": v for k, v in ac_metrics.items()})
    metrics.update({"loss/total": total, "opt/grad_norm": grad_norms.square().sum().sqrt()})
    values = torch.stack([value.detach().float().reshape(()) for value in metrics.values()]).tolist()
    metrics = dict(zip(metrics, values))
    metrics["opt/lr"] = float(optimizer.param_groups[0]["lr"])
    metrics["opt/finite"] = float(bool(finite))
    return metrics, post["stoch"].detach(), post["deter"].detach()


# ------------------------------------------------------------------------ the runs compared
KINDS = ["ok", "ok", "nan_reward", "ok", "inf_grad", "inf_grad", "ok", "nan_reward", "ok", "ok"]
CASES = {"r2": ({}, {}, False), "r2-fast-slow-every-2": ({}, {"slow_every": 2}, True),
         "dreamerpro": ({"rep_loss": "dreamerpro", "pro_freeze": 2}, {}, True)}


def build(case):
    term, behavior, fast_forms = CASES[case]
    torch.manual_seed(0)
    model = {**DEBUG, **({"representation": representation_term(term)} if term else {})}
    agent = Agent(OBS, A, model=model, behavior=behavior, lr=1e-3, warmup=4)
    if fast_forms:
        fast.apply(agent)
    return agent


def updated(agent, sample, kind, optimizer=None):
    """One update of ``kind`` (a NaN reward in a data position, or an Inf gradient of one weight),
    with the new update (``optimizer`` None) or the frozen one; the same random draws for both."""
    sample = dict(sample)
    if kind == "nan_reward":
        sample["reward"] = sample["reward"].clone()
        sample["reward"][1, 3] = float("nan")
    hook = agent.behavior.actor.net[-1].weight.register_hook(lambda g: g * float("inf")) \
        if kind == "inf_grad" else None
    torch.manual_seed(7)
    try:
        if optimizer is None:
            result = agent.update(sample)
            return result.metrics(), result.stoch, result.deter
        return frozen_update(agent, optimizer, sample)
    finally:
        if hook is not None:
            hook.remove()


def assert_same_state(agent, reference, optimizer, reference_optimizer):
    ours, theirs = agent.state_dict(), reference.state_dict()
    assert ours.keys() == theirs.keys()
    for name in ours:  # weights, slow critic, return-scale EMAs, DreamerPro's EMA, the counters
        assert ours[name].dtype == theirs[name].dtype and torch.equal(ours[name], theirs[name]), name
    ours, theirs = optimizer.state_dict()["state"], reference_optimizer.state_dict()["state"]
    assert ours.keys() == theirs.keys()
    for index, state in theirs.items():
        assert type(ours[index]["step"]) is int and type(ours[index]["lr_sum"]) is float
        assert ours[index]["step"] == state["step"] and ours[index]["lr_sum"] == state["lr_sum"]
        assert torch.equal(ours[index]["exp_avg"], state["exp_avg"])
        assert torch.equal(ours[index]["exp_avg_sq"], state["exp_avg_sq"])


@pytest.mark.parametrize("case", list(CASES))
def test_the_update_equals_the_host_decided_one(case):
    agent, reference, resumed = build(case), build(case), None
    frozen = FrozenLaProp(reference.trained, lr=warmup_lr(0, reference.lr, reference.warmup))
    replay = random_replay(agent, steps=24)
    for index, kind in enumerate(KINDS):
        if index == 4:  # a checkpoint of the old form (t and L_t numbers) resumes identically
            resumed = build(case)
            saved = copy.deepcopy({"agent": reference.state_dict(), "optimizer": frozen.state_dict()})  # as read from a file
            resumed.load_state_dict(saved["agent"])
            resumed.optimizer.load_state_dict(saved["optimizer"])
        sample = replay.sample(B, T)
        expected, stoch, deter = updated(reference, sample, kind, frozen)
        for other in (agent, resumed) if resumed is not None else (agent,):
            have, have_stoch, have_deter = updated(other, sample, kind)
            assert have.keys() == expected.keys()  # every loss and metric, opt/lr and opt/finite, to the bit
            assert all(have[k] == expected[k] or math.isnan(have[k]) and math.isnan(expected[k]) for k in have), kind
            if expected["opt/finite"]:
                assert torch.equal(have_stoch, stoch) and torch.equal(have_deter, deter)
            else:  # the stored latents: writing them back leaves the replay as it was
                assert torch.equal(have_stoch, sample["stoch"][:, 1:]) and torch.equal(have_deter, sample["deter"][:, 1:])
            assert_same_state(other, reference, other.optimizer, frozen)
        assert expected["opt/finite"] == (kind == "ok"), (index, kind)
    assert int(agent.skipped) == KINDS.count("nan_reward") + KINDS.count("inf_grad")
    assert int(agent.updates) == KINDS.count("ok")
    if case == "dreamerpro":
        assert int(agent.world_model.dreamerpro.ema_updates) == KINDS.count("ok")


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
            assert run.updated(result, sample)
            replay.write_latents(sample, result.stoch, result.deter)
    assert int(agent.updates) == 2 and int(agent.skipped) == 1 and not run.logger.records


def test_the_check_fails_on_the_host_decided_update(no_host_reads):
    agent = build("r2")
    frozen = FrozenLaProp(agent.trained, lr=agent.lr)
    sample = random_replay(agent).sample(B, T)
    with no_host_reads(), pytest.raises(AssertionError, match="a host read"):
        frozen_update(agent, frozen, sample)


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
