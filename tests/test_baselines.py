"""Tests of the baselines' seam (baselines/__init__.py, baselines/terms.py): the settings pick the
term and the transform, each term's losses equal their formulas written out here, the agent calls
a term's hooks in the update's order, and the paper modules import nothing from baselines/."""

import ast
import dataclasses
from pathlib import Path

import pytest
import torch

import config
from agent import Agent
from baselines import batch_transform, representation_term
from baselines.augment import translate
from baselines.infonce import infonce_loss
from baselines.terms import DecoderTerm, DreamerProTerm, InfoNCETerm
from distributions import symlog
from world_model import RepresentationTerm

ROOT = Path(__file__).resolve().parent.parent
SIZES = dict(deter=32, hidden=16, stoch=4, classes=3, blocks=2, depth=2, units=16)
PIXELS, STATE = {"image": ((16, 16, 3), torch.uint8)}, {"state": ((5,), torch.float32)}
A, B, T = 2, 3, 5


def sample(obs_space, seed=0):
    """A replay sample of B slices of T + 1 steps for ``Agent.update``."""
    gen = torch.Generator().manual_seed(seed)
    data = {"action": torch.rand(B, T + 1, A, generator=gen) * 2 - 1, "reward": torch.randn(B, T + 1, generator=gen),
            "is_first": torch.rand(B, T + 1, generator=gen) < 0.2, "is_last": torch.zeros(B, T + 1, dtype=torch.bool),
            "is_terminal": torch.rand(B, T + 1, generator=gen) < 0.1,
            "stoch": torch.nn.functional.one_hot(torch.randint(0, 3, (B, T + 1, 4), generator=gen), 3).float(),
            "deter": torch.randn(B, T + 1, 32, generator=gen)}
    if "image" in obs_space:
        data["image"] = torch.randint(0, 256, (B, T + 1, 16, 16, 3), dtype=torch.uint8, generator=gen)
    if "state" in obs_space:
        data["state"] = torch.randn(B, T + 1, 5, generator=gen)
    return data


def agent_of(obs_space, rep_loss, **kwargs):
    torch.manual_seed(0)
    return Agent(obs_space, A, model={**SIZES, "representation": representation_term(rep_loss)}, **kwargs)


def forward(agent, data):
    """The world model's clean pass on a sample: batch, post, feat (B, T, F), embed (B, T, E), context."""
    batch, stoch0, deter0 = agent.split_sample(data)
    wm = agent.world_model
    embed = wm.encoder(batch)
    post = wm.rssm.observe(stoch0, deter0, batch["prev_action"], embed, batch["is_first"])
    return batch, post, wm.rssm.feature(post["stoch"], post["deter"]), embed, (stoch0, deter0)


# ------------------------------------------------------------------------------ the settings
def test_settings_pick_the_term():
    assert representation_term("r2") is None and representation_term(config.Config()) is None
    for name, cls in (("dreamer", DecoderTerm), ("infonce", InfoNCETerm), ("dreamerpro", DreamerProTerm)):
        assert representation_term(name).func is cls
        assert representation_term({"rep_loss": name}).func is cls
    with pytest.raises(ValueError, match="unknown rep_loss 'nope'"):
        representation_term("nope")
    with pytest.raises(ValueError, match="needs image observations"):
        Agent(STATE, A, model={**SIZES, "representation": representation_term("dreamerpro")})


def test_dreamerpro_options_come_from_the_config_fields():
    cfg = dataclasses.replace(config.Config(), rep_loss="dreamerpro", pro_prototypes=7, pro_dim=5, pro_temperature=0.3,
                              pro_sinkhorn_eps=0.2, pro_sinkhorn_iters=4, pro_ema=0.5, pro_freeze=9, shift_pad=1)
    head = Agent(PIXELS, A, model={**SIZES, "representation": representation_term(cfg)}).world_model.dreamerpro
    assert tuple(head.prototypes.shape) == (7, 5)
    assert (head.temperature, head.sinkhorn_eps, head.sinkhorn_iters, head.ema_fraction, head.freeze_prototypes,
            head.shift) == (0.3, 0.2, 4, 0.5, 9, 1)
    partial = representation_term({"rep_loss": "dreamerpro", "pro_freeze": 3})  # the others: the head's defaults
    assert partial.keywords == {"freeze_prototypes": 3}


def test_batch_transform_shifts_the_images_only():
    assert batch_transform("none") is None and batch_transform(config.Config()) is None
    with pytest.raises(ValueError, match="unknown augment 'flip'"):
        batch_transform("flip")
    shift = batch_transform({"augment": "shift", "shift_pad": 2})
    data = sample({**PIXELS, **STATE})
    torch.manual_seed(3)
    out = shift(dict(data))
    assert list(out) == list(data)
    assert all(torch.equal(out[name], data[name]) for name in data if name != "image")
    for b in range(B):  # each sequence one of the 5 × 5 shifts of its own frames
        assert any(torch.equal(translate(data["image"][b:b + 1], torch.tensor([[dy, dx]]))[0], out["image"][b])
                   for dy in range(-2, 3) for dx in range(-2, 3))
    state_only = {name: value for name, value in data.items() if name != "image"}
    assert shift(state_only).keys() == state_only.keys()


