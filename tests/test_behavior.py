"""Tests of behavior.py: returns against Python loops, the return normaliser, the signs of the
actor and critic losses, imagination and the slow critic (paper §3)."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from behavior import ActorCritic, ReturnNormalizer, lambda_return, replay_return
from distributions import twohot
from world_model import WorldModel

GAMMA, LAM = 1 - 1 / 333, 0.95


# -------------------------------------------------------------------------------- returns
def naive_lambda_return(reward, cont, value, gamma, lam):
    """R_H = v_H, R_k = r_{k+1} + γ c_{k+1} ((1 − λ) v_{k+1} + λ R_{k+1}), per row by a loop."""
    out = []
    for r, c, v in zip(reward.tolist(), cont.tolist(), value.tolist()):
        horizon = len(r) - 1
        rets = [0.0] * horizon
        ret = v[horizon]
        for k in reversed(range(horizon)):
            ret = r[k + 1] + gamma * c[k + 1] * ((1 - lam) * v[k + 1] + lam * ret)
            rets[k] = ret
        out.append(rets)
    return torch.tensor(out, dtype=torch.float64)


def random_trajectory(num=4, horizon=6, seed=0):
    gen = torch.Generator().manual_seed(seed)
    reward = torch.randn(num, horizon + 1, generator=gen, dtype=torch.float64)
    cont = torch.rand(num, horizon + 1, generator=gen, dtype=torch.float64)
    value = torch.randn(num, horizon + 1, generator=gen, dtype=torch.float64) * 5
    return reward, cont, value


def test_lambda_return_matches_loop_both_shapes():
    reward, cont, value = random_trajectory()
    ret = lambda_return(reward, cont, value, GAMMA, LAM)
    assert ret.shape == (4, 6)
    torch.testing.assert_close(ret, naive_lambda_return(reward, cont, value, GAMMA, LAM))
    ret3 = lambda_return(reward[..., None], cont[..., None], value[..., None], GAMMA, LAM)
    assert ret3.shape == (4, 6, 1)
    torch.testing.assert_close(ret3[..., 0], ret)


def test_lambda_return_limits():
    reward, cont, value = random_trajectory(seed=1)
    # λ = 0: one-step TD targets
    td = lambda_return(reward, cont, value, GAMMA, 0.0)
    torch.testing.assert_close(td, reward[:, 1:] + GAMMA * cont[:, 1:] * value[:, 1:])
    # λ = 1, c = 1: discounted reward sum plus γ^(H−k) v_H
    ones = torch.ones_like(cont)
    mc = lambda_return(reward, ones, value, GAMMA, 1.0)
    horizon = reward.shape[1] - 1
    for k in range(horizon):
        expected = sum(GAMMA ** (j - k - 1) * reward[:, j] for j in range(k + 1, horizon + 1))
        expected = expected + GAMMA ** (horizon - k) * value[:, horizon]
        torch.testing.assert_close(mc[:, k], expected)


def naive_replay_return(reward, term, last, boot, gamma, lam):
    """paper §3 by a loop: R_{T−1} = b_{T−1},
    R_t = r_{t+1} + γ(1−term_{t+1})[(1 − λ(1−last_{t+1})) b_{t+1} + λ(1−last_{t+1}) R_{t+1}]."""
    out = []
    for r, te, la, b in zip(reward.tolist(), term.float().tolist(), last.float().tolist(), boot.tolist()):
        length = len(r)
        rets = [0.0] * length
        rets[-1] = b[-1]
        for t in reversed(range(length - 1)):
            lam_t = lam * (1 - la[t + 1])
            rets[t] = r[t + 1] + gamma * (1 - te[t + 1]) * ((1 - lam_t) * b[t + 1] + lam_t * rets[t + 1])
        out.append(rets)
    return torch.tensor(out, dtype=torch.float64)


def test_replay_return_matches_loop():
    gen = torch.Generator().manual_seed(2)
    reward = torch.randn(3, 9, generator=gen, dtype=torch.float64)
    boot = torch.randn(3, 9, generator=gen, dtype=torch.float64) * 4
    term = torch.rand(3, 9, generator=gen) < 0.2
    last = (torch.rand(3, 9, generator=gen) < 0.3) | term
    term[0, 4], last[1, 5] = True, True
    ret = replay_return(reward, term, last, boot, GAMMA, LAM)
    assert ret.shape == (3, 9)
    torch.testing.assert_close(ret, naive_replay_return(reward, term, last, boot, GAMMA, LAM))


# ------------------------------------------------------------------------ ReturnNormalizer
def test_return_normalizer_ema_of_percentiles_from_zero():
    torch.manual_seed(3)
    norm = ReturnNormalizer()
    low = high = 0.0
    for i in range(5):
        ret = torch.randn(64, 15) * 30 + i * 10
        scale = norm.update(ret)
        values = ret.double().flatten().numpy()
        low = 0.99 * low + 0.01 * np.quantile(values, 0.05)  # linear-interpolation quantile
        high = 0.99 * high + 0.01 * np.quantile(values, 0.95)
        assert norm.low.item() == pytest.approx(low, rel=1e-5)
        assert norm.high.item() == pytest.approx(high, rel=1e-5)
        assert scale.item() == pytest.approx(max(1.0, high - low), rel=1e-5)
    assert scale.item() > 1  # this case really is above the floor


def test_return_normalizer_scale_floor_is_one():
    norm = ReturnNormalizer()
    assert norm.scale().item() == 1.0
    assert norm.update(torch.randn(100) * 0.01).item() == 1.0


# ---------------------------------------------------------------------------- ActorCritic
FEAT, ACT = 8, 2


def small_actor_critic(discrete=False, seed=0, **kwargs):
    torch.manual_seed(seed)
    kwargs.setdefault("horizon", 1)
    return ActorCritic(FEAT, ACT, discrete=discrete, units=16, actor_layers=1, critic_layers=1, **kwargs)


def crafted_traj(ac, advantage, seed=1):
    """Two starts, horizon 1: state 0 with the given advantage, state 1 with weight 0."""
    gen = torch.Generator().manual_seed(seed)
    feat = torch.randn(2, 2, FEAT, generator=gen)
    with torch.no_grad():
        action = ac.policy(feat[:, 0]).sample()[:, None]  # (N, H, A)
    zeros = torch.zeros(2, 2)
    return {"feat": feat, "action": action, "value": zeros, "slow_value": zeros,
            "ret": torch.tensor([[advantage], [5.0]]), "weight": torch.tensor([[1.0], [0.0]])}


def replay_inputs(ac):
    batch = {"reward": torch.zeros(1, 2), "is_terminal": torch.zeros(1, 2, dtype=torch.bool),
             "is_last": torch.zeros(1, 2, dtype=torch.bool)}
    return torch.randn(1, 2, FEAT), batch


def log_prob_of_stored_action(ac, traj):
    with torch.no_grad():
        return ac.policy(traj["feat"][:, 0]).log_prob(traj["action"][:, 0])


@pytest.mark.parametrize("discrete", [False, True])
@pytest.mark.parametrize("advantage", [2.0, -2.0])
def test_policy_sgd_step_moves_log_prob_with_the_sign_of_the_advantage(discrete, advantage):
    for seed in range(3):
        torch.manual_seed(seed)
        ac = small_actor_critic(discrete, seed=seed, entropy=0.0)
        traj = crafted_traj(ac, advantage, seed=seed)
        before = log_prob_of_stored_action(ac, traj)
        losses, _ = ac.loss(traj, torch.tensor(1.0), *replay_inputs(ac))
        params = list(ac.actor.parameters())
        grads = torch.autograd.grad(losses["policy"], params)
        with torch.no_grad():
            for p, g in zip(params, grads):
                p -= 0.05 * g  # one SGD step on the policy loss
        after = log_prob_of_stored_action(ac, traj)
        change = (after - before)[0]
        assert change * math.copysign(1, advantage) > 0, (discrete, advantage, seed, change)


def test_policy_loss_equals_formula():
    torch.manual_seed(4)
    ac = small_actor_critic()
    num, horizon = 3, 1
    traj = {"feat": torch.randn(num, horizon + 1, FEAT), "action": torch.randn(num, horizon, ACT),
            "value": torch.randn(num, horizon + 1), "slow_value": torch.randn(num, horizon + 1),
            "ret": torch.randn(num, horizon) * 3, "weight": torch.rand(num, horizon)}
    scale = torch.tensor(2.5)
    replay_feat, batch = torch.randn(1, 3, FEAT), {
        "reward": torch.zeros(1, 3), "is_terminal": torch.zeros(1, 3, dtype=torch.bool),
        "is_last": torch.zeros(1, 3, dtype=torch.bool)}
    losses, _ = ac.loss(traj, scale, replay_feat, batch)
    out = ac.actor(traj["feat"][:, :horizon])
    mean, std = torch.tanh(out[..., :ACT]), 0.9 * torch.sigmoid(out[..., ACT:] + 2) + 0.1
    normal = torch.distributions.Normal(mean, std)
    log_prob = normal.log_prob(traj["action"]).sum(-1)
    advantage = (traj["ret"] - traj["value"][:, :horizon]) / scale
    expected = -(traj["weight"] * (log_prob * advantage + 3e-4 * normal.entropy().sum(-1))).mean()
    torch.testing.assert_close(losses["policy"], expected)


def test_discrete_policy_loss_equals_formula():
    """The one-hot actor (the official "onehot" head): A logits (no std half), p = 0.99 softmax + 0.01/A,
    REINFORCE on log p(a) of the imagined one-hot action plus η times the categorical entropy."""
    torch.manual_seed(6)
    ac = small_actor_critic(discrete=True)
    assert ac.actor.net[-1].out_features == ACT  # A logits, not the bounded normal's 2A
    num, horizon = 3, 1
    action = torch.nn.functional.one_hot(torch.randint(0, ACT, (num, horizon)), ACT).float()
    traj = {"feat": torch.randn(num, horizon + 1, FEAT), "action": action,
            "value": torch.randn(num, horizon + 1), "slow_value": torch.randn(num, horizon + 1),
            "ret": torch.randn(num, horizon) * 3, "weight": torch.rand(num, horizon)}
    scale = torch.tensor(1.5)
    replay_feat, batch = torch.randn(1, 3, FEAT), {
        "reward": torch.zeros(1, 3), "is_terminal": torch.zeros(1, 3, dtype=torch.bool),
        "is_last": torch.zeros(1, 3, dtype=torch.bool)}
    losses, _ = ac.loss(traj, scale, replay_feat, batch)
    probs = 0.99 * ac.actor(traj["feat"][:, :horizon]).softmax(-1) + 0.01 / ACT
    log_prob = (action * probs.log()).sum(-1)
    entropy = -(probs * probs.log()).sum(-1)
    advantage = (traj["ret"] - traj["value"][:, :horizon]) / scale
    expected = -(traj["weight"] * (log_prob * advantage + 3e-4 * entropy)).mean()
    torch.testing.assert_close(losses["policy"], expected)


def test_entropy_bonus_raises_entropy():
    ac = small_actor_critic(seed=5, entropy=1.0)
    traj = crafted_traj(ac, 0.0)  # zero advantage: only the entropy term acts
    feat0 = traj["feat"][:, 0]
    before = ac.policy(feat0).entropy()[0].item()
    losses, _ = ac.loss(traj, torch.tensor(1.0), *replay_inputs(ac))
    grads = torch.autograd.grad(losses["policy"], list(ac.actor.parameters()))
    with torch.no_grad():
        for p, g in zip(ac.actor.parameters(), grads):
            p -= 0.5 * g
    assert ac.policy(feat0).entropy()[0].item() > before


def value_loss_with_critic_predicting(ac, traj, target):
    """Set the critic's output bias so that it predicts ``target`` (two-hot logits), return L_V."""
    with torch.no_grad():
        weights = twohot(torch.tensor(target), ac.bins)
        ac.critic.net[-1].weight.zero_()
        ac.critic.net[-1].bias.copy_((weights + 1e-6).log())
    losses, _ = ac.loss(traj, torch.tensor(1.0), *replay_inputs(ac))
    return losses["value"].item(), ac.value(traj["feat"]).mean()


