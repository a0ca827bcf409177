r"""Exact speed rewrites of what the top-level modules define in their plain form.

The top-level modules hold the definitions, the form to read beside the paper. Each module
here holds a drop-in replacement for one of them that computes the same function (tested
equal, values and gradients, in tests/test_fast*.py) in less time. ``FORMS`` below lists them;
they are put in place on one agent (or any ``nn.Module`` tree) at a time:

    import fast
    fast.apply(agent)                        # every fast form, on agent's modules and optimiser
    fast.apply(agent, skip=("RSSM.core",))   # all but the named ones (tools/bench.py --fast-skip)
    fast.apply(agent, enabled=False)         # the plain forms back (``--no-fast``)
    fast.applied(agent)                      # the names of the forms in place on it
    with fast.applied_to(agent, False):      # for a block, then every instance as it was
        ...

A fast form acts on the object it is applied to and on nothing else. ``apply`` visits
``model.modules()`` and the optimisers they hold (``agent.optimizer``) and changes the class
of each instance whose class has a method of the table to a subclass that overrides that
method with its fast form (``layer.__class__`` becomes ``FastLinear``, a subclass of
``nn.Linear``; one subclass is made per plain class and set of forms, and kept). No
attribute of ``torch.nn.Linear``, of ``torch.optim`` or of the project's classes is assigned,
at import or when applying: another ``nn.Linear`` in the same process, or another agent, keeps
its plain form. The swapped classes add no parameters or buffers (the forms' caches are
plain attributes), so ``state_dict`` keys and checkpoints are the same in both forms, and
an instance pickles and copies with its form; ``isinstance(layer, nn.Linear)`` stays true.

The two-hot distributions are made afresh at every call: their fast form is put on the
modules that make them (``made_by``), whose methods then return them in the fast form.

Apply the forms before ``torch.compile`` (train.build_agent does, for ``--fast``): dynamo
traces whichever form is in place then (the weight tape steps aside by itself when the loop's
steps are compiled, ``weight_tape.compiled``).
"""

from __future__ import annotations

import contextlib
import inspect
from typing import NamedTuple

import torch
import torch.nn as nn

import behavior
import distributions
import networks
import optim
import rssm
import world_model
from baselines import decoder
from baselines.dreamerpro import DreamerProHead
from fast import dreamerpro, gru, laprop, linear, rmsnorm, twohot, upsample_conv, weight_tape


class Form(NamedTuple):
    """``fast`` computes what ``owner.attribute`` computes; ``made_by``: (class, method) pairs
    that make the owner's instances, for a form on objects made at every call."""
    owner: type
    attribute: str
    fast: object
    saves: str
    made_by: tuple = ()

    @property
    def name(self) -> str:
        return f"{self.owner.__name__}.{self.attribute}"


FORMS = (
    # plain form (the definition)              fast form (fast/…)              what it saves
    Form(networks.RMSNorm, "forward",          rmsnorm.forward,                "passes over memory, float32 copies"),
    Form(rssm.RSSM, "observe",                 weight_tape.observe,            "T weight-grad matmuls → 1 a layer"),
    Form(optim.LaProp, "step",                 laprop.step,                    "per-tensor ops → multi-tensor ops"),
    Form(decoder.ConvDecoder, "upsample_conv", upsample_conv.upsample_conv,    "64 % of the decoder's multiply-adds"),
    Form(nn.Linear, "forward",                 linear.forward,                 "MKL's slower NT GEMM (CPU)"),
    Form(rssm.RSSM, "core",                    gru.core,                       "the block-GRU's copies (no gradient)"),
    Form(distributions.TwoHot, "mean",         twohot.mean,                    "255-wide products and row sums",
         made_by=((world_model.WorldModel, "reward_dist"), (behavior.ActorCritic, "value"))),
    Form(DreamerProHead, "embed_views",        dreamerpro.embed_views,         "DreamerPro without augmentation:"),
    Form(DreamerProHead, "target_projections", dreamerpro.target_projections,  "  its unshifted views again"),
)

_made: dict = {}   # (plain class, names) → its fast class
_plain: dict = {}  # fast class → (plain class, names)


def names() -> list[str]:
    """The forms by name, "Owner.attribute" ("Linear.forward", "RSSM.core", …), in table order."""
    return [form.name for form in FORMS]


