"""Tests of world_model.py: the five losses, the zero-init heads, and where the R2 gradient goes (paper §3)."""

import pytest
import torch

import baselines
import world_model as world_model_module
from distributions import twohot
from r2_loss import redundancy_reduction_loss
from rssm import kl_loss
from world_model import WorldModel

SIZES = dict(deter=32, hidden=16, stoch=4, classes=4, blocks=4, depth=4, units=16)
B, T, A = 3, 5, 2


def make_model(obs_space=None, seed=0):
    torch.manual_seed(seed)
    obs_space = obs_space or {"image": ((16, 16, 3), torch.uint8)}
    return WorldModel(obs_space, A, **SIZES)


def make_batch(seed=1, state=False):
    gen = torch.Generator().manual_seed(seed)
    batch = {"image": torch.randint(0, 256, (B, T, 16, 16, 3), dtype=torch.uint8, generator=gen),
             "prev_action": torch.rand(B, T, A, generator=gen) * 2 - 1,
             "reward": torch.randn(B, T, generator=gen) * 3,
             "is_first": torch.zeros(B, T, dtype=torch.bool),
             "is_terminal": torch.rand(B, T, generator=gen) < 0.3}
    batch["is_first"][:, 0] = True
    if state:
        batch["state"] = torch.randn(B, T, 7, generator=gen)
    return batch


def context(model):
    return model.rssm.initial(B)


def test_loss_returns_the_five_named_finite_losses_and_shapes():
    model = make_model()
    batch = make_batch()
    losses, metrics, post = model.loss(batch, *context(model))
    assert set(losses) == {"dyn", "rep", "r2", "reward", "cont"}
    for name, value in losses.items():
        assert value.shape == () and torch.isfinite(value), name
    assert losses["dyn"] >= 1.0 and losses["rep"] >= 1.0  # free bits
    for name, value in metrics.items():
        assert torch.isfinite(value).all() and not value.requires_grad, name
    assert "r2/diag_mean" in metrics and "r2/offdiag_sq" in metrics
    ranks = model.latent_ranks(batch, *context(model))  # the collapse monitor, asked for separately
    rank = ranks["projection"]
    assert 1.0 <= rank.item() <= model.encoder.out_features and not rank.requires_grad
    assert 1.0 <= ranks["feature"].item() <= 4 * 4 + 32 and not ranks["feature"].requires_grad
    assert post["stoch"].shape == (B, T, 4, 4) and post["deter"].shape == (B, T, 32)
    assert post["feat"].shape == (B, T, 4 * 4 + 32) and post["feat"].requires_grad  # not detached (repval)


def test_losses_equal_hand_formulas():
    model = make_model(seed=2)
    with torch.no_grad():
        model.reward.net[-1].weight.normal_(0, 0.1)  # non-trivial reward predictions
    batch = make_batch(seed=3)
    torch.manual_seed(7)
    losses, _, post = model.loss(batch, *context(model))
    # the same RSSM pass by hand, same Gumbel noise
    torch.manual_seed(7)
    embed = model.encoder(batch)
    out = model.rssm.observe(*context(model), batch["prev_action"], embed, batch["is_first"])
    feat = model.rssm.feature(out["stoch"], out["deter"])
    torch.testing.assert_close(feat, post["feat"])
    dyn, rep = kl_loss(out["post_logits"], out["prior_logits"], 1.0)
    torch.testing.assert_close(losses["dyn"], dyn.mean())
    torch.testing.assert_close(losses["rep"], rep.mean())
    r2, _ = redundancy_reduction_loss(model.projector(feat.reshape(B * T, -1)), embed.reshape(B * T, -1), 5e-4)
    torch.testing.assert_close(losses["r2"], r2)
    log_softmax = model.reward(feat).log_softmax(-1)
    reward_nll = -(twohot(batch["reward"], model.bins) * log_softmax).sum(-1)
    torch.testing.assert_close(losses["reward"], reward_nll.mean())
    prob = torch.sigmoid(model.cont(feat).squeeze(-1))
    target = 1.0 - batch["is_terminal"].float()
    cont_nll = -(target * prob.log() + (1 - target) * (1 - prob).log())
    torch.testing.assert_close(losses["cont"], cont_nll.mean(), rtol=1e-5, atol=1e-5)


def test_reward_head_predicts_exactly_zero_at_init_and_cont_head_is_not_zero():
    model = make_model()
    feat = torch.randn(6, model.rssm.feat_size) * 5
    assert (model.reward_dist(feat).mean() == 0).all()
    assert model.cont.net[-1].weight.abs().sum() > 0  # outscale 1.0
    prob = model.cont_prob(feat)
    assert prob.shape == (6,) and ((prob > 0) & (prob < 1)).all()


def test_r2_gradient_reaches_encoder_projector_rssm_not_heads():
    model = make_model()
    losses, _, _ = model.loss(make_batch(), *context(model))
    losses["r2"].backward()  # every other loss scale zero
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.projector.parameters())
    assert model.encoder.cnn.convs[0].weight.grad.abs().sum() > 0
    assert model.rssm.posterior_net.net[-1].weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in model.reward.parameters())
    assert all(p.grad is None for p in model.cont.parameters())
    assert all(p.grad is None for p in model.rssm.prior_net.parameters())  # the R2 term ignores the prior