def test_critic_loss_is_lowest_when_the_critic_predicts_the_target():
    ac = small_actor_critic(seed=6)
    traj = crafted_traj(ac, 0.0)
    traj["ret"] = torch.full((2, 1), 3.0)
    traj["slow_value"] = torch.full((2, 2), 3.0)
    traj["weight"] = torch.ones(2, 1)
    init_loss, _ = ac.loss(traj, torch.tensor(1.0), *replay_inputs(ac))
    right, prediction = value_loss_with_critic_predicting(ac, traj, 3.0)
    torch.testing.assert_close(prediction, torch.full((2, 2), 3.0), rtol=1e-3, atol=1e-3)
    wrong, _ = value_loss_with_critic_predicting(ac, traj, -3.0)
    assert right < init_loss["value"].item() and right < wrong


def test_critic_sgd_steps_reduce_value_loss_and_move_prediction_to_target():
    ac = small_actor_critic(seed=7)
    traj = crafted_traj(ac, 0.0)
    traj["ret"] = torch.full((2, 1), 4.0)
    traj["slow_value"] = torch.full((2, 2), 4.0)
    traj["weight"] = torch.ones(2, 1)
    losses = []
    for _ in range(20):
        loss, _ = ac.loss(traj, torch.tensor(1.0), *replay_inputs(ac))
        grads = torch.autograd.grad(loss["value"], list(ac.critic.parameters()))
        with torch.no_grad():
            for p, g in zip(ac.critic.parameters(), grads):
                p -= 0.1 * g
        losses.append(loss["value"].item())
    assert losses[-1] < losses[0]
    assert 0 < ac.value(traj["feat"][:, 0]).mean()[0].item() <= 4.0


