r"""The R2-Dreamer agent: one update step and acting (paper §3, Algorithm 1).

One update, in the official order:

    1. slow critic  θ' ← 0.02 θ + 0.98 θ'
    2. world-model losses on the replay batch → posteriors (z_t, h_t), features f_t
    3. imagine H = 15 steps from every sg(posterior); λ-returns; return scale S
    4. actor, critic and replay-value losses
    5. L = Σ_i scale_i · L_i, one backward pass through everything
    6. AGC (0.3, per tensor), LaProp step with the warm-up learning rate; a NaN/Inf loss or
       gradient skips the step
    7. the fresh posteriors are returned for the replay write-back

    L = 1.0 L_dyn + 0.1 L_rep + 0.05 L_R2 + 1.0 L_rew + 1.0 L_con + 1.0 L_π + 1.0 L_V + 0.3 L_repval

with L_R2 = redundancy_reduction_loss(P f_t, sg(e_t)). A baseline (paper §4) plugs in at one seam:
its ``world_model.RepresentationTerm`` replaces L_R2 (its losses, their scales and its modules),
and a batch ``transform`` (the shift augmentation) acts on the training batch.

Acting is the filtering step of the RSSM followed by a sample of π (training) or its mode
(evaluation).

Shapes: B × T replay batch, N = B·T, S × K latents, D deter, A actions, F features.
"""

from __future__ import annotations

import contextlib
from typing import Callable, NamedTuple

import torch
import torch.nn as nn

from behavior import ActorCritic
from networks import count_parameters
from optim import LaProp, clip_grad_agc_, warmup_lr
from world_model import WorldModel

# The scale of every loss term (paper §3); the names must equal those the losses return.
# A baseline's term (paper §4) replaces "r2" with its own losses and scales.
LOSS_SCALES = {"dyn": 1.0, "rep": 0.1, "r2": 0.05, "reward": 1.0, "cont": 1.0,
               "policy": 1.0, "value": 1.0, "repval": 0.3}


class UpdateResult(NamedTuple):
    r"""What one ``Agent.update`` gives back, all of it on the device.

    finite: 0-dim bool tensor, False where the update was skipped (a NaN/Inf loss or gradient).
    metrics: name → 0-dim tensor: the losses, their parts, ``opt/grad_norm``, ``opt/lr`` (η_k of
        this update's step, taken or skipped) and ``opt/finite``; ``floats()`` copies them.
    stoch (B, T, S, K), deter (B, T, D): the latents for ``Replay.write_latents``: the fresh
        posteriors, or for a skipped update the sample's stored ones (writing them changes nothing).
    """

    finite: torch.Tensor
    metrics: dict
    stoch: torch.Tensor
    deter: torch.Tensor

    def floats(self) -> dict:
        """The metrics as python floats (float32 values as logged; ``opt/lr`` float64): one copy
        from the device for all of them."""
        values = [value.reshape(()).to(torch.promote_types(value.dtype, torch.float32)).double()
                  for value in self.metrics.values()]  # bf16 → float32 → float64; float64 stays
        return dict(zip(self.metrics, torch.stack(values).tolist()))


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
    def update(self, sample: dict) -> UpdateResult:
        r"""One gradient update on a replay sample of B slices of T + 1 steps (the module docstring's
        steps 1–7). A NaN/Inf loss or gradient skips the LaProp step (step 6): the weights, the
        optimiser state and the update count stay as they were and the skip is counted, as the
        official code's GradScaler skips such a step; what moved before the losses (the slow
        critic, the return-scale EMAs, DreamerPro's targets) has moved, mixes of finite weights.

        The host reads the skip flag here; ``fast.apply`` puts in place the form of this update
        that decides it on the device and never waits on the host (fast/update.py).

        Args:
            sample: ``Replay.sample`` output; position 0 gives the context latent, positions
                1 … T the data, and the action fed with o_t is the stored a_{t−1}.
        """
        batch, stoch0, deter0 = self.split_sample(sample)
        updates = int(self.updates)  # k, the completed updates
        self.behavior.update_slow_critic(updates)  # 1. before the losses (official order)
        total, metrics, post = self.losses(batch, stoch0, deter0)  # 2.–5.
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()  # 5. one backward pass through everything
        grad_norms = clip_grad_agc_(self.trained, self.agc, self.agc_pmin)  # 6. (P,) norms before clipping
        finite = bool(torch.isfinite(total) & torch.isfinite(grad_norms).all())
        lr = warmup_lr(updates, self.lr, self.warmup)
        if finite:
            for group in self.optimizer.param_groups:
                group["lr"] = lr
            self.optimizer.step()
            self.updates += 1
        else:  # a NaN/Inf never reaches the weights
            self.skipped += 1
        self.optimizer.zero_grad(set_to_none=True)
        device = total.device
        metrics.update({"opt/grad_norm": grad_norms.square().sum().sqrt(),
                        "opt/lr": torch.tensor(lr, dtype=torch.float64, device=device),
                        "opt/finite": torch.tensor(float(finite), device=device)})
        if finite:  # 7. the fresh posteriors, detached: the replay stores them as constants
            stoch, deter = post["stoch"].detach(), post["deter"].detach()
        else:  # the sample's stored ones: writing them back changes nothing
            stoch, deter = sample["stoch"][:, 1:], sample["deter"][:, 1:]
        return UpdateResult(torch.tensor(finite, device=device), metrics, stoch, deter)

    def losses(self, batch: dict, stoch0: torch.Tensor, deter0: torch.Tensor):
        r"""Steps 2–5 of the update: the world model's losses, imagination from sg(posteriors), the
        return scale, the actor-critic's losses and their sum L = Σ_i scale_i · L_i.

        Returns:
            total: L, a scalar in float32 at least (bf16 losses under autocast are summed in
                float32; float64 stays).
            metrics: name → detached 0-dim tensor: ``loss/<name>`` of every term, ``loss/total``,
                the world model's ``wm/…`` and the actor-critic's ``ac/…``.
            post: the posteriors (stoch, deter, feat) of the batch, with gradient.
        """
        with self._autocast(stoch0.device):
            wm_losses, wm_metrics, post = self.world_model.loss(batch, stoch0, deter0)
            # sg: imagination starts from the posteriors as constants (no gradient through them).
            start_stoch = post["stoch"].detach().reshape(-1, *post["stoch"].shape[2:])  # (N, S, K)
            start_deter = post["deter"].detach().reshape(-1, post["deter"].shape[-1])  # (N, D)
            traj = self.behavior.imagine(self.world_model, start_stoch, start_deter)
            scale = self.behavior.ret_norm.update(traj["ret"])
            ac_losses, ac_metrics = self.behavior.loss(traj, scale, post["feat"], batch)
        losses = {**wm_losses, **ac_losses}
        assert losses.keys() == self.scales.keys(), f"loss names {sorted(losses)} != scale names {sorted(self.scales)}"
        total = sum(self.scales[name] * value.to(torch.promote_types(value.dtype, torch.float32))
                    for name, value in losses.items())
        metrics = {f"loss/{name}": value for name, value in losses.items()}
        metrics.update({f"wm/{k}": v for k, v in wm_metrics.items()})
        metrics.update({f"ac/{k}": v for k, v in ac_metrics.items()})
        metrics["loss/total"] = total
        return total, {name: value.detach() for name, value in metrics.items()}, post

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

