r"""The R2-Dreamer agent: one update step and acting (paper §3, Algorithm 1).

One update, in the official order:

    1. slow critic  θ' ← 0.02 θ + 0.98 θ'
    2. world-model losses on the replay batch → posteriors (z_t, h_t), features f_t
    3. imagine H = 15 steps from every sg(posterior); λ-returns; return scale S
    4. actor, critic and replay-value losses
    5. L = Σ_i scale_i · L_i, one backward pass through everything
    6. AGC (0.3, per tensor), LaProp step with the warm-up learning rate; a NaN/Inf loss or
       gradient skips the step (decided on the device: the update never waits on the host)
    7. the fresh posteriors are returned for the replay write-back

    L = 1.0 L_dyn + 0.1 L_rep + 0.05 L_R2 + 1.0 L_rew + 1.0 L_con + 1.0 L_π + 1.0 L_V + 0.3 L_repval

with L_R2 = redundancy_reduction_loss(P f_t, sg(e_t)). A baseline (paper §4) plugs in at one seam:
its ``world_model.RepresentationTerm`` replaces L_R2 (its losses and scales, and its hooks around
the update), and a batch ``transform`` (the shift augmentation) acts on the training batch.

Acting is the filtering step of the RSSM followed by a sample of π (training) or its mode
(evaluation).

Shapes: B × T replay batch, N = B·T, S × K latents, D deter, A actions, F features.
"""

from __future__ import annotations

import contextlib
from typing import Callable

import torch
import torch.nn as nn

from behavior import ActorCritic
from networks import count_parameters
from optim import LaProp, clip_grad_agc_, keep_where_, warmup_lr
from world_model import WorldModel

# The scale of every loss term (paper §3); the names must equal those the losses return.
# A baseline's term (paper §4) replaces "r2" with its own losses and scales.
LOSS_SCALES = {"dyn": 1.0, "rep": 0.1, "r2": 0.05, "reward": 1.0, "cont": 1.0,
               "policy": 1.0, "value": 1.0, "repval": 0.3}


class UpdateResult:
    r"""What one ``Agent.update`` gives back, all of it on the device.

    finite: 0-dim bool tensor, False where the update was skipped (a NaN/Inf loss or gradient).
    values: the metrics, name → 0-dim tensor (the losses, their parts, the gradient norm).
    lr: 0-dim float64, η of the last applied LaProp step (``opt/lr``).
    stoch (B, T, S, K), deter (B, T, D): the latents for ``Replay.write_latents``: the fresh
        posteriors, or for a skipped update the sample's stored ones (writing them changes nothing).
    """

    def __init__(self, finite: torch.Tensor, values: dict, lr: torch.Tensor, stoch: torch.Tensor,
                 deter: torch.Tensor):
        self.finite, self.values, self.lr, self.stoch, self.deter = finite, values, lr, stoch, deter

    def metrics(self) -> dict:
        """The metrics as python floats (float32 values, as logged), with ``opt/lr`` and
        ``opt/finite`` (1.0 or 0.0): one copy from the device for all of them."""
        floats = torch.stack([value.float().reshape(()) for value in self.values.values()]).double()
        numbers = torch.cat([floats, torch.stack([self.lr.double(), self.finite.double()])]).tolist()
        return dict(zip([*self.values, "opt/lr", "opt/finite"], numbers))

    def __iter__(self):
        """``metrics, stoch, deter = agent.update(sample)``, the metrics as floats (one copy)."""
        return iter((self.metrics(), self.stoch, self.deter))