def test_critic_and_repval_losses_equal_formula():
    torch.manual_seed(8)
    ac = small_actor_critic(horizon=1)
    with torch.no_grad():
        ac.critic.net[-1].weight.normal_(0, 0.3)
        ac.slow_critic.net[-1].weight.normal_(0, 0.3)
    batch_size, length = 2, 4
    num = batch_size * length
    traj = {"feat": torch.randn(num, 2, FEAT), "action": torch.randn(num, 1, ACT),
            "value": torch.randn(num, 2), "slow_value": torch.randn(num, 2) * 2,
            "ret": torch.randn(num, 1) * 3, "weight": torch.rand(num, 1)}
    replay_feat = torch.randn(batch_size, length, FEAT)
    batch = {"reward": torch.randn(batch_size, length), "is_terminal": torch.tensor([[0, 0, 1, 0], [0, 0, 0, 0]]).bool(),
             "is_last": torch.tensor([[0, 0, 1, 0], [0, 1, 0, 0]]).bool()}
    losses, _ = ac.loss(traj, torch.tensor(1.0), replay_feat, batch)

    def nll(feat, target):
        return -(twohot(target, ac.bins) * ac.critic(feat).log_softmax(-1)).sum(-1)

    feat = traj["feat"][:, :1]
    value = (traj["weight"] * (nll(feat, traj["ret"]) + nll(feat, traj["slow_value"][:, :1]))).mean()
    torch.testing.assert_close(losses["value"], value)
    boot = traj["ret"][:, 0].reshape(batch_size, length).double()
    target = naive_replay_return(batch["reward"].double(), batch["is_terminal"], batch["is_last"], boot,
                                 ac.gamma, ac.lam).float()
    slow = (ac.slow_critic(replay_feat).softmax(-1) * ac.bins).sum(-1)
    per_step = (1 - batch["is_last"].float()) * (nll(replay_feat, target) + nll(replay_feat, slow))
    torch.testing.assert_close(losses["repval"], per_step[:, :-1].mean(), rtol=1e-5, atol=1e-5)


