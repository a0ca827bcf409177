"""Tests of baselines/dreamerpro.py: Sinkhorn-Knopp against a written-out loop, the three losses
against hand-written formulas, the EMA copies, the prototype freezing and the parameter count."""

import math

import numpy as np
import pytest
import torch
import torch.nn as nn

from baselines.dreamerpro import DreamerProHead, ema_update_, norm_loss, sinkhorn, swav_loss, temporal_loss
from optim import LaProp


# ------------------------------------------------------------------------------- references
def naive_sinkhorn(scores, eps, iters):
    """SwAV's Sinkhorn-Knopp in the probability domain with loops: scores (N, K) nested lists."""
    num, size = len(scores), len(scores[0])
    q = [[math.exp(s / eps) for s in row] for row in scores]
    total = sum(sum(row) for row in q)
    q = [[v / total for v in row] for row in q]
    for _ in range(iters):
        for k in range(size):  # every prototype gets total mass 1/K
            col = sum(q[n][k] for n in range(num))
            for n in range(num):
                q[n][k] /= col * size
        for n in range(num):  # every sample gets total mass 1/N
            row = sum(q[n])
            q[n] = [v / (row * num) for v in q[n]]
    return torch.tensor([[v * num for v in row] for row in q], dtype=torch.float64)


def log_softmax_list(values):
    top = max(values)
    log_norm = top + math.log(sum(math.exp(v - top) for v in values))
    return [v - log_norm for v in values]


def random_scores(shape, seed):
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1  # cosine similarities in [−1, 1]


class TinyEncoder(nn.Module):
    """A stand-in for the world model's encoder: image dict (..., H, W, 3) uint8 → (..., E)."""

    def __init__(self, pixels, embed):
        super().__init__()
        self.linear = nn.Linear(pixels, embed)

    def forward(self, obs):
        image = obs["image"]
        return self.linear(image.reshape(*image.shape[:-3], -1).float() / 255.0 - 0.5)


def tiny_head(seed=0, **kwargs):
    torch.manual_seed(seed)
    encoder = TinyEncoder(4 * 4 * 3, 6)
    head = DreamerProHead(encoder, 6, 7, **{"num_prototypes": 5, "proto_dim": 3, **kwargs})
    return encoder, head


