r"""Exact speed rewrites of what the top-level modules define in their plain form.

The top-level modules hold the definitions, the form to read beside the paper. Each module
here holds a drop-in replacement for one method of theirs that computes the same function
(tested equal, values and gradients, in tests/test_fast*.py) in less time. ``FORMS`` below
lists them; they are put in place on one agent (or any ``nn.Module`` tree) at a time:

    import fast
    fast.apply(agent)                        # every fast form, on agent's modules and optimiser
    fast.apply(agent, skip=("RSSM.core",))   # all but the named ones (tools/bench.py --fast-skip)
    fast.apply(agent, enabled=False)         # the plain forms back (``--no-fast``)
    fast.applied(agent)                      # the names of the forms in place on it
    with fast.applied_to(agent, False):      # for a block, then every instance as it was
        ...

One mechanism: a form is an attribute of the *instance*, which Python finds before the
class's method. ``apply`` visits ``model.modules()`` and the optimiser the agent holds and,
on each instance of a form's class, sets

    layer.forward = functools.partial(fast.linear.forward, layer)

(``enabled=False`` deletes it again). No class is made or changed, at import or when
applying: another ``nn.Linear`` in the same process, or another agent, keeps its plain form,
``type(layer)`` stays ``nn.Linear``, and the forms add no parameters or buffers (``state_dict``
keys and checkpoints are the same in both forms). A module copies and pickles with its forms; an
optimiser does not (torch pickles one as its state and groups alone), so a copied agent takes
its optimiser's form back from ``fast.apply`` (its fast update says so). A form reaches the
instances whose class has the owner's own method (a subclass that overrides it keeps its own).

Two forms set more than their method: LaProp's (its state dict in the plain form's format,
the optimiser's state carried across when the form comes or goes), and the two-hot mean,
whose distributions are made afresh at every call: its form is put on the modules that make
them (``made_by``), whose methods then return them in the fast class (``fast.twohot``).

Apply the forms before ``torch.compile`` (train.build_agent does, for ``--fast``): dynamo
traces whichever form is in place then (the weight tape steps aside by itself when the loop's
steps are compiled, ``weight_tape.compiled``).
"""

from __future__ import annotations

import contextlib
import functools
import inspect
from typing import NamedTuple

import torch
import torch.nn as nn

import agent
import behavior
import distributions
import networks
import optim
import rssm
import world_model
from baselines import decoder
from baselines.dreamerpro import DreamerProHead
from fast import dreamerpro, gru, laprop, linear, rmsnorm, twohot, update, upsample_conv, weight_tape


class Form(NamedTuple):
    """``fast`` computes what ``owner.attribute`` computes. ``also``: (attribute, function) pairs
    set on the owner's instances with it; ``made_by``: (class, method, function) triples, the
    methods that make the owner's instances and their fast forms, for objects made at every call."""
    owner: type
    attribute: str
    fast: object
    saves: str
    also: tuple = ()
    made_by: tuple = ()

    @property
    def name(self) -> str:
        return f"{self.owner.__name__}.{self.attribute}"

    def methods(self) -> list[tuple[type, str, str, object]]:
        """(class, its method that decides whether the form reaches an instance, attribute set,
        fast function) of every instance attribute the form sets."""
        if self.made_by:
            return [(cls, method, method, function) for cls, method, function in self.made_by]
        return [(self.owner, self.attribute, name, function)
                for name, function in ((self.attribute, self.fast), *self.also)]


FORMS = (
    # plain form (the definition)              fast form (fast/…)              what it saves
    Form(networks.RMSNorm, "forward",          rmsnorm.forward,                "passes over memory, float32 copies"),
    Form(rssm.RSSM, "observe",                 weight_tape.observe,            "T weight-grad matmuls → 1 a layer"),
    Form(optim.LaProp, "step",                 laprop.step,                    "per-tensor ops → multi-tensor ops",
         also=(("state_dict", laprop.state_dict), ("load_state_dict", laprop.load_state_dict))),
    Form(agent.Agent, "update",                update.update,                  "the host reads per update (GPU)"),
    Form(decoder.ConvDecoder, "upsample_conv", upsample_conv.upsample_conv,    "64 % of the decoder's multiply-adds"),
    Form(nn.Linear, "forward",                 linear.forward,                 "MKL's slower NT GEMM (CPU)"),
    Form(rssm.RSSM, "core",                    gru.core,                       "the block-GRU's copies (no gradient)"),
    Form(distributions.TwoHot, "mean",         twohot.SymmetricTwoHot.mean,    "255-wide products and row sums",
         made_by=((world_model.WorldModel, "reward_dist", twohot.reward_dist),
                  (behavior.ActorCritic, "value", twohot.value))),
    Form(DreamerProHead, "embed_views",        dreamerpro.embed_views,         "DreamerPro without augmentation:"),
    Form(DreamerProHead, "target_projections", dreamerpro.target_projections,  "  its unshifted views again"),
)
# The update that never waits on the host steps LaProp with the skip flag on the device.
NEEDS = {"Agent.update": "LaProp.step"}


