r"""DreamerPro without augmentation encodes its views once: the fast forms of
``baselines.dreamerpro.DreamerProHead.embed_views`` and ``target_projections``.

"DreamerPro without augmentation" (paper §5, ``--shift-pad 0``) shifts its two views by at most
0 pixels: both views are the unaugmented batch, image for image. The plain forms encode them
anyway, the online encoder on 2B sequences (forward and backward) and the EMA encoder on 2B,
beside the clean pass's B. With ``shift`` = 0 these forms use what is already there:

    online:  e_aug = [e, e]                    e = the clean pass's f_o(o), (B, T, E), repeated
    targets: ū_aug = [ū, ū],  ū = ḡ_o(f̄_o(o))   the EMA encoder and projection on B sequences

The same values (the encoder is deterministic), and the same gradient: the losses' gradient
with respect to e_aug reaches the encoder through the repeat, summed with the clean pass's,
instead of through a second copy of its graph. The random offsets are still drawn
(``augment``), so the random stream, and the posterior samples after it, stay the plain
form's. With a shift (the official DreamerPro, ``shift`` > 0) the plain forms run.
"""

from __future__ import annotations

import torch

from baselines.dreamerpro import DreamerProHead

_plain_embed_views = DreamerProHead.embed_views  # the definitions (baselines/dreamerpro.py)
_plain_target_projections = DreamerProHead.target_projections


def embed_views(self: DreamerProHead, encoder, views: dict, embed: torch.Tensor) -> torch.Tensor:
    """(2B, T, E): ``embed`` twice where the views are unshifted, else the plain form."""
    if self.shift != 0:
        return _plain_embed_views(self, encoder, views, embed)
    assert views["image"].shape[0] == 2 * embed.shape[0], "expected 2B views of a B-sequence batch"
    return embed.repeat(2, 1, 1)


def target_projections(self: DreamerProHead, views: dict) -> torch.Tensor:
    """(2B, T, P): the first view's targets twice where the views are unshifted, else the plain form."""
    if self.shift != 0:
        return _plain_target_projections(self, views)
    half = views["image"].shape[0] // 2
    first = {name: value[:half] for name, value in views.items()}  # view 1 = view 2 = the batch
    return self.ema_obs_proj(self.ema_encoder(first)).repeat(2, 1, 1)