def test_repval_gradient_reaches_its_input_features():
    ac = small_actor_critic()
    traj = crafted_traj(ac, 1.0)
    replay_feat, batch = replay_inputs(ac)
    replay_feat.requires_grad_(True)
    with torch.no_grad():
        ac.critic.net[-1].weight.normal_(0, 0.3)
    losses, _ = ac.loss(traj, torch.tensor(1.0), replay_feat, batch)
    losses["repval"].backward()
    assert replay_feat.grad.abs().sum() > 0  # not detached: the world model learns from it
    assert all(p.grad is None for p in ac.slow_critic.parameters())


def test_critic_predicts_zero_at_init_and_slow_critic_is_a_frozen_copy():
    ac = small_actor_critic()
    feat = torch.randn(5, FEAT) * 3
    assert (ac.value(feat).mean() == 0).all() and (ac.value(feat, slow=True).mean() == 0).all()
    for p, q in zip(ac.critic.parameters(), ac.slow_critic.parameters()):
        assert torch.equal(p, q) and p is not q and not q.requires_grad


def test_slow_critic_ema():
    ac = small_actor_critic(seed=9)
    with torch.no_grad():
        for p in ac.critic.parameters():
            p.normal_()
        for q in ac.slow_critic.parameters():
            q.normal_()
    critic = [p.detach().clone() for p in ac.critic.parameters()]
    slow = [q.detach().clone() for q in ac.slow_critic.parameters()]
    ac.update_slow_critic()
    for p, q_old, q in zip(critic, slow, ac.slow_critic.parameters()):
        torch.testing.assert_close(q, 0.02 * p + 0.98 * q_old)
    for p_old, p in zip(critic, ac.critic.parameters()):
        assert torch.equal(p_old, p)  # the critic itself is untouched


