"""The representation losses the paper compares R2-Dreamer against (paper §4): the DreamerV3
image decoder, Dreamer-InfoNCE and DreamerPro, and the random-shift augmentation. The R2 loss
itself is the top-level r2_loss.py, computed by world_model.py.

Each plugs into the agent at one seam, chosen here from a run's settings:

    WorldModel(..., representation=representation_term(cfg))   # None: R2-Dreamer's own L_R2
    Agent(..., transform=batch_transform(cfg))                   # None: the images as stored

``cfg`` is a ``config.Config``, a dict of some of its fields (the others take the baselines'
defaults) or a ``rep_loss`` name alone.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

from baselines.augment import shift_batch
from baselines.terms import DecoderTerm, DreamerProTerm, InfoNCETerm

# R2-Dreamer and the agents the paper compares it with (paper §4): they differ only in this term.
REP_LOSSES = ("r2", "dreamer", "infonce", "dreamerpro")
_TERMS = {"dreamer": DecoderTerm, "infonce": InfoNCETerm, "dreamerpro": DreamerProTerm}
# DreamerPro's Config fields → the keyword arguments of baselines.dreamerpro.DreamerProHead.
_DREAMERPRO_OPTIONS = {"pro_prototypes": "num_prototypes", "pro_dim": "proto_dim", "pro_temperature": "temperature",
                       "pro_sinkhorn_eps": "sinkhorn_eps", "pro_sinkhorn_iters": "sinkhorn_iters",
                       "pro_ema": "ema_fraction", "pro_freeze": "freeze_prototypes", "shift_pad": "shift"}


def _fields(cfg) -> dict:
    """The settings as {field: value}: a Config's fields, a dict as it is, a name as its rep_loss."""
    if isinstance(cfg, str):
        return {"rep_loss": cfg}
    if isinstance(cfg, Mapping):
        return dict(cfg)
    return dict(vars(cfg))


def representation_term(cfg="r2"):
    """The builder of the baseline's term that ``cfg.rep_loss`` names, for
    ``WorldModel(representation=...)``, or None for R2-Dreamer (``rep_loss`` "r2").

    The world model calls it once with its parts (``builder(obs_space, encoder, rssm, units,
    depth)``); DreamerPro's options come from the ``pro_*`` fields and ``shift_pad``.
    """
    fields = _fields(cfg)
    rep_loss = fields.get("rep_loss", "r2")
    if rep_loss not in REP_LOSSES:
        raise ValueError(f"unknown rep_loss {rep_loss!r}: use one of {', '.join(REP_LOSSES)}")
    if rep_loss == "r2":
        return None
    options = {}
    if rep_loss == "dreamerpro":
        options = {option: fields[field] for field, option in _DREAMERPRO_OPTIONS.items() if field in fields}
    return functools.partial(_TERMS[rep_loss], **options)


def batch_transform(cfg="none"):
    """The transform of the training batch that ``cfg.augment`` names, for
    ``Agent(transform=...)``: "shift" shifts the images by up to ``shift_pad`` px, one offset per
    sequence (the paper's augmentation ablation); "none" (R2-Dreamer) gives None."""
    fields = {"augment": cfg} if isinstance(cfg, str) else _fields(cfg)
    augment = fields.get("augment", "none")
    if augment not in ("none", "shift"):
        raise ValueError(f"unknown augment {augment!r}: use 'none' or 'shift'")
    if augment == "none":
        return None
    return functools.partial(shift_batch, pad=fields.get("shift_pad", 3))
