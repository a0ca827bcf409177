"""Where the fast forms act (fast/__init__.py): on the agent, module, optimiser or distribution they
are applied to, never on torch's or the project's classes, and nothing at import. (Each form's
values and gradients against its plain form: test_fast*.py.)"""

import copy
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
        classes |= {form.owner, *(maker for maker, _ in form.made_by)}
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


def test_speeding_up_one_agent_leaves_the_other_agent_a_foreign_layer_and_every_class_alone():
    other = train.build_agent(train.parse_args([*STATE, "--no-fast"]), STATE_SPACE, 6, torch.device("cpu"))
    foreign = nn.Linear(4, 3)
    other_types = [type(target) for target in targets(other)]
    before = class_attributes()
    sped = train.build_agent(train.parse_args(STATE), STATE_SPACE, 6, torch.device("cpu"))  # --fast, the default
    assert fast.applied(sped) == reached("r2") and fast.applied(other) == []
    assert type(sped.optimizer) is not optim.LaProp and isinstance(sped.optimizer, optim.LaProp)
    feat = torch.randn(2, sped.world_model.rssm.feat_size)
    assert type(sped.world_model.reward_dist(feat)).mean is fast.twohot.mean
    sped.act({"state": torch.randn(1, 24), "is_first": torch.ones(1, dtype=torch.bool)}, sped.initial_state(1))
    assert changed(before, class_attributes()) == []
    assert nn.Linear.forward is fast.linear._plain and vars(optim.LaProp)["step"] is before[optim.LaProp]["step"]
    assert [type(target) for target in targets(other)] == other_types and type(other.optimizer) is optim.LaProp
    assert type(foreign) is nn.Linear and type(other.world_model.reward_dist(feat)) is distributions.TwoHot


@pytest.mark.parametrize("rep_loss", ["r2", "dreamer", "dreamerpro"])
def test_apply_gives_each_instance_a_fast_subclass_and_enabled_false_the_plain_class_back(rep_loss):
    agent = agent_of(rep_loss)
    plain = {id(target): type(target) for target in targets(agent)}
    state = agent.state_dict()
    assert fast.apply(agent) is agent and fast.applied(agent) == reached(rep_loss)
    for target in targets(agent):
        for form in fast.FORMS:
            if isinstance(target, form.owner):  # the subclass overrides the method with the fast form
                assert vars(type(target))[form.attribute] is form.fast, form.name
                assert type(target).__bases__ == (plain[id(target)],)
    assert agent.state_dict().keys() == state.keys()  # no parameter or buffer added: checkpoints are alike
    assert all(torch.equal(value, state[name]) for name, value in agent.state_dict().items())
    fast.apply(agent, enabled=False)
    assert all(type(target) is plain[id(target)] for target in targets(agent)) and fast.applied(agent) == []


def test_skip_leaves_the_named_forms_plain_and_bad_input_is_one_error():
    agent = agent_of()
    fast.apply(agent, skip=("Linear.forward", "RSSM.core"))
    model = agent.world_model.rssm
    assert type(model).core is vars(rssm.RSSM)["core"] and type(model).observe is fast.weight_tape.observe
    assert all(type(m) is nn.Linear for m in agent.modules() if isinstance(m, nn.Linear))
    assert fast.applied(agent) == [name for name in reached("r2") if name not in ("Linear.forward", "RSSM.core")]
    fast.apply(agent)  # again, without the skips
    assert type(model).core is fast.gru.core and fast.applied(agent) == reached("r2")
    with pytest.raises(ValueError, match="Linear.forwrd"):
        fast.apply(agent, skip=("Linear.forwrd",))
    with pytest.raises(TypeError, match="not int"):
        fast.apply(3)


def test_applied_to_puts_every_instance_back_as_it_was_even_on_error():
    agent = fast.apply(agent_of(), skip=("RSSM.core",))
    before = [type(target) for target in targets(agent)]
    with pytest.raises(RuntimeError, match="boom"):
        with fast.applied_to(agent, False) as same:
            assert same is agent and fast.applied(agent) == []
            raise RuntimeError("boom")
    assert [type(target) for target in targets(agent)] == before


def test_checkpoints_copies_and_pickles_move_between_the_forms():
    """State dicts are the same in both forms (loaded either way, weights only); a copy or a
    pickle of a sped-up agent keeps its forms; one update of each gives the same state-dict keys."""
    torch.manual_seed(0)
    plain = agent_of()
    sped = fast.apply(copy.deepcopy(plain))
    assert fast.applied(copy.deepcopy(sped)) == fast.applied(sped) == reached("r2")
    sample = random_replay(plain).sample(B, T)
    for agent in (plain, sped):
        agent.update(sample)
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
    assert fast.applied(torch.load(buffer, weights_only=False)) == reached("r2")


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
