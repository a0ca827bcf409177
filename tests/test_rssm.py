"""Tests of rssm.py: the free-bits KL by hand, the block-GRU core by hand, resets and shapes (paper §2–3).
The fast ``observe`` (fast/weight_tape.py) is tested against the plain loop in test_fast_weight_tape.py."""

import math

import pytest
import torch
import torch.nn.functional as F

from rssm import RSSM, kl_loss

SIZES = dict(embed_size=10, action_dim=3, deter=16, hidden=8, stoch=4, classes=5, blocks=4)


def small_rssm(seed=0):
    torch.manual_seed(seed)
    return RSSM(**SIZES)


# ------------------------------------------------------------------------------------ KL
def naive_kl(post, prior):
    """Σ_s Σ_k q_sk (log q_sk − log p_sk) from softmax of the raw logits, by loops; (..., S, K) → (...)."""
    lead = post.shape[:-2]
    post2, prior2 = post.double().reshape(-1, *post.shape[-2:]), prior.double().reshape(-1, *prior.shape[-2:])
    out = []
    for q_row, p_row in zip(post2.tolist(), prior2.tolist()):
        total = 0.0
        for q_logits, p_logits in zip(q_row, p_row):
            qz = sum(math.exp(v) for v in q_logits)
            pz = sum(math.exp(v) for v in p_logits)
            for ql, pl in zip(q_logits, p_logits):
                q = math.exp(ql) / qz
                total += q * (math.log(q) - math.log(math.exp(pl) / pz))
        out.append(total)
    return torch.tensor(out, dtype=torch.float64).reshape(lead)