class Agent(nn.Module):
    r"""World model + actor-critic + one LaProp optimiser over all of their parameters.

    Args:
        obs_space: env observation space (image and/or state).
        action_dim: A; discrete: one-hot actions.
        model: keyword arguments of ``WorldModel`` (sizes deter, hidden, stoch, classes, blocks,
            depth, units; unimix, free_nats, r2_lambda, bins; ``representation``, a baseline's
            term in place of L_R2).
        behavior: keyword arguments of ``ActorCritic`` (horizon, gamma, lam, entropy,
            slow_fraction, slow_every, return-normaliser decay and percentiles); its width
            ``units`` defaults to the world model's.
        lr, betas, eps: LaProp; agc, agc_pmin: adaptive gradient clipping; warmup: updates of
            linear learning-rate warm-up (paper §3).
        amp: run the update under bf16 autocast (fp32 weights and optimiser; no loss scaler is
            needed because bf16 has fp32's exponent range — the official code uses fp16 with a
            GradScaler instead).
        loss_scales: overrides of the scales (``LOSS_SCALES``, or the term's in place of "r2").
        transform: None (R2-Dreamer: the batch as stored) or a function batch dict → batch dict
            applied to every training batch (``split_sample``), e.g. the shift augmentation of
            ``baselines.batch_transform``.
    """

    def __init__(self, obs_space: dict, action_dim: int, discrete: bool = False, model: dict | None = None,
                 behavior: dict | None = None, lr: float = 4e-5, betas=(0.9, 0.999), eps: float = 1e-20,
                 agc: float = 0.3, agc_pmin: float = 1e-3, warmup: int = 1000, amp: bool = False,
                 loss_scales: dict | None = None, transform: Callable[[dict], dict] | None = None):
        super().__init__()
        model = dict(model or {})
        self.world_model = WorldModel(obs_space, action_dim, **model)
        behavior = {"units": model.get("units", 256), **(behavior or {})}
        self.behavior = ActorCritic(self.world_model.rssm.feat_size, action_dim, discrete, **behavior)
        self.action_dim, self.discrete = action_dim, discrete
        self.lr, self.agc, self.agc_pmin, self.warmup, self.amp = lr, agc, agc_pmin, warmup, amp
        scales = dict(LOSS_SCALES)
        if self.world_model.term is not None:  # a baseline's losses in place of L_R2
            del scales["r2"]
            scales.update(self.world_model.term.scales)
        unknown = set(loss_scales or {}) - set(scales)
        if unknown:
            raise ValueError(f"loss scales {sorted(unknown)} name no loss of this agent ({sorted(scales)})")
        self.transform = transform
        self.scales = {**scales, **(loss_scales or {})}
        self.trained = [p for p in self.parameters() if p.requires_grad]  # slow critic, EMA copies excluded
        self.optimizer = LaProp(self.trained, lr=warmup_lr(0, lr, warmup), betas=betas, eps=eps)
        self.register_buffer("updates", torch.zeros((), dtype=torch.int64))
        self.register_buffer("skipped", torch.zeros((), dtype=torch.int64))

    def parameter_counts(self) -> dict:
        """Trainable parameters per module (the slow critic is not trained, so not counted)."""
        wm, ac = self.world_model, self.behavior
        counts = {"encoder": wm.encoder, "rssm": wm.rssm}
        counts.update({"projector": wm.projector} if wm.term is None else wm.term.parameter_groups())
        counts.update({"reward": wm.reward, "cont": wm.cont, "actor": ac.actor, "critic": ac.critic})
        counts = {name: count_parameters(module) for name, module in counts.items()}
        counts["total"] = sum(counts.values())
        return counts

    def _autocast(self, device: torch.device):
        if not self.amp:
            return contextlib.nullcontext()
        capturing = device.type == "cuda" and torch.cuda.is_current_stream_capturing()  # a CUDA graph
        return torch.autocast(device.type, dtype=torch.bfloat16, cache_enabled=not capturing)  # no cache then

    # ---------------------------------------------------------------------------- update
    def update(self, sample: dict) -> "UpdateResult":
        r"""One gradient update on a replay sample of B slices of T + 1 steps, queued on the device
        with no host synchronisation: a non-finite loss or gradient is caught there (``finite``),
        and the metrics stay there until asked for (``UpdateResult.metrics``).

        Args:
            sample: ``Replay.sample`` output; position 0 gives the context latent, positions
                1 … T the data, and the action fed with o_t is the stored a_{t−1}.
        Returns:
            an ``UpdateResult``: the flag, the metrics as device tensors and the latents for
            ``Replay.write_latents``; ``metrics, stoch, deter = agent.update(sample)`` unpacks
            it with the metrics as python floats.
        """
        device = next(self.parameters()).device
        batch, stoch0, deter0 = self.split_sample(sample)
        term = self.world_model.term  # a baseline's representation term; None: L_R2

        slow_before = self.behavior.update_slow_critic(self.updates)  # before the losses (official order)
        norm_before = [stat.clone() for stat in self.behavior.ret_norm.buffers()]  # for a skipped update
        term_before = term.before_losses(self.world_model) if term is not None else None  # DreamerPro: EMA step
        with self._autocast(device):
            wm_losses, wm_metrics, post = self.world_model.loss(batch, stoch0, deter0)
            # sg: imagination starts from the posteriors as constants (no gradient through them).
            start_stoch = post["stoch"].detach().reshape(-1, *post["stoch"].shape[2:])  # (N, S, K)
            start_deter = post["deter"].detach().reshape(-1, post["deter"].shape[-1])  # (N, D)
            traj = self.behavior.imagine(self.world_model, start_stoch, start_deter)
            scale = self.behavior.ret_norm.update(traj["ret"])
            ac_losses, ac_metrics = self.behavior.loss(traj, scale, post["feat"], batch)
        losses = {**wm_losses, **ac_losses}
        assert losses.keys() == self.scales.keys(), f"loss names {sorted(losses)} != scale names {sorted(self.scales)}"
        # In float32 at least (bf16 losses under autocast are summed in float32; float64 stays).
        total = sum(self.scales[name] * value.to(torch.promote_types(value.dtype, torch.float32))
                    for name, value in losses.items())

        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        if term is not None:
            term.after_backward()  # DreamerPro: the prototypes stay put for the first updates
        grad_norms = clip_grad_agc_(self.trained, self.agc, self.agc_pmin)  # (P,) norms before clipping
        # A NaN/Inf loss or gradient never reaches the weights: the update leaves no trace but the count.
        finite = torch.isfinite(total) & torch.isfinite(grad_norms).all()
        lr = warmup_lr(self.updates, self.lr, self.warmup)  # on the device, from the completed updates
        self.optimizer.step(lr=lr, finite=finite)  # weights and LaProp state kept where not finite
        self._undo_where_skipped(finite, slow_before, norm_before, term_before)
        last_lr = torch.where(finite, lr, warmup_lr((self.updates - 1).clamp(min=0), self.lr, self.warmup))
        self.updates += finite
        self.skipped += ~finite
        self.optimizer.zero_grad(set_to_none=True)

        metrics = {f"loss/{name}": value for name, value in losses.items()}
        metrics.update({f"wm/{k}": v for k, v in wm_metrics.items()})
        metrics.update({f"ac/{k}": v for k, v in ac_metrics.items()})
        metrics.update({"loss/total": total, "opt/grad_norm": grad_norms.square().sum().sqrt()})
        # Detached: the replay stores them as constants (the context latents of later slices); a
        # skipped update gives the sample's stored ones back, so writing them changes nothing.
        stoch = torch.where(finite, post["stoch"].detach(), sample["stoch"][:, 1:])
        deter = torch.where(finite, post["deter"].detach(), sample["deter"][:, 1:])
        return UpdateResult(finite, {name: value.detach() for name, value in metrics.items()}, last_lr, stoch, deter)

    @torch.no_grad()
    def _undo_where_skipped(self, finite: torch.Tensor, slow_before, norm_before: list, term_before) -> None:
        """A skipped update (``finite`` False, on the device) restores the slow critic, the return
        scale's EMAs and the representation term's state (DreamerPro's EMA step)."""
        skipped = ~finite
        if slow_before is not None:
            keep_where_(skipped, list(self.behavior.slow_critic.parameters()), slow_before)
        keep_where_(skipped, list(self.behavior.ret_norm.buffers()), norm_before)
        if self.world_model.term is not None:
            self.world_model.term.undo_where(term_before, skipped)

    def split_sample(self, sample: dict):
        r"""A replay sample of T + 1 steps → the T training steps, with a_{t−1} beside o_t, and the
        context latent (z_0, h_0) of position 0, with the agent's ``transform`` (if any) applied.

        Returns: batch dict of (B, T, ...), stoch0 (B, S, K), deter0 (B, D).
        """
        batch = {name: value[:, 1:] for name, value in sample.items() if name not in ("time_index", "env_index")}
        batch["prev_action"] = sample["action"][:, :-1]  # a_{t−1} goes with o_t
        if self.transform is not None:  # a baseline's augmentation (the shift)
            batch = self.transform(batch)
        dtype = next(self.parameters()).dtype  # the context latent in the weights' dtype (float32)
        return batch, sample["stoch"][:, 0].to(dtype), sample["deter"][:, 0].to(dtype)

    def latent_ranks(self, sample: dict) -> dict:
        """Effective ranks of f_t (and of P f_t, agents with a projector P) on a replay sample: the
        collapse monitor, as floats (``WorldModel.latent_ranks``)."""
        batch, stoch0, deter0 = self.split_sample(sample)
        with torch.no_grad(), self._autocast(next(self.parameters()).device):
            return {name: float(rank) for name, rank in self.world_model.latent_ranks(batch, stoch0, deter0).items()}

    # ---------------------------------------------------------------------------- acting
    def initial_state(self, num_envs: int, device=None):
        """Zero (stoch, deter, prev_action) for ``num_envs`` environments."""
        device = device or next(self.parameters()).device
        stoch, deter = self.world_model.rssm.initial(num_envs, device)
        return stoch, deter, torch.zeros(num_envs, self.action_dim, device=device)

    @torch.no_grad()
    def act(self, obs: dict, state, explore: bool = True):
        r"""Filter the new observation and pick an action (Algorithm 1 step 2).

        Args:
            obs: env observations with a leading num_envs dimension (tensors on the device).
            state: (stoch (N, S, K), deter (N, D), prev_action (N, A)) from the last call.
            explore: sample from π (training) or take its mode (evaluation).
        Returns:
            action (N, A) and the new state; the state's stoch and deter are the posterior
            that the replay stores with this observation.
        """
        stoch, deter, prev_action = state
        embed = self.world_model.encoder(obs)  # (N, E)
        stoch, deter, _ = self.world_model.rssm.obs_step(stoch, deter, prev_action, embed, obs["is_first"])
        policy = self.behavior.policy(self.world_model.rssm.feature(stoch, deter))
        action = policy.sample() if explore else policy.mode()
        return action, (stoch, deter, action)