def _defines(cls: type, owner: type, attribute: str) -> bool:
    """Whether ``cls`` has ``owner``'s own ``attribute`` (a subclass that overrides it keeps its own)."""
    return issubclass(cls, owner) and inspect.getattr_static(cls, attribute, None) is vars(owner).get(attribute)


def _reached(plain: type, chosen: frozenset) -> frozenset:
    """The names in ``chosen`` of the forms that reach instances of ``plain``."""
    return frozenset(form.name for form in FORMS if form.name in chosen and (
        _defines(plain, form.owner, form.attribute) or any(_defines(plain, *made) for made in form.made_by)))


def _overrides(plain: type, reached: frozenset) -> dict:
    """The methods that the fast subclass of ``plain`` with the forms ``reached`` overrides."""
    methods = {}
    for form in FORMS:
        if form.name not in reached:
            continue
        if _defines(plain, form.owner, form.attribute):
            methods[form.attribute] = form.fast
        for maker, method in form.made_by:
            if _defines(plain, maker, method):
                made = fast_class(form.owner, frozenset({form.name}))
                methods[method] = twohot.made_fast(inspect.getattr_static(plain, method), form.owner, made)
    return methods


def fast_class(plain: type, chosen: frozenset) -> type:
    """The subclass of ``plain`` with the forms of ``chosen`` that reach it (made once, then
    kept); ``plain`` itself when none does."""
    reached = _reached(plain, chosen)
    if not reached:
        return plain
    if (plain, reached) not in _made:
        cls = type(plain)(f"Fast{plain.__name__}", (plain,),
                          {**_overrides(plain, reached), "__reduce_ex__": _reduce_ex, "__module__": __name__})
        _made[plain, reached], _plain[cls] = cls, (plain, reached)
    return _made[plain, reached]


def _reduce_ex(self, protocol):
    """Pickle and copy a fast instance as its plain class's, rebuilt in the same fast class."""
    plain, chosen = _plain[type(self)]
    reduced = object.__reduce_ex__(self, max(protocol, 2))  # (copyreg.__newobj__, (cls,), state, …)
    return (_rebuild, (plain, tuple(sorted(chosen))), *reduced[2:])


def _rebuild(plain: type, chosen: tuple):
    cls = fast_class(plain, frozenset(chosen))
    return cls.__new__(cls)


def _targets(model) -> list:
    """The instances ``apply`` acts on: ``model``'s modules and the optimisers they hold, or
    ``model`` itself when it is not a module (an optimiser, a two-hot distribution)."""
    if not isinstance(model, nn.Module):
        if not any(isinstance(model, form.owner) for form in FORMS):
            raise TypeError(f"fast forms apply to an nn.Module, a LaProp optimiser or a TwoHot, "
                            f"not {type(model).__name__}")
        return [model]
    targets = []
    for module in model.modules():
        targets.append(module)
        targets += [value for value in vars(module).values() if isinstance(value, torch.optim.Optimizer)]
    return targets


def _chosen(enabled: bool, skip) -> frozenset:
    skip = frozenset((skip,) if isinstance(skip, str) else skip)
    if skip - set(names()):
        raise ValueError(f"unknown fast forms {sorted(skip - set(names()))}: the names are {', '.join(names())}")
    return frozenset(names()) - skip if enabled else frozenset()


def apply(model, enabled: bool = True, skip=()):
    """Put every fast form in place on ``model`` (``enabled=True``), or the plain forms back.
    ``skip``: names (as ``names()`` gives them) left in their plain form. Acts on the instances of
    ``model`` alone (see the module docstring); returns ``model``."""
    chosen = _chosen(enabled, skip)
    for target in _targets(model):
        plain = _plain.get(type(target), (type(target),))[0]
        cls = fast_class(plain, chosen)
        if type(target) is not cls:
            target.__class__ = cls
    return model


def applied(model) -> list[str]:
    """The names of the fast forms in place on ``model`` (on any of its instances), in table order."""
    found = set()
    for target in _targets(model):
        found |= _plain.get(type(target), (None, frozenset()))[1]
    return [name for name in names() if name in found]


@contextlib.contextmanager
def applied_to(model, enabled: bool = True, skip=()):
    """``apply(model, enabled, skip)`` for the duration of a ``with`` block, then every instance's
    class as it was before (also on error)."""
    before = [(target, type(target)) for target in _targets(model)]
    apply(model, enabled, skip)
    try:
        yield model
    finally:
        for target, cls in before:
            if type(target) is not cls:
                target.__class__ = cls
