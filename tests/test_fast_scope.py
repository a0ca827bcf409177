"""Where the fast forms act (fast/__init__.py): as attributes of the instances of the agent, module
or optimiser they are applied to, never on torch's or the project's classes, and nothing at import. (Each form's
values and gradients against its plain form: test_fast*.py.)"""

import copy
import functools
import io
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn as nn

import distributions
import fast
import optim
import rssm
import train
from agent import Agent
from baselines import representation_term
from test_agent import DEBUG, OBS, A, B, T, random_replay

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STATE = ["--size", "debug", "--obs", "state", "--task", "walker_walk"]
STATE_SPACE = {"state": ((24,), np.float32)}  # walker's state vector
_MISSING = object()


def table_classes() -> set:
    """Every class of ``fast.FORMS`` (owners and the modules that make an owner's instances), and
    nn.Module, nn.Linear and torch.optim.Optimizer."""
    classes = {nn.Module, nn.Linear, torch.optim.Optimizer}
    for form in fast.FORMS:
        classes |= {form.owner, *(maker for maker, _, _ in form.made_by)}
    return classes


def class_attributes() -> dict:
    """A copy of ``vars(cls)`` for each of ``table_classes()``. A throwaway LaProp is made first:
    torch.optim wraps a class's ``step`` in its hooks when the class's first instance is made."""
    optim.LaProp([nn.Parameter(torch.zeros(1))])
    return {cls: dict(vars(cls)) for cls in table_classes()}


def changed(before: dict, after: dict) -> list[str]:
    """"Class.attribute" for every class attribute added, removed or rebound between two snapshots."""
    return sorted(f"{cls.__name__}.{name}" for cls, attrs in before.items()
                  for name in attrs.keys() | after[cls].keys()
                  if attrs.get(name, _MISSING) is not after[cls].get(name, _MISSING))


def reached(rep_loss: str) -> list[str]:
    """The forms that reach an agent of ``rep_loss``: its decoder or DreamerPro head, if any."""
    absent = {"r2": ("ConvDecoder", "DreamerProHead"), "dreamer": ("DreamerProHead",),
              "dreamerpro": ("ConvDecoder",)}[rep_loss]
    return [name for name in fast.names() if not name.startswith(absent)]


def agent_of(rep_loss: str = "r2") -> Agent:
    """A debug-size agent of ``rep_loss`` on 64×64 images."""
    return Agent(OBS, A, model={**DEBUG, "representation": representation_term(rep_loss)})


def targets(agent) -> list:
    return [*agent.modules(), agent.optimizer]


def instance_forms(target) -> dict:
    """{attribute: function} of every fast form set on ``target`` itself (``functools.partial(function, target)``)."""
    return {name: value.func for name, value in vars(target).items()
            if isinstance(value, functools.partial) and value.args == (target,)}


def expected_forms(target, chosen) -> dict:
    """{attribute: function} that the forms named in ``chosen`` set on ``target``: those whose class,
    with its own deciding method, ``target`` is an instance of."""
    return {attribute: function for form in fast.FORMS if form.name in chosen
            for cls, method, attribute, function in form.methods()
            if isinstance(target, cls) and getattr(type(target), method) is getattr(cls, method)}


def test_speeding_up_one_agent_leaves_the_other_agent_a_foreign_layer_and_every_class_alone():
    other = train.build_agent(train.parse_args([*STATE, "--no-fast"]), STATE_SPACE, 6, torch.device("cpu"))
    foreign = nn.Linear(4, 3)
    before = class_attributes()
    sped = train.build_agent(train.parse_args(STATE), STATE_SPACE, 6, torch.device("cpu"))  # --fast, the default
    assert fast.applied(sped) == reached("r2") and fast.applied(other) == []
    assert type(sped.optimizer) is optim.LaProp and instance_forms(sped.optimizer) == {
        "step": fast.laprop.step, "state_dict": fast.laprop.state_dict, "load_state_dict": fast.laprop.load_state_dict}
    feat = torch.randn(2, sped.world_model.rssm.feat_size)
    assert type(sped.world_model.reward_dist(feat)) is fast.twohot.SymmetricTwoHot
    sped.act({"state": torch.randn(1, 24), "is_first": torch.ones(1, dtype=torch.bool)}, sped.initial_state(1))
    assert changed(before, class_attributes()) == []
    assert nn.Linear.forward is fast.linear._plain and vars(optim.LaProp)["step"] is before[optim.LaProp]["step"]
    assert all(instance_forms(target) == {} for target in [*targets(other), foreign])
    assert type(other.world_model.reward_dist(feat)) is distributions.TwoHot