def tiny_batch(batch=2, time=4, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return {"image": torch.randint(0, 256, (batch, time, 4, 4, 3), generator=gen, dtype=torch.uint8),
            "prev_action": torch.randn(batch, time, 2, generator=gen),
            "is_first": torch.zeros(batch, time, dtype=torch.bool)}


# ------------------------------------------------------------------------------- sinkhorn
@pytest.mark.parametrize("iters", [1, 3, 10])
def test_sinkhorn_matches_written_out_loop(iters):
    scores = random_scores((9, 4), seed=iters)
    expected = naive_sinkhorn(scores.tolist(), 0.05, iters)
    torch.testing.assert_close(sinkhorn(scores, 0.05, iters).double(), expected, rtol=1e-5, atol=1e-6)


def test_sinkhorn_marginals():
    num, size = 30, 6
    scores = random_scores((num, size), seed=0)
    q = sinkhorn(scores, 0.05, 3).double()
    torch.testing.assert_close(q.sum(1), torch.ones(num, dtype=torch.float64))  # every row a distribution
    assert (q >= 0).all()
    q_many = sinkhorn(scores, 0.05, 300).double()  # many iterations: the columns balance to N/K
    torch.testing.assert_close(q_many.sum(0), torch.full((size,), num / size, dtype=torch.float64), rtol=1e-4, atol=1e-4)
    # Without the balancing (a row softmax alone) the columns are far from equal.
    assert ((scores / 0.05).softmax(-1).sum(0) - num / size).abs().max() > 0.5


def test_sinkhorn_leading_dims_are_one_set_of_samples():
    scores = random_scores((3, 5, 4), seed=1)
    flat = sinkhorn(scores.reshape(15, 4), 0.05, 3)
    torch.testing.assert_close(sinkhorn(scores, 0.05, 3), flat.reshape(3, 5, 4))


# ------------------------------------------------------------------------------- losses
def test_swav_loss_matches_hand_formula():
    batch, time, size, tau = 2, 3, 4, 0.1
    obs_scores = random_scores((2 * batch, time, size), seed=2)
    targets = sinkhorn(random_scores((2 * batch, time, size), seed=3), 0.05, 3).double()
    total1 = total2 = 0.0
    for b in range(batch):
        for t in range(time):
            log_p1 = log_softmax_list([obs_scores[b, t, k].item() / tau for k in range(size)])
            log_p2 = log_softmax_list([obs_scores[batch + b, t, k].item() / tau for k in range(size)])
            total1 += sum(targets[batch + b, t, k].item() * log_p1[k] for k in range(size))  # view 2 targets view 1
            total2 += sum(targets[b, t, k].item() * log_p2[k] for k in range(size))  # view 1 targets view 2
    expected = -0.5 * total1 / (batch * time) - 0.5 * total2 / (batch * time)
    assert abs(swav_loss(obs_scores, targets, tau).item() - expected) < 1e-5


def test_temporal_loss_matches_hand_formula():
    rows, time, size, tau = 4, 3, 5, 0.1
    feat_scores = random_scores((rows, time, size), seed=4)
    targets = sinkhorn(random_scores((rows, time, size), seed=5), 0.05, 3).double()
    total = 0.0
    for b in range(rows):
        for t in range(time):
            log_p = log_softmax_list([feat_scores[b, t, k].item() / tau for k in range(size)])
            total += sum(targets[b, t, k].item() * log_p[k] for k in range(size))
    assert abs(temporal_loss(feat_scores, targets, tau).item() - (-total / (rows * time))) < 1e-5


def test_norm_loss_matches_hand_formula():
    gen = torch.Generator().manual_seed(6)
    obs_proj, feat_proj = torch.randn(4, 3, 5, generator=gen), 0.3 * torch.randn(4, 3, 5, generator=gen)

    def mean_sq_dev(x):
        rows = [math.sqrt(sum(v * v for v in vec)) for vec in x.reshape(-1, x.shape[-1]).tolist()]
        return sum((r - 1) ** 2 for r in rows) / len(rows)

    expected = mean_sq_dev(obs_proj) + mean_sq_dev(feat_proj)
    assert abs(norm_loss(obs_proj, feat_proj).item() - expected) < 1e-5


def reference_head_losses(head, obs_aug, embed_aug, feat_aug):
    """The head's three losses written out in the prototype-first (K, 2B, T) layout, with the
    loop Sinkhorn for each view, the first ``warm_up`` steps dropped from the scores only."""
    with torch.no_grad():
        tau, warm = head.temperature, head.warm_up
        protos = head.prototypes.double()
        protos = protos / protos.norm(dim=-1, keepdim=True)
        unit = lambda x: x / x.norm(dim=-1, keepdim=True)
        obs = head.obs_proj(embed_aug).double()
        feat = head.feat_proj(feat_aug).double()
        ema = head.ema_obs_proj(head.ema_encoder(obs_aug)).double()
        two_b, time = obs.shape[:2]
        batch = two_b // 2
        scores = {name: torch.einsum("btp,kp->kbt", unit(x), protos)[:, :, warm:]
                  for name, x in (("obs", obs), ("feat", feat), ("ema", ema))}
        size = protos.shape[0]
        targets = torch.zeros_like(scores["ema"])  # (K, 2B, T')
        for view in range(2):
            block = scores["ema"][:, view * batch:(view + 1) * batch]  # (K, B, T')
            q = naive_sinkhorn(block.permute(1, 2, 0).reshape(-1, size).tolist(), head.sinkhorn_eps, head.sinkhorn_iters)
            targets[:, view * batch:(view + 1) * batch] = q.reshape(batch, -1, size).permute(2, 0, 1)
        obs_logp = (scores["obs"] / tau).log_softmax(0)
        feat_logp = (scores["feat"] / tau).log_softmax(0)
        swav = (-0.5 * (targets[:, batch:] * obs_logp[:, :batch]).sum(0).mean()
                - 0.5 * (targets[:, :batch] * obs_logp[:, batch:]).sum(0).mean())
        temp = -(targets * feat_logp).sum(0).mean()
        norm = (obs.norm(dim=-1) - 1).square().mean() + (feat.norm(dim=-1) - 1).square().mean()
    return {"swav": swav.item(), "temp": temp.item(), "norm": norm.item()}


@pytest.mark.parametrize("warm_up", [0, 1, 2])
def test_head_losses_match_reference(warm_up):
    encoder, head = tiny_head(warm_up=warm_up)
    head.update_ema_(encoder)
    with torch.no_grad():  # let the EMA copy differ from the online weights
        for p in encoder.parameters():
            p.add_(0.3 * torch.randn_like(p))
    head.update_ema_(encoder)
    obs_aug = head.augment(tiny_batch(), generator=torch.Generator().manual_seed(0))
    embed_aug = encoder(obs_aug)
    feat_aug = torch.randn(*embed_aug.shape[:2], 7, generator=torch.Generator().manual_seed(1))
    losses, metrics = head.losses(obs_aug, embed_aug, feat_aug)
    assert sorted(losses) == ["norm", "swav", "temp"]
    expected = reference_head_losses(head, obs_aug, embed_aug, feat_aug)
    for name, value in expected.items():
        assert abs(losses[name].item() - value) < 1e-4 * max(1.0, abs(value)), name
    assert all(not value.requires_grad for value in metrics.values())


def test_augment_two_views():
    _, head = tiny_head()
    batch = tiny_batch(batch=6, time=3)
    aug = head.augment(batch, generator=torch.Generator().manual_seed(0))
    assert set(aug) == set(batch)
    for name, value in batch.items():
        assert aug[name].shape == (12, *value.shape[1:]) and aug[name].dtype == value.dtype
    assert torch.equal(aug["prev_action"][:6], batch["prev_action"]) and torch.equal(aug["prev_action"][6:], batch["prev_action"])
    # each of the 12 sequences got its own shift: the two views of a sequence are not all equal
    assert not torch.equal(aug["image"][:6], aug["image"][6:])


# ------------------------------------------------------------------------------- gradients, EMA, freezing
def test_gradients_reach_online_parts_only():
    encoder, head = tiny_head(freeze_prototypes=0)
    head.update_ema_(encoder)
    obs_aug = head.augment(tiny_batch())
    embed_aug = encoder(obs_aug)
    feat_aug = torch.randn(*embed_aug.shape[:2], 7, requires_grad=True)
    losses, _ = head.losses(obs_aug, embed_aug, feat_aug)
    sum(losses.values()).backward()
    for module in (encoder, head.obs_proj, head.feat_proj):
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())
    assert head.prototypes.grad.abs().sum() > 0 and feat_aug.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in head.ema_encoder.parameters())
    assert all(p.grad is None and not p.requires_grad for p in head.ema_obs_proj.parameters())