def names() -> list[str]:
    """The forms by name, "Owner.attribute" ("Linear.forward", "RSSM.core", …), in table order."""
    return [form.name for form in FORMS]


def _reaches(target, cls: type, attribute: str) -> bool:
    """Whether ``target`` is an instance of ``cls`` with ``cls``'s own ``attribute`` (a subclass
    that overrides it keeps its own)."""
    return isinstance(target, cls) and inspect.getattr_static(type(target), attribute, None) is vars(cls).get(attribute)


def _set(target, attribute: str, function) -> bool:
    """Whether ``target.attribute`` is ``function``'s form now (``functools.partial(function, target)``)."""
    value = vars(target).get(attribute)
    return isinstance(value, functools.partial) and value.func is function and value.args == (target,)


def _targets(model) -> list:
    """The instances ``apply`` acts on: ``model``'s modules and the optimisers they hold, or
    ``model`` itself when it is an optimiser."""
    if isinstance(model, torch.optim.Optimizer):
        return [model]
    if not isinstance(model, nn.Module):
        raise TypeError(f"fast forms apply to an nn.Module or a LaProp optimiser, not {type(model).__name__}")
    targets = []
    for module in model.modules():
        targets.append(module)
        targets += [value for value in vars(module).values() if isinstance(value, torch.optim.Optimizer)]
    return targets


def _chosen(enabled: bool, skip) -> frozenset:
    skip = frozenset((skip,) if isinstance(skip, str) else skip)
    if skip - set(names()):
        raise ValueError(f"unknown fast forms {sorted(skip - set(names()))}: the names are {', '.join(names())}")
    chosen = frozenset(names()) - skip if enabled else frozenset()
    for form, needed in NEEDS.items():
        if form in chosen and needed not in chosen:
            raise ValueError(f"the fast form {form} needs {needed}: skip both or neither")
    return chosen


def _on(target) -> frozenset:
    """The names of the forms in place on ``target`` itself."""
    return frozenset(form.name for form in FORMS
                     if any(_set(target, attribute, function) for _, _, attribute, function in form.methods()))


def _put(target, chosen: frozenset) -> None:
    """Set (or delete) on ``target`` the attributes of every form that reaches it, as ``chosen`` says.
    An optimiser's state is carried across in its state dict, the format both forms read."""
    changes = [(form.name in chosen, attribute, function) for form in FORMS
               for cls, method, attribute, function in form.methods()
               if _reaches(target, cls, method) and (form.name in chosen) != _set(target, attribute, function)]
    if not changes:
        return
    saved = target.state_dict() if isinstance(target, torch.optim.Optimizer) else None
    for put, attribute, function in changes:
        if put:
            setattr(target, attribute, functools.partial(function, target))
        else:
            delattr(target, attribute)
    if saved is not None:
        target.load_state_dict(saved)


def apply(model, enabled: bool = True, skip=()):
    """Put every fast form in place on ``model`` (``enabled=True``), or the plain forms back.
    ``skip``: names (as ``names()`` gives them) left in their plain form. Acts on the instances of
    ``model`` alone (see the module docstring); returns ``model``."""
    chosen = _chosen(enabled, skip)
    for target in _targets(model):
        _put(target, chosen)
    return model


def applied(model) -> list[str]:
    """The names of the fast forms in place on ``model`` (on any of its instances), in table order."""
    found = frozenset().union(*(_on(target) for target in _targets(model)))
    return [name for name in names() if name in found]


@contextlib.contextmanager
def applied_to(model, enabled: bool = True, skip=()):
    """``apply(model, enabled, skip)`` for the duration of a ``with`` block, then every instance's
    forms as they were before (also on error)."""
    before = [(target, _on(target)) for target in _targets(model)]
    apply(model, enabled, skip)
    try:
        yield model
    finally:
        for target, forms in before:
            _put(target, forms)