@pytest.mark.parametrize("rep_loss", ["r2", "dreamer", "dreamerpro"])
def test_apply_sets_each_form_on_its_instances_and_enabled_false_takes_it_off(rep_loss):
    agent = agent_of(rep_loss)
    plain = [type(target) for target in targets(agent)]
    state = agent.state_dict()
    assert fast.apply(agent) is agent and fast.applied(agent) == reached(rep_loss)
    for target in targets(agent):
        assert instance_forms(target) == expected_forms(target, fast.names()), type(target).__name__
    assert [type(target) for target in targets(agent)] == plain  # no class made or swapped in
    assert instance_forms(agent)["update"] is fast.update.update
    assert agent.state_dict().keys() == state.keys()  # no parameter or buffer added: checkpoints are alike
    assert all(torch.equal(value, state[name]) for name, value in agent.state_dict().items())
    fast.apply(agent, enabled=False)
    assert all(instance_forms(target) == {} for target in targets(agent)) and fast.applied(agent) == []


def test_a_subclass_that_overrides_the_method_keeps_its_own():
    class Doubled(nn.Linear):
        def forward(self, x):
            return 2 * super().forward(x)

    model = nn.Sequential(nn.Linear(3, 3), Doubled(3, 3))
    fast.apply(model)
    assert instance_forms(model[0]) == {"forward": fast.linear.forward} and instance_forms(model[1]) == {}


def test_skip_leaves_the_named_forms_plain_and_bad_input_is_one_error():
    agent = agent_of()
    fast.apply(agent, skip=("Linear.forward", "RSSM.core"))
    model = agent.world_model.rssm
    assert instance_forms(model) == {"observe": fast.weight_tape.observe}
    assert all(instance_forms(m) == {} for m in agent.modules() if isinstance(m, nn.Linear))
    assert fast.applied(agent) == [name for name in reached("r2") if name not in ("Linear.forward", "RSSM.core")]
    fast.apply(agent)  # again, without the skips
    assert instance_forms(model) == {"observe": fast.weight_tape.observe, "core": fast.gru.core}
    assert fast.applied(agent) == reached("r2")
    with pytest.raises(ValueError, match="Linear.forwrd"):
        fast.apply(agent, skip=("Linear.forwrd",))
    with pytest.raises(ValueError, match="Agent.update needs LaProp.step"):
        fast.apply(agent, skip=("LaProp.step",))  # the device-side update steps LaProp's fast form
    assert fast.applied(agent) == reached("r2")  # a refused call changes nothing
    with pytest.raises(TypeError, match="not int"):
        fast.apply(3)


def test_applied_to_puts_every_instance_back_as_it_was_even_on_error():
    agent = fast.apply(agent_of(), skip=("RSSM.core",))
    before = [instance_forms(target) for target in targets(agent)]
    with pytest.raises(RuntimeError, match="boom"):
        with fast.applied_to(agent, False) as same:
            assert same is agent and fast.applied(agent) == []
            raise RuntimeError("boom")
    assert [instance_forms(target) for target in targets(agent)] == before


