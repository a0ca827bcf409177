r"""Exact speed rewrites of what the top-level modules define in their plain form.

The top-level modules hold the definitions, the form to read beside the paper. Each module
here holds a drop-in replacement for one of them that computes the same function (tested
equal, values and gradients, in tests/test_fast*.py) in less time, and one switch puts them
all in place or takes them all out:

    import fast
    fast.enable()               # every fast form in place (training's default, ``--fast``)
    fast.disable()              # the plain forms (``--no-fast``)
    with fast.enabled(False):   # for a block, then back to what it was
        ...

    plain form (the definition)                       fast form               what it saves
    networks.RMSNorm.forward                          fast/rmsnorm.py         passes over memory, float32 copies
    rssm.RSSM.observe                                 fast/weight_tape.py     T weight-gradient matmuls → 1 a layer
    optim.LaProp.step                                 fast/laprop.py          per-tensor ops → multi-tensor ops
    baselines.decoder.ConvDecoder.upsample_conv       fast/upsample_conv.py   64 % of the decoder's multiply-adds
    torch.nn.Linear.forward (CPU)                     fast/linear.py          MKL's slower transposed-weight GEMM
    rssm.RSSM.core (no gradient)                      fast/gru.py             the block copies of the block-GRU
    distributions.TwoHot.mean                         fast/twohot.py          255-wide products and row sums
    baselines.dreamerpro.DreamerProHead.embed_views   fast/dreamerpro.py      DreamerPro without augmentation:
      and .target_projections                                                 encoding its unshifted views again

The switch replaces those class attributes, so it acts on models built before or after it.
Call it before ``torch.compile``: dynamo traces whichever form is in place then (the weight
tape steps aside by itself when the loop's steps are compiled, ``weight_tape.compiled``).
"""

from __future__ import annotations

import contextlib

import torch.nn as nn

import distributions
import networks
import optim
import rssm
from baselines import decoder
from baselines.dreamerpro import DreamerProHead
from fast import dreamerpro, gru, laprop, linear, rmsnorm, twohot, upsample_conv, weight_tape

# (owner, attribute, fast form): the fast form computes what owner.attribute computes.
REPLACEMENTS = (
    (networks.RMSNorm, "forward", rmsnorm.forward),
    (rssm.RSSM, "observe", weight_tape.observe),
    (optim.LaProp, "step", laprop.step),
    (decoder.ConvDecoder, "upsample_conv", upsample_conv.upsample_conv),
    (nn.Linear, "forward", linear.forward),
    (rssm.RSSM, "core", gru.core),
    (distributions.TwoHot, "mean", twohot.mean),
    (DreamerProHead, "embed_views", dreamerpro.embed_views),
    (DreamerProHead, "target_projections", dreamerpro.target_projections),
)
# The plain step as torch.optim will have it after the first LaProp is made (inside its hooks).
optim.LaProp.step = laprop.with_optimizer_hooks(vars(optim.LaProp)["step"])
PLAIN = tuple(vars(owner)[name] for owner, name, _ in REPLACEMENTS)  # the definitions

_enabled, _skipped = False, frozenset()


def names() -> list[str]:
    """The replacements by name, "Owner.attribute" ("Linear.forward", "RSSM.core", …)."""
    return [f"{owner.__name__}.{name}" for owner, name, _ in REPLACEMENTS]


def enable(enabled: bool = True, skip=()) -> None:
    """Put every fast form in place (``enabled=True``) or put the plain forms back. ``skip``:
    names (as ``names()`` gives them) left in their plain form, to time one rewrite against the
    code without it (``tools/bench.py --fast-skip``)."""
    global _enabled, _skipped
    skip = frozenset(skip)
    if skip - set(names()):
        raise ValueError(f"unknown fast forms {sorted(skip - set(names()))}: the names are {', '.join(names())}")
    for (owner, name, fast_form), plain, label in zip(REPLACEMENTS, PLAIN, names()):
        setattr(owner, name, fast_form if enabled and label not in skip else plain)
    _enabled, _skipped = bool(enabled), skip if enabled else frozenset()


def disable() -> None:
    """The plain forms everywhere (same as ``enable(False)``)."""
    enable(False)


def is_enabled() -> bool:
    return _enabled


@contextlib.contextmanager
def enabled(flag: bool = True, skip=()):
    """``enable(flag, skip)`` for the duration of a ``with`` block, then the previous setting again."""
    before = _enabled, _skipped
    enable(flag, skip)
    try:
        yield
    finally:
        enable(*before)