def test_kl_loss_matches_hand_kl_on_raw_logits_with_free_nats():
    torch.manual_seed(0)
    post = torch.randn(2, 3, 4, 5) * 3  # peaked: unimix inside the KL would change it visibly
    prior = torch.randn(2, 3, 4, 5) * 3
    dyn, rep = kl_loss(post, prior, free_nats=1.0)
    expected = naive_kl(post, prior).clamp(min=1.0)
    assert dyn.shape == rep.shape == (2, 3)
    torch.testing.assert_close(dyn.double(), expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(rep.double(), expected, rtol=1e-5, atol=1e-5)
    assert (naive_kl(post, prior) > 1).all()  # the clip is inactive here: the values are really compared
    dyn0, _ = kl_loss(post, prior, free_nats=0.0)
    torch.testing.assert_close(dyn0.double(), naive_kl(post, prior), rtol=1e-5, atol=1e-5)


def test_dyn_trains_only_prior_and_rep_only_posterior():
    torch.manual_seed(1)
    post = (torch.randn(3, 4, 5) * 3).requires_grad_(True)
    prior = (torch.randn(3, 4, 5) * 3).requires_grad_(True)
    dyn, rep = kl_loss(post, prior)
    dyn.sum().backward()
    assert post.grad is None or torch.count_nonzero(post.grad) == 0
    assert prior.grad.abs().sum() > 0
    post.grad, prior.grad = None, None
    dyn, rep = kl_loss(post, prior)
    rep.sum().backward()
    assert prior.grad is None or torch.count_nonzero(prior.grad) == 0
    assert post.grad.abs().sum() > 0


def test_no_gradient_below_free_nats():
    torch.manual_seed(2)
    post = torch.randn(2, 4, 5) * 3
    prior = post.clone()
    prior[0] = torch.randn(4, 5) * 3  # row 0: KL > 1, row 1: KL = 0
    prior[1] += 0.05 * torch.randn(4, 5)  # row 1: small KL < 1 but not 0
    kl = naive_kl(post, prior)
    assert kl[0] > 1 and 0 < kl[1] < 1
    post.requires_grad_(True)
    prior.requires_grad_(True)
    dyn, rep = kl_loss(post, prior, free_nats=1.0)
    assert dyn[1].item() == 1.0 and rep[1].item() == 1.0
    (dyn + rep).sum().backward()
    assert torch.count_nonzero(post.grad[1]) == 0 and torch.count_nonzero(prior.grad[1]) == 0
    assert post.grad[0].abs().sum() > 0 and prior.grad[0].abs().sum() > 0


# ---------------------------------------------------------------------------------- core
def naive_core(rssm, stoch, deter, action):
    """The block-GRU step with explicit loops over the blocks."""
    def hidden(layer, x):
        lin, norm = layer[0], layer[1]
        y = x @ lin.weight.T + lin.bias
        y = y / torch.sqrt(y.square().mean(-1, keepdim=True) + 1e-4) * norm.weight
        return y * torch.sigmoid(y)

    clipped = action / torch.clamp(action.abs(), min=1.0)
    u = torch.cat([hidden(rssm.in_deter, deter), hidden(rssm.in_stoch, stoch.flatten(-2)),
                   hidden(rssm.in_action, clipped)], -1)
    groups, deter_size = rssm.blocks, rssm.deter
    chunk = deter_size // groups
    w1, b1 = rssm.gru_in.weight, rssm.gru_in.bias  # the official (G, D/G + 3H, D/G) block weight
    ys = []
    for g in range(groups):
        block_in = torch.cat([deter[:, g * chunk:(g + 1) * chunk], u], -1)
        ys.append(block_in @ w1[g] + b1[g * chunk:(g + 1) * chunk])
    y = torch.cat(ys, -1)
    y = y / torch.sqrt(y.square().mean(-1, keepdim=True) + 1e-4) * rssm.gru_norm.weight  # over all D units
    y = y * torch.sigmoid(y)
    w2, b2 = rssm.gru_out.weight, rssm.gru_out.bias
    resets, cands, updates = [], [], []
    for g in range(groups):
        out = y[:, g * chunk:(g + 1) * chunk] @ w2[g] + b2[g * 3 * chunk:(g + 1) * 3 * chunk]
        resets.append(out[:, :chunk])
        cands.append(out[:, chunk:2 * chunk])
        updates.append(out[:, 2 * chunk:])
    reset, cand, update = torch.sigmoid(torch.cat(resets, -1)), torch.cat(cands, -1), torch.cat(updates, -1)
    cand = torch.tanh(reset * cand)
    update = torch.sigmoid(update - 1)
    return update * cand + (1 - update) * deter


def test_core_matches_hand_written_block_gru():
    rssm = small_rssm(3)
    with torch.no_grad():
        for param in rssm.parameters():
            param.add_(0.3 * torch.randn_like(param))  # non-trivial biases and norm scales
    stoch = F.one_hot(torch.randint(0, 5, (6, 4)), 5).float()
    deter = torch.randn(6, 16)
    action = torch.randn(6, 3) * 2
    with torch.no_grad():
        torch.testing.assert_close(rssm.core(stoch, deter, action), naive_core(rssm, stoch, deter, action),
                                   rtol=1e-5, atol=1e-5)


def test_update_gate_favours_keeping_the_old_state():
    rssm = small_rssm(4)
    with torch.no_grad():
        rssm.gru_out.weight.zero_()
        rssm.gru_out.bias.zero_()  # zero pre-activations: reset 0.5, candidate tanh(0) = 0, μ = σ(−1)
    deter = torch.randn(5, 16)
    stoch = F.one_hot(torch.randint(0, 5, (5, 4)), 5).float()
    with torch.no_grad():
        new = rssm.core(stoch, deter, torch.randn(5, 3))
    keep = 1 - 1 / (1 + math.exp(1.0))  # 1 − σ(−1) ≈ 0.731
    torch.testing.assert_close(new, keep * deter)


def test_action_soft_clip_with_constant_denominator():
    rssm = small_rssm(5)
    seen = {}
    rssm.in_action.register_forward_pre_hook(lambda module, args: seen.__setitem__("a", args[0]))
    action = torch.tensor([[-3.0, -0.5, 2.5], [0.2, 1.0, -1.5]], requires_grad=True)
    stoch, deter = rssm.initial(2)
    rssm.core(stoch, deter, action)
    expected = torch.tensor([[-1.0, -0.5, 1.0], [0.2, 1.0, -1.0]])
    torch.testing.assert_close(seen["a"], expected)
    upstream = torch.randn(2, 3)
    (grad,) = torch.autograd.grad((seen["a"] * upstream).sum(), action)
    # sg on max(1, |a|): the gradient is a plain division, not the zero gradient of a hard clip
    torch.testing.assert_close(grad, upstream / torch.clamp(action.detach().abs(), min=1.0))


# ------------------------------------------------------------------------- observe / reset
def test_observe_shapes_onehot_stoch_and_prior_of_every_posterior_h():
    rssm = small_rssm(6)
    batch, time = 3, 7
    embed = torch.randn(batch, time, 10)
    prev_action = torch.randn(batch, time, 3)
    is_first = torch.zeros(batch, time, dtype=torch.bool)
    is_first[:, 0] = True
    stoch, deter = rssm.initial(batch)
    assert torch.equal(stoch, torch.zeros(batch, 4, 5)) and torch.equal(deter, torch.zeros(batch, 16))
    out = rssm.observe(stoch, deter, prev_action, embed, is_first)
    assert out["stoch"].shape == (batch, time, 4, 5)
    assert out["deter"].shape == (batch, time, 16)
    assert out["post_logits"].shape == out["prior_logits"].shape == (batch, time, 4, 5)
    torch.testing.assert_close(out["stoch"].sum(-1), torch.ones(batch, time, 4))
    torch.testing.assert_close(out["prior_logits"], rssm.prior_logits(out["deter"]))
    torch.testing.assert_close(out["post_logits"], rssm.posterior_logits(out["deter"], embed))
    feat = rssm.feature(out["stoch"], out["deter"])
    assert feat.shape == (batch, time, rssm.feat_size) and rssm.feat_size == 4 * 5 + 16
    torch.testing.assert_close(feat[..., :20], out["stoch"].flatten(-2))  # stoch first
    torch.testing.assert_close(feat[..., 20:], out["deter"])


def test_is_first_makes_the_step_independent_of_the_previous_state():
    rssm = small_rssm(7)
    embed = torch.randn(4, 10)
    state_a = (F.one_hot(torch.randint(0, 5, (4, 4)), 5).float(), torch.randn(4, 16), torch.randn(4, 3))
    state_b = (F.one_hot(torch.randint(0, 5, (4, 4)), 5).float(), torch.randn(4, 16) * 3, torch.randn(4, 3))
    zeros = (*rssm.initial(4), torch.zeros(4, 3))

    def step(state, first):
        torch.manual_seed(99)  # the same Gumbel noise for every call
        with torch.no_grad():
            return rssm.obs_step(*state, embed, torch.full((4,), first))

    for out_a, out_b, out_zero in zip(step(state_a, True), step(state_b, True), step(zeros, True)):
        torch.testing.assert_close(out_a, out_b)
        torch.testing.assert_close(out_a, out_zero)  # reset = the zero initial state, zero action
    # without the reset the previous state does matter (so the check above can fail)
    assert not torch.allclose(step(state_a, False)[1], step(state_b, False)[1])


def test_observe_resets_only_the_rows_with_is_first():
    rssm = small_rssm(8)
    embed = torch.randn(2, 3, 10)
    prev_action = torch.randn(2, 3, 3)
    is_first = torch.tensor([[True, False, False], [False, False, False]])

    def run(deter0):
        stoch0 = torch.zeros(2, 4, 5)
        torch.manual_seed(5)
        with torch.no_grad():
            return rssm.observe(stoch0, deter0, prev_action, embed, is_first)

    out_a, out_b = run(torch.randn(2, 16)), run(torch.randn(2, 16))
    torch.testing.assert_close(out_a["deter"][0], out_b["deter"][0])  # row 0 starts an episode
    assert not torch.allclose(out_a["deter"][1, 0], out_b["deter"][1, 0])  # row 1 carries the context


def test_img_step_uses_the_prior():
    rssm = small_rssm(9)
    stoch = F.one_hot(torch.randint(0, 5, (3, 4)), 5).float()
    deter, action = torch.randn(3, 16), torch.randn(3, 3)
    with torch.no_grad():
        torch.manual_seed(1)
        new_stoch, new_deter = rssm.img_step(stoch, deter, action)
        torch.testing.assert_close(new_deter, rssm.core(stoch, deter, action))
        torch.manual_seed(1)
        expected = rssm.dist(rssm.prior_logits(new_deter)).sample()
    torch.testing.assert_close(new_stoch, expected)
    assert new_stoch.shape == (3, 4, 5)


def test_straight_through_gradient_reaches_the_posterior_net_through_stoch():
    rssm = small_rssm(10)
    embed = torch.randn(2, 2, 10)
    stoch, deter = rssm.initial(2)
    out = rssm.observe(stoch, deter, torch.zeros(2, 2, 3), embed, torch.zeros(2, 2, dtype=torch.bool))
    # only the last stoch (not the KL logits): its gradient must pass the hard sample
    (out["stoch"][:, -1] * torch.randn(2, 4, 5)).sum().backward()
    assert rssm.posterior_net.net[-1].weight.grad.abs().sum() > 0


def test_block_gru_input_layer_is_the_official_single_tensor():
    """The block-GRU's input layer is one (G, D/G + 3H, D/G) weight (so that AGC clips it by the
    norm of that whole tensor, and official checkpoints map one to one), drawn as a truncated
    normal with fan_in = G·(D/G + 3H), the full block layer's input width."""
    torch.manual_seed(0)
    rssm = RSSM(embed_size=64, action_dim=6, deter=2048, hidden=256, stoch=32, classes=16, blocks=8)
    fan_in = 8 * (2048 // 8 + 3 * 256)
    assert rssm.gru_in.weight.shape == (8, 2048 // 8 + 3 * 256, 2048 // 8)
    assert rssm.gru_in.weight.std().item() == pytest.approx(1 / fan_in ** 0.5, rel=0.02)


def test_agc_clips_the_block_gru_input_layer_by_the_norm_of_the_whole_official_tensor():
    """AGC's clip factor for the block-GRU input layer is max(1, ‖g‖ / (0.3 · max(‖W‖, 1e-3)))
    with both norms over the one (G, D/G + 3H, D/G) tensor, written out here."""
    from optim import clip_grad_agc_
    torch.manual_seed(0)
    rssm = small_rssm(5)
    weight = rssm.gru_in.weight
    weight.grad = torch.randn_like(weight) * 10.0  # large enough to be clipped
    grad = weight.grad.clone()
    factor = max(1.0, grad.flatten().norm().item() / (0.3 * max(weight.detach().flatten().norm().item(), 1e-3)))
    assert factor > 1.0
    clip_grad_agc_([weight], 0.3)
    torch.testing.assert_close(weight.grad, grad / factor, rtol=1e-6, atol=0)