def test_checkpoints_move_between_the_forms_and_a_copy_takes_them_back_from_apply():
    """State dicts are the same in both forms (loaded either way, weights only). A deep copy or a
    pickle of a sped-up agent keeps its modules' forms, bound to the copy; torch pickles an
    optimiser as its state and groups alone, so the copy's LaProp is plain (and steps its device
    counters right), its fast update says what to do, and ``fast.apply`` puts every form back."""
    torch.manual_seed(0)
    plain = agent_of()
    sped = fast.apply(copy.deepcopy(plain))
    sample = random_replay(plain).sample(B, T)
    for agent in (plain, sped):
        agent.update(sample)
    assert plain.optimizer.state_dict()["state"].keys() == sped.optimizer.state_dict()["state"].keys()
    for source, target in ((sped, plain), (plain, sped)):
        buffer = io.BytesIO()
        torch.save({"agent": source.state_dict(), "optimizer": source.optimizer.state_dict()}, buffer)
        buffer.seek(0)
        saved = torch.load(buffer, weights_only=True)
        target.load_state_dict(saved["agent"])
        target.optimizer.load_state_dict(saved["optimizer"])
    buffer = io.BytesIO()
    torch.save(sped, buffer)
    buffer.seek(0)
    for copied in (copy.deepcopy(sped), torch.load(buffer, weights_only=False)):
        assert fast.applied(copied) == [name for name in reached("r2") if name != "LaProp.step"]
        assert copied.update.args == (copied,) and instance_forms(copied.optimizer) == {}
        with pytest.raises(RuntimeError, match=r"call fast.apply\(agent\) on it"):
            copied.update(sample)
        assert fast.applied(fast.apply(copied)) == reached("r2")
    # The plain step on the fast form's shared device counters: each tensor's own t and L_t.
    copied = copy.deepcopy(sped)
    counters = {id(state["step"]) for state in copied.optimizer.state.values()}
    assert len(counters) == 1 and torch.is_tensor(next(iter(copied.optimizer.state.values()))["step"])
    for p in copied.trained:
        p.grad = torch.ones_like(p)
    copied.optimizer.step()
    assert {float(state["step"]) for state in copied.optimizer.state.values()} == {2.0}


def test_a_dry_run_gets_the_forms_of_its_config_and_the_process_keeps_its_classes(monkeypatch):
    built, real = [], train.build_agent
    monkeypatch.setattr(train, "build_agent", lambda *args, **kwargs: built.append(real(*args, **kwargs)) or built[-1])
    before = class_attributes()
    for flag in ("--fast", "--no-fast"):
        train.main(train.parse_args(["--task", "synthetic_dot", "--size", "debug", "--image-size", "16",
                                     "--batch-size", "2", "--batch-length", "4", "--dry-run", flag]))
    assert [fast.applied(agent) for agent in built] == [reached("r2"), []]
    assert changed(before, class_attributes()) == []


IMPORTS = r"""
import json, sys, types
sys.path.insert(0, sys.argv[1])
import torch, torch.nn, torch.optim
import agent, config, infra.checkpoint, infra.cli, infra.memory, infra.run, replay  # what train imports, but fast
modules = [m for name, m in list(sys.modules.items()) if isinstance(m, types.ModuleType) and (
    name.startswith(("torch.nn", "torch.optim")) or (getattr(m, "__file__", None) or "").startswith(sys.argv[1]))]
classes = {v for m in modules for v in vars(m).values() if isinstance(v, type) and v.__module__ == m.__name__}
before = {cls: dict(vars(cls)) for cls in classes}
import fast, train
from tools import bench
missing = object()
print(json.dumps({"classes": len(classes), "changed": sorted(
    f"{cls.__module__}.{cls.__qualname__}.{name}" for cls, attrs in before.items()
    for name in attrs.keys() | vars(cls).keys() if attrs.get(name, missing) is not vars(cls).get(name, missing))}))
"""


def test_importing_fast_train_and_the_bench_changes_no_class_attribute():
    """In a fresh process: ``vars()`` of every class of torch.nn, torch.optim and the project's
    modules, before and after ``import fast, train`` and ``from tools import bench``."""
    out = subprocess.run([sys.executable, "-c", IMPORTS, ROOT], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.splitlines()[-1])
    assert result["classes"] > 100 and result["changed"] == []