def test_ema_update_function():
    online, target = nn.Linear(3, 2), nn.Linear(3, 2)
    old = [p.detach().clone() for p in target.parameters()]
    ema_update_(target, online, 0.05)
    for p_t, p_o, p_old in zip(target.parameters(), online.parameters(), old):
        torch.testing.assert_close(p_t, 0.05 * p_o + 0.95 * p_old)


def test_ema_copies_first_then_mixes_005():
    encoder, head = tiny_head()
    with torch.no_grad():
        for p in head.ema_encoder.parameters():
            p.fill_(7.0)  # clearly different from the online weights
        head.prototypes.mul_(5.0)
    head.update_ema_(encoder)  # first update: an outright copy
    assert head.ema_updates.item() == 1
    for p_e, p_o in zip(head.ema_encoder.parameters(), encoder.parameters()):
        assert torch.equal(p_e, p_o)
    for p_e, p_o in zip(head.ema_obs_proj.parameters(), head.obs_proj.parameters()):
        assert torch.equal(p_e, p_o)
    torch.testing.assert_close(head.prototypes.norm(dim=-1), torch.ones(5))  # renormalised
    before = [p.detach().clone() for p in head.ema_encoder.parameters()]
    with torch.no_grad():
        for p in encoder.parameters():
            p.add_(1.0)
        for p in head.obs_proj.parameters():
            p.add_(2.0)
    proj_before = [p.detach().clone() for p in head.ema_obs_proj.parameters()]
    head.update_ema_(encoder)  # later updates: 0.05 of the online weights
    assert head.ema_updates.item() == 2
    for p_e, p_o, p_b in zip(head.ema_encoder.parameters(), encoder.parameters(), before):
        torch.testing.assert_close(p_e, 0.05 * p_o + 0.95 * p_b)
    for p_e, p_o, p_b in zip(head.ema_obs_proj.parameters(), head.obs_proj.parameters(), proj_before):
        torch.testing.assert_close(p_e, 0.05 * p_o + 0.95 * p_b)