# ------------------------------------------------------------------------------ the terms
def test_decoder_term_equals_the_squared_errors_written_out():
    agent = agent_of({**PIXELS, **STATE}, "dreamer")
    wm = agent.world_model
    batch, post, feat, embed, context = forward(agent, sample({**PIXELS, **STATE}))
    losses, metrics = wm.term(batch, post, feat, embed, context)
    recon = wm.decoder(post["stoch"].flatten(-2), post["deter"])
    pred = wm.state_decoder(feat)
    image = state = 0.0
    for b in range(B):
        for t in range(T):
            image += ((recon[b, t] - batch["image"][b, t].float() / 255.0) ** 2).sum() / (B * T)
            state += ((pred[b, t] - symlog(batch["state"][b, t])) ** 2).sum() / (B * T)
    torch.testing.assert_close(losses["image"], image)
    torch.testing.assert_close(losses["state"], state)
    assert metrics == {} and set(wm.term.scales) == {"image", "state"}


def test_infonce_term_is_infonce_of_the_projection():
    agent = agent_of(PIXELS, "infonce")
    wm = agent.world_model
    batch, post, feat, embed, context = forward(agent, sample(PIXELS))
    losses, metrics = wm.term(batch, post, feat, embed, context)
    expected, _ = infonce_loss(wm.projector(feat.reshape(B * T, -1)), embed.reshape(B * T, -1))
    assert torch.equal(losses["infonce"], expected) and set(metrics) == {"accuracy", "positive_logit"}


def test_dreamerpro_term_filters_the_two_views_from_the_context():
    agent = agent_of(PIXELS, "dreamerpro")
    wm = agent.world_model
    batch, post, feat, embed, (stoch0, deter0) = forward(agent, sample(PIXELS))
    torch.manual_seed(4)
    losses, _ = wm.term(batch, post, feat, embed, (stoch0, deter0))
    torch.manual_seed(4)  # the same shifts and posterior samples, written out
    views = wm.dreamerpro.augment({k: batch[k] for k in ("image", "prev_action", "is_first")})
    embed_aug = wm.encoder(views)
    post_aug = wm.rssm.observe(torch.cat([stoch0, stoch0]), torch.cat([deter0, deter0]), views["prev_action"],
                               embed_aug, views["is_first"])
    expected, _ = wm.dreamerpro.losses(views, embed_aug, wm.rssm.feature(post_aug["stoch"], post_aug["deter"]))
    assert expected.keys() == losses.keys() == wm.term.scales.keys()
    assert all(torch.equal(losses[name], expected[name]) for name in expected)


@pytest.mark.parametrize("rep_loss", ["dreamer", "infonce", "dreamerpro"])
def test_every_term_has_what_the_protocol_names(rep_loss):
    term = agent_of(PIXELS, rep_loss).world_model.term
    needed = {name for name in vars(RepresentationTerm) if not name.startswith("_")} | {"__call__"}
    needed |= set(RepresentationTerm.__annotations__)
    assert all(hasattr(term, name) for name in needed), needed - {name for name in needed if hasattr(term, name)}
    assert term.name == rep_loss


# ------------------------------------------------------------------------------ the seam
class SpyTerm(InfoNCETerm):
    """InfoNCE with a record of its calls."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.calls = 0

    def __call__(self, *args):
        self.calls += 1
        return super().__call__(*args)


def test_the_seam_is_the_terms_losses_scales_and_modules_called_once_per_update():
    """The agent asks a term for nothing but its losses (once per update, a skipped one too), their
    scales and its modules; its gradient reaches its modules through the one optimiser."""
    torch.manual_seed(0)
    agent = Agent(PIXELS, A, model={**SIZES, "representation": SpyTerm})
    term = agent.world_model.term
    before = term.projector.linear.weight.detach().clone()
    agent.update(sample(PIXELS))
    assert term.calls == 1 and not torch.equal(before, term.projector.linear.weight)
    bad = sample(PIXELS, seed=1)
    bad["reward"][0, 2] = float("nan")
    metrics = agent.update(bad).floats()
    assert metrics["opt/finite"] == 0.0 and term.calls == 2
    assert set(agent.scales) >= set(term.scales) and "r2" not in agent.scales
    trained = {id(p) for p in agent.trained}
    assert all(id(p) in trained for module in term.parameter_groups().values() for p in module.parameters())


def test_the_terms_modules_keep_the_checkpoint_names():
    def names(agent):
        return {key.split(".")[1] for key in agent.state_dict() if key.startswith("world_model.")}

    base = {"encoder", "rssm", "reward", "cont"}
    assert names(agent_of(PIXELS, "r2")) == base | {"projector"}
    assert names(agent_of(PIXELS, "infonce")) == base | {"projector"}
    assert names(agent_of(PIXELS, "dreamerpro")) == base | {"dreamerpro"}
    assert names(agent_of(PIXELS, "dreamer")) == base | {"decoder"}
    assert names(agent_of(STATE, "dreamer")) == base | {"state_decoder"}
    counts = agent_of({**PIXELS, **STATE}, "dreamer").parameter_counts()
    assert list(counts) == ["encoder", "rssm", "decoder", "state_decoder", "reward", "cont", "actor", "critic", "total"]


def test_the_paper_modules_import_nothing_from_baselines():
    for name in ("distributions", "networks", "rssm", "world_model", "behavior", "agent", "r2_loss", "optim",
                 "replay"):
        tree = ast.parse((ROOT / f"{name}.py").read_text())
        imported = [node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)]
        imported += [alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names]
        assert not [module for module in imported if module and module.split(".")[0] == "baselines"], name