def encoder_grads_of_r2(monkeypatch, loss_fn):
    model = make_model(seed=4)
    monkeypatch.setattr(world_model_module, "redundancy_reduction_loss", loss_fn)
    torch.manual_seed(11)
    losses, _, _ = model.loss(make_batch(seed=5), *context(model))
    losses["r2"].backward()
    return [p.grad.clone() for p in model.encoder.parameters()]


def test_r2_reaches_the_encoder_only_through_the_posterior_path(monkeypatch):
    shipped = encoder_grads_of_r2(monkeypatch, redundancy_reduction_loss)
    # feeding an explicitly detached embedding as the target must change nothing
    detached = encoder_grads_of_r2(monkeypatch, lambda z, e, *args: redundancy_reduction_loss(z, e.detach(), *args))
    for a, b in zip(shipped, detached):
        torch.testing.assert_close(a, b, rtol=0, atol=0)

    # a target side that is *not* detached changes the encoder gradient (so the check above can fail)
    def live_target_loss(z, e, lambd=5e-4, with_rank=True):
        zs = (z - z.mean(0)) / (z.std(0) + 1e-8)
        es = (e - e.mean(0)) / (e.std(0) + 1e-8)
        corr = zs.T @ es / z.shape[0]
        diag = torch.diagonal(corr)
        return (1 - diag).square().sum() + lambd * (corr.square().sum() - diag.square().sum()), {}

    live = encoder_grads_of_r2(monkeypatch, live_target_loss)
    assert any(not torch.allclose(a, b) for a, b in zip(shipped, live))


def test_state_and_image_encoders_concatenate():
    model = make_model({"image": ((16, 16, 3), torch.uint8), "state": ((7,), torch.float32)})
    assert model.encoder.out_features == 16 + 16  # CNN 16·1·1 channels + MLP U = 16
    batch = make_batch(state=True)
    embed = model.encoder(batch)
    assert embed.shape == (B, T, 32)
    torch.testing.assert_close(embed[..., :16], model.encoder.cnn(batch["image"]))
    torch.testing.assert_close(embed[..., 16:], model.encoder.mlp(batch["state"]))
    losses, _, _ = model.loss(batch, *context(model))
    assert all(torch.isfinite(v) for v in losses.values())


def test_projector_maps_features_to_embedding_size():
    model = make_model()
    assert model.projector.linear.in_features == model.rssm.feat_size
    assert model.projector.linear.out_features == model.encoder.out_features
    assert model.projector.linear.bias is None


def test_decoder_baseline_replaces_r2_with_the_reconstruction_loss():
    """The ``rep_loss="dreamer"`` baseline (paper §4): Σ_pixels (x̂ − o/255)², mean over B·T."""
    model = WorldModel({"image": ((16, 16, 3), torch.uint8)}, A, representation=baselines.representation_term("dreamer"),
                       **SIZES)
    batch = make_batch(seed=6)
    torch.manual_seed(3)
    losses, _, post = model.loss(batch, *context(model))
    assert set(losses) == {"dyn", "rep", "image", "reward", "cont"}
    recon = model.decoder(post["stoch"].flatten(-2), post["deter"])
    assert recon.shape == (B, T, 16, 16, 3) and ((recon > 0) & (recon < 1)).all()
    expected = (recon - batch["image"].float() / 255).square().sum((-3, -2, -1)).mean()
    torch.testing.assert_close(losses["image"], expected)
    ranks = model.latent_ranks(batch, *context(model))  # no projector: the feature rank alone
    assert set(ranks) == {"feature"} and 1.0 <= ranks["feature"].item() <= 4 * 4 + 32
    with pytest.raises(ValueError, match="nope"):
        baselines.representation_term("nope")


@pytest.mark.parametrize("form", ["plain", "fast"])
def test_each_kl_term_trains_its_own_side(form):
    """L_dyn = KL(sg(q) ‖ p) trains the prior, L_rep = KL(q ‖ sg(p)) the posterior and the encoder
    (paper §3). With one step (T = 1) from a context latent, h_1 depends on neither the encoder
    nor q, so the paths are apart: L_dyn reaches the prior head and the recurrent core, never the
    posterior head or the encoder; L_rep reaches the posterior head, the encoder and the core,
    never the prior head. No free bits, so that neither clip holds a gradient back."""
    import fast
    torch.manual_seed(0)
    model = WorldModel({"image": ((16, 16, 3), torch.uint8)}, A, **SIZES, free_nats=0.0)
    batch = {name: value[:, :1] for name, value in make_batch().items()}
    batch["is_first"] = torch.zeros(B, 1, dtype=torch.bool)  # from the context, not a reset
    stoch0 = torch.nn.functional.one_hot(torch.randint(0, SIZES["classes"], (B, SIZES["stoch"])),
                                         SIZES["classes"]).float()
    deter0 = torch.randn(B, SIZES["deter"])
    rssm = model.rssm
    parts = {"prior": rssm.prior_net, "posterior": rssm.posterior_net, "core": rssm.gru_out, "encoder": model.encoder}

    def reached(name):
        model.zero_grad(set_to_none=True)
        losses, _, _ = model.loss(batch, stoch0, deter0)
        losses[name].backward()
        return {part: any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())
                for part, module in parts.items()}

    with fast.applied_to(model, form == "fast"):
        assert reached("dyn") == {"prior": True, "posterior": False, "core": True, "encoder": False}
        assert reached("rep") == {"prior": False, "posterior": True, "core": True, "encoder": True}