def one_update(encoder, head, optimizer):
    """The order of one agent update: EMA step, losses (the frozen prototypes take a zero
    gradient there), backward, step."""
    head.update_ema_(encoder)
    obs_aug = head.augment(tiny_batch())
    embed_aug = encoder(obs_aug)
    losses, metrics = head.losses(obs_aug, embed_aug, torch.randn(*embed_aug.shape[:2], 7))
    optimizer.zero_grad(set_to_none=True)
    sum(losses.values()).backward()
    grad = head.prototypes.grad.clone()
    before = head.prototypes.detach().clone()
    optimizer.step()
    return grad, before, head.prototypes.detach().clone(), metrics


def test_prototypes_frozen_for_the_first_updates():
    encoder, head = tiny_head()
    optimizer = LaProp(list(encoder.parameters()) + [p for p in head.parameters() if p.requires_grad], lr=1e-2)
    proj_before = head.obs_proj.weight.detach().clone()
    for _ in range(3):  # early updates: zero gradient, the optimiser step leaves the prototypes alone
        grad, before, after, metrics = one_update(encoder, head, optimizer)
        assert torch.count_nonzero(grad) == 0 and torch.equal(before, after)
        assert metrics["prototypes_frozen"].item() == 1.0
    assert not torch.equal(proj_before, head.obs_proj.weight)  # the rest trains meanwhile
    # The counter is incremented before the check (official): the 9,999th update is the last frozen one.
    head.ema_updates.fill_(9998)
    grad, before, after, metrics = one_update(encoder, head, optimizer)
    assert head.ema_updates.item() == 9999 and torch.count_nonzero(grad) == 0 and torch.equal(before, after)
    grad, before, after, metrics = one_update(encoder, head, optimizer)
    assert head.ema_updates.item() == 10000 and metrics["prototypes_frozen"].item() == 0.0
    assert torch.count_nonzero(grad) > 0 and not torch.equal(before, after)


def test_state_dict_keeps_ema_copies_and_counter():
    encoder, head = tiny_head()
    head.update_ema_(encoder)
    head.update_ema_(encoder)
    state = head.state_dict()
    assert any(k.startswith("ema_encoder.") for k in state) and any(k.startswith("ema_obs_proj.") for k in state)
    assert state["ema_updates"].item() == 2
    _, fresh = tiny_head(seed=1)
    fresh.load_state_dict(state)
    assert fresh.ema_updates.item() == 2
    for a, b in zip(fresh.ema_encoder.parameters(), head.ema_encoder.parameters()):
        assert torch.equal(a, b)


# ------------------------------------------------------------------------------- size
def test_parameter_count_walker_walk_12m():
    """The DreamerPro agent at 12M: R2's agent without the projector, plus the prototypes and the
    two projections; the EMA copies are not trained and not counted."""
    from agent import Agent
    from networks import count_parameters

    agent = Agent(obs_space={"image": ((64, 64, 3), np.uint8)}, action_dim=6)
    counts = agent.parameter_counts()
    wm = agent.world_model
    head = DreamerProHead(wm.encoder, wm.encoder.out_features, wm.rssm.feat_size)
    assert head.parameter_counts() == {"prototypes": 80_000, "obs_proj": 32_800, "feat_proj": 81_952}
    assert count_parameters(head) == 194_752  # the EMA copies (encoder and obs_proj) excluded
    assert sum(p.numel() for p in head.parameters()) == 194_752 + counts["encoder"] + 32_800
    assert counts["total"] - counts["projector"] + count_parameters(head) == 9_416_907