# ------------------------------------------------------------------------------ imagination
def test_imagine_shapes_no_grad_weights_and_returns():
    torch.manual_seed(10)
    sizes = dict(deter=16, hidden=8, stoch=3, classes=4, blocks=4, units=16)
    model = WorldModel({"state": ((5,), torch.float32)}, ACT, **sizes)
    feat_size = model.rssm.feat_size
    ac = ActorCritic(feat_size, ACT, units=16, actor_layers=1, critic_layers=1, horizon=4)
    with torch.no_grad():  # non-trivial reward, continue and value predictions
        model.reward.net[-1].weight.normal_(0, 0.5)
        model.cont.net[-1].bias.fill_(1.0)
        ac.critic.net[-1].weight.normal_(0, 0.5)
    num, horizon = 6, 4
    stoch = F.one_hot(torch.randint(0, 4, (num, 3)), 4).float()
    deter = torch.randn(num, 16)
    traj = ac.imagine(model, stoch, deter)
    assert traj["feat"].shape == (num, horizon + 1, feat_size)
    assert traj["action"].shape == (num, horizon, ACT)
    assert traj["value"].shape == traj["slow_value"].shape == (num, horizon + 1)
    assert traj["ret"].shape == traj["weight"].shape == (num, horizon)
    assert all(not value.requires_grad for value in traj.values())
    torch.testing.assert_close(traj["feat"][:, 0], model.rssm.feature(stoch, deter))
    with torch.no_grad():
        # each deter follows the core from the previous state and the stored action
        for k in range(horizon):
            prev = traj["feat"][:, k]
            prev_stoch, prev_deter = prev[:, :12].reshape(num, 3, 4), prev[:, 12:]
            torch.testing.assert_close(traj["feat"][:, k + 1, 12:],
                                       model.rssm.core(prev_stoch, prev_deter, traj["action"][:, k]))
        feat = traj["feat"]
        reward = model.reward_dist(feat).mean().double()
        cont = model.cont_prob(feat).double()
        value = ac.value(feat).mean().double()
    torch.testing.assert_close(traj["value"].double(), value)
    assert not torch.allclose(cont, torch.ones_like(cont)) and (cont > 0).all() and (cont < 1).all()
    # w_k = Π_{j≤k} γ c_j, by a loop
    weight = torch.ones(num, horizon, dtype=torch.float64)
    for n in range(num):
        running = 1.0
        for k in range(horizon):
            running *= ac.gamma * cont[n, k].item()
            weight[n, k] = running
    torch.testing.assert_close(traj["weight"].double(), weight, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(traj["ret"].double(), naive_lambda_return(reward, cont, value, ac.gamma, ac.lam),
                               rtol=1e-4, atol=1e-4)
