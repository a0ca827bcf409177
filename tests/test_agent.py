"""Tests of agent.py: the official parameter counts, a one-update smoke test at the debug size,
the update's data convention, the NaN guard and acting (paper §3)."""

import math

import pytest
import torch
import torch.nn.functional as F

from agent import LOSS_SCALES, Agent
from baselines import batch_transform, representation_term
from replay import Replay

DEBUG = dict(deter=64, hidden=32, stoch=8, classes=4, blocks=4, depth=4, units=32)
OBS = {"image": ((64, 64, 3), torch.uint8)}
A, B, T, ENVS = 3, 4, 8, 2


def test_parameter_counts_of_the_default_model_equal_the_official_ones():
    with torch.device("meta"):  # only the shapes matter: skip allocating and initialising 12M weights
        counts = Agent(obs_space={"image": ((64, 64, 3), torch.uint8)}, action_dim=6).parameter_counts()
    assert counts == {"encoder": 220_416, "rssm": 5_979_648, "projector": 2_621_440, "reward": 721_407,
                      "cont": 656_129, "actor": 791_052, "critic": 853_503, "total": 11_843_595}
    # two of them by hand: the bias-free projector F·E and the reward head
    assert 2560 * 1024 == counts["projector"]
    assert (2560 * 256 + 256) + 256 + (256 * 255 + 255) == counts["reward"]


def test_loss_scales_are_the_official_ones():
    assert LOSS_SCALES == {"dyn": 1.0, "rep": 0.1, "r2": 0.05, "reward": 1.0, "cont": 1.0,
                           "policy": 1.0, "value": 1.0, "repval": 0.3}


def make_agent(seed=0, **kwargs):
    torch.manual_seed(seed)
    return Agent(OBS, A, model=DEBUG, **kwargs)


def random_replay(agent, steps=20, seed=1, encode_steps=False):
    """A Replay filled with random observations; with ``encode_steps`` action[0] = step index."""
    spec = {"image": ((64, 64, 3), torch.uint8), "action": ((A,), torch.float32), "reward": ((), torch.float32),
            "is_first": ((), torch.bool), "is_last": ((), torch.bool), "is_terminal": ((), torch.bool),
            "stoch": ((DEBUG["stoch"], DEBUG["classes"]), torch.float32), "deter": ((DEBUG["deter"],), torch.float32)}
    replay = Replay(steps * ENVS, ENVS, spec, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    for t in range(steps):
        action = torch.rand(ENVS, A, generator=gen) * 2 - 1
        if encode_steps:
            action[:, 0] = t
        replay.add({"image": torch.randint(0, 256, (ENVS, 64, 64, 3), dtype=torch.uint8, generator=gen),
                    "action": action, "reward": torch.randn(ENVS, generator=gen),
                    "is_first": torch.full((ENVS,), t % 9 == 0), "is_last": torch.full((ENVS,), t % 9 == 8),
                    "is_terminal": torch.rand(ENVS, generator=gen) < 0.05,
                    "stoch": F.one_hot(torch.randint(0, DEBUG["classes"], (ENVS, DEBUG["stoch"]), generator=gen),
                                       DEBUG["classes"]).float(),
                    "deter": torch.randn(ENVS, DEBUG["deter"], generator=gen)})
    return replay


def snapshot(agent):
    return [p.detach().clone() for p in agent.trained]


def test_smoke_one_update_at_debug_size():
    agent = make_agent()
    replay = random_replay(agent)
    sample = replay.sample(B, T)
    before = snapshot(agent)
    result = agent.update(sample)
    metrics, stoch, deter = result.floats(), result.stoch, result.deter
    assert int(agent.updates) == 1 and int(agent.skipped) == 0
    assert metrics["opt/finite"] == 1.0
    assert all(math.isfinite(v) for v in metrics.values()), {k: v for k, v in metrics.items() if not math.isfinite(v)}
    for name in LOSS_SCALES:
        assert f"loss/{name}" in metrics
    assert metrics["opt/lr"] == pytest.approx(4e-8)  # the first warm-up step
    assert any(not torch.equal(b, p) for b, p in zip(before, agent.trained)), "weights changed"
    assert stoch.shape == (B, T, DEBUG["stoch"], DEBUG["classes"]) and deter.shape == (B, T, DEBUG["deter"])
    assert not stoch.requires_grad and not deter.requires_grad
    replay.write_latents(sample, stoch, deter)
    time, env = sample["time_index"][:, 1:], sample["env_index"][:, None]
    assert replay.data["deter"][time, env].shape == (B, T, DEBUG["deter"])


def test_optimizer_covers_every_trainable_parameter_but_not_the_slow_critic():
    agent = make_agent()
    trained = {id(p) for p in agent.trained}
    assert trained == {id(p) for group in agent.optimizer.param_groups for p in group["params"]}
    assert not any(id(p) in trained for p in agent.behavior.slow_critic.parameters())
    all_trainable = [p for p in agent.parameters() if p.requires_grad]
    assert len(all_trainable) == len(agent.trained)


def test_update_feeds_stored_previous_action_and_context_latent(monkeypatch):
    agent = make_agent()
    replay = random_replay(agent, encode_steps=True)
    sample = replay.sample(B, T)
    seen = {}
    original = agent.world_model.loss

    def capture(batch, stoch, deter):
        seen.update(batch=batch, stoch=stoch, deter=deter)
        return original(batch, stoch, deter)

    monkeypatch.setattr(agent.world_model, "loss", capture)
    agent.update(sample)
    batch = seen["batch"]
    assert batch["image"].shape == (B, T, 64, 64, 3)
    assert torch.equal(batch["image"], sample["image"][:, 1:])  # data = positions 1..T
    assert torch.equal(batch["reward"], sample["reward"][:, 1:])
    data_step = batch["action"][..., 0]  # stored step index of each data position
    assert torch.equal(batch["prev_action"][..., 0], data_step - 1), "o_t goes with the stored a_{t−1}"
    assert torch.equal(batch["prev_action"][:, 1:], batch["action"][:, :-1])
    torch.testing.assert_close(seen["stoch"], sample["stoch"][:, 0])  # position 0 = context latent
    torch.testing.assert_close(seen["deter"], sample["deter"][:, 0])


def test_nan_reward_skips_the_step():
    agent = make_agent()
    replay = random_replay(agent)
    sample = replay.sample(B, T)
    sample["reward"] = sample["reward"].clone()
    sample["reward"][1, 3] = float("nan")  # a data position (position 0 is context only)
    before = snapshot(agent)
    metrics = agent.update(sample).floats()
    assert int(agent.skipped) == 1 and int(agent.updates) == 0
    assert metrics["opt/finite"] == 0.0
    assert all(torch.equal(b, p) for b, p in zip(before, agent.trained)), "weights unchanged"
    assert not agent.optimizer.state_dict()["state"], "no optimiser state, as before the first step"
    assert all(float(s["step"]) == 0 and not s["exp_avg"].any() and not s["exp_avg_sq"].any()
               for s in agent.optimizer.state.values())  # held on the device at t = 0, m = v = 0
    assert all(p.grad is None for p in agent.trained)
    # a clean batch afterwards trains normally
    agent.update(replay.sample(B, T))
    assert int(agent.updates) == 1 and int(agent.skipped) == 1


def test_nan_gradient_skips_the_step():
    agent = make_agent()
    replay = random_replay(agent)
    before = snapshot(agent)
    weight = agent.behavior.actor.net[0][0].weight
    handle = weight.register_hook(lambda grad: torch.full_like(grad, float("nan")))
    metrics = agent.update(replay.sample(B, T)).floats()
    handle.remove()
    assert int(agent.skipped) == 1 and int(agent.updates) == 0 and metrics["opt/finite"] == 0.0
    assert all(torch.equal(b, p) for b, p in zip(before, agent.trained))


@pytest.mark.parametrize("rep_loss", ["r2", "dreamerpro"])
def test_a_skipped_update_keeps_the_weights_and_optimiser_and_moves_only_what_precedes_the_losses(rep_loss):
    """After two clean updates, an update with a NaN reward skips its LaProp step: the weights, the
    optimiser's state and the update count stay; ``skipped`` counts it. What the official code moves
    before the losses moves as in any update: the slow critic by one mix towards the (unchanged)
    critic, the return scale's EMAs, DreamerPro's prototypes, EMA targets and their count."""
    torch.manual_seed(0)
    agent = Agent(OBS, A, model={**DEBUG, "representation": representation_term(rep_loss)})
    replay = random_replay(agent)
    agent.update(replay.sample(B, T))
    agent.update(replay.sample(B, T))  # DreamerPro's EMA: m = 1 at the first update, 0.05 after
    before = {name: value.clone() for name, value in agent.state_dict().items()}
    clone = lambda value: value.clone() if torch.is_tensor(value) else value  # noqa: E731
    optimizer_before = {key: {k: clone(v) for k, v in state.items()} for key, state in agent.optimizer.state.items()}
    sample = replay.sample(B, T)
    sample["reward"] = sample["reward"].clone()
    sample["reward"][0, 2] = float("nan")
    result = agent.update(sample)
    assert result.floats()["opt/finite"] == 0.0 and not bool(result.finite)
    after = agent.state_dict()
    changed = {name for name in before if not torch.equal(before[name], after[name])}
    moving = ("skipped", "behavior.slow_critic.", "behavior.ret_norm.", "world_model.dreamerpro.prototypes",
              "world_model.dreamerpro.ema_")
    assert "skipped" in changed and all(name.startswith(moving) for name in changed), sorted(changed)
    assert int(agent.updates) == 2 and int(agent.skipped) == 1
    for name, critic in agent.behavior.critic.named_parameters():  # one mix, θ' ← θ' + 0.02 (θ − θ')
        assert torch.equal(after[f"behavior.slow_critic.{name}"],
                           before[f"behavior.slow_critic.{name}"].lerp(critic.detach(), 0.02)), name
    if rep_loss == "dreamerpro":
        assert any("ema_encoder" in name for name in changed) and int(after["world_model.dreamerpro.ema_updates"]) == 3
    assert all(torch.equal(torch.as_tensor(value), torch.as_tensor(agent.optimizer.state[key][k]))
               for key, state in optimizer_before.items() for k, value in state.items())
    assert torch.equal(result.stoch, sample["stoch"][:, 1:]) and torch.equal(result.deter, sample["deter"][:, 1:])


def act_inputs(agent, num=3, seed=2):
    gen = torch.Generator().manual_seed(seed)
    obs = {"image": torch.randint(0, 256, (num, 64, 64, 3), dtype=torch.uint8, generator=gen),
           "is_first": torch.tensor([True] * num)}
    return obs, agent.initial_state(num)


@pytest.mark.parametrize("form", ["plain", "fast"])
def test_the_optimiser_steps_at_the_warm_up_rate_of_the_completed_updates(form):
    """η_k = lr · min(1, (k + 1)/warmup) reaches LaProp: the first step moves every weight with a
    gradient by exactly η_0 (LaProp's first step is η · sign(g), bias-corrected, ε ≈ 0), and
    ``opt/lr`` is η_k of the completed updates k, a skipped update taking no k."""
    import fast
    lr, warmup = 1e-3, 3
    agent = make_agent(lr=lr, warmup=warmup)
    replay = random_replay(agent)
    with fast.applied_to(agent, form == "fast"):
        before = snapshot(agent)
        assert agent.update(replay.sample(B, T)).floats()["opt/lr"] == pytest.approx(lr / warmup, rel=1e-12)
        moved = [(after - first).abs() for first, after in zip(before, snapshot(agent))]
        steps = torch.cat([step[step > 0] for step in moved])
        assert steps.numel() > 0.5 * sum(step.numel() for step in moved)  # most weights get a gradient
        torch.testing.assert_close(steps, torch.full_like(steps, lr / warmup), rtol=1e-4, atol=0)
        bad = replay.sample(B, T)
        bad["reward"][0, 2] = float("nan")
        rates = [agent.update(replay.sample(B, T)).floats()["opt/lr"],
                 agent.update(bad).floats()["opt/lr"],  # skipped: k stays 2
                 agent.update(replay.sample(B, T)).floats()["opt/lr"],
                 agent.update(replay.sample(B, T)).floats()["opt/lr"]]
    assert rates == pytest.approx([2 * lr / warmup, lr, lr, lr], rel=1e-12)
    assert int(agent.updates) == 4 and int(agent.skipped) == 1


def test_act_shapes_and_greedy_mode():
    agent = make_agent()
    obs, state = act_inputs(agent)
    stoch0, deter0, prev0 = state
    assert stoch0.shape == (3, 8, 4) and deter0.shape == (3, 64) and prev0.shape == (3, A)
    assert not stoch0.any() and not deter0.any() and not prev0.any()
    action, (stoch, deter, prev_action) = agent.act(obs, state, explore=True)
    assert action.shape == (3, A) and stoch.shape == (3, 8, 4) and deter.shape == (3, 64)
    assert torch.equal(prev_action, action)
    torch.testing.assert_close(stoch.sum(-1), torch.ones(3, 8))

    torch.manual_seed(5)
    greedy, (stoch, deter, _) = agent.act(obs, state, explore=False)
    with torch.no_grad():
        feat = agent.world_model.rssm.feature(stoch, deter)
        mode = torch.tanh(agent.behavior.actor(feat)[..., :A])
    torch.testing.assert_close(greedy, mode)  # the mode, not a sample
    torch.manual_seed(5)
    again, _ = agent.act(obs, state, explore=False)
    assert torch.equal(greedy, again)  # deterministic given the latent noise
    torch.manual_seed(5)
    sampled, _ = agent.act(obs, state, explore=True)
    assert not torch.allclose(sampled, greedy)


def test_act_discrete_gives_one_hot_actions():
    torch.manual_seed(0)
    agent = Agent(OBS, A, discrete=True, model=DEBUG)
    obs, state = act_inputs(agent)
    action, _ = agent.act(obs, state, explore=True)
    torch.testing.assert_close(action.sum(-1), torch.ones(3))
    greedy, new_state = agent.act(obs, state, explore=False)
    assert ((greedy == 0) | (greedy == 1)).all() and (greedy.sum(-1) == 1).all()
    # Greedy evaluation is the argmax of the actor's logits on the new posterior's features.
    stoch, deter, _ = new_state
    logits = agent.behavior.actor(agent.world_model.rssm.feature(stoch, deter))
    torch.testing.assert_close(greedy.argmax(-1), logits.argmax(-1))
    torch.testing.assert_close(new_state[2], greedy)  # the action is the next step's prev_action


def test_smoke_update_under_bf16_autocast():
    agent = make_agent(amp=True)
    replay = random_replay(agent)
    result = agent.update(replay.sample(B, T))
    metrics, stoch, deter = result.floats(), result.stoch, result.deter
    assert metrics["opt/finite"] == 1.0 and int(agent.updates) == 1
    assert all(p.dtype == torch.float32 for p in agent.parameters())


# ------------------------------------------------------------------------------ baselines
def test_parameter_counts_of_the_baselines_equal_the_official_ones():
    """Dreamer-InfoNCE has R2-Dreamer's projector and count; DreamerPro trains its prototypes and
    two small projections instead (its EMA encoder and projection are not trained, not counted)."""
    obs = {"image": ((64, 64, 3), torch.uint8)}
    with torch.device("meta"):
        infonce = Agent(obs_space=obs, action_dim=6, model={"representation": representation_term("infonce")}).parameter_counts()
        dreamerpro = Agent(obs_space=obs, action_dim=6,
                           model={"representation": representation_term("dreamerpro")})
    assert infonce["total"] == 11_843_595 and infonce["projector"] == 2_621_440
    counts = dreamerpro.parameter_counts()
    assert counts["total"] == 9_416_907 and "projector" not in counts
    assert counts["dreamerpro"] == 2500 * 32 + (1024 * 32 + 32) + (2560 * 32 + 32)
    assert sum(p.numel() for p in dreamerpro.trained) == 9_416_907  # what the optimiser steps


@pytest.mark.parametrize("rep_loss", ["dreamer", "infonce", "dreamerpro"])
def test_baseline_agents_update_with_their_own_loss_terms(rep_loss):
    torch.manual_seed(0)
    agent = Agent(OBS, A, model={**DEBUG, "representation": representation_term(rep_loss)})
    replay = random_replay(agent)
    sample = replay.sample(B, T)
    before = snapshot(agent)
    prototypes = agent.world_model.dreamerpro.prototypes.detach().clone() if rep_loss == "dreamerpro" else None
    metrics = agent.update(sample).floats()
    expected = {"dreamer": {"image"}, "infonce": {"infonce"}, "dreamerpro": {"swav", "temp", "norm"}}[rep_loss]
    assert expected <= set(agent.scales) and "r2" not in agent.scales
    assert all(math.isfinite(metrics[f"loss/{name}"]) for name in agent.scales)
    assert metrics["opt/finite"] == 1.0
    assert any(not torch.equal(b, p) for b, p in zip(before, agent.trained))
    if rep_loss == "dreamerpro":  # frozen prototypes: only the renormalisation before the losses
        head = agent.world_model.dreamerpro
        torch.testing.assert_close(head.prototypes, F.normalize(prototypes, dim=-1), rtol=0, atol=1e-7)
        assert int(head.ema_updates) == 1
        ema = {id(p) for p in head.ema_encoder.parameters()} | {id(p) for p in head.ema_obs_proj.parameters()}
        assert not ema & {id(p) for p in agent.trained}
        for ema_p, online_p in zip(head.ema_encoder.parameters(), agent.world_model.encoder.parameters()):
            assert not torch.equal(ema_p, online_p)  # copied before the step, then the encoder moved


def test_augment_shift_trains_on_one_integer_shift_per_sequence():
    from baselines.augment import translate
    agent = make_agent(transform=batch_transform("shift"))
    sample = random_replay(agent).sample(B, T)
    torch.manual_seed(5)
    batch, _, _ = agent.split_sample(sample)
    images = sample["image"][:, 1:]
    for b in range(B):
        shifts = [(dy, dx) for dy in range(-3, 4) for dx in range(-3, 4)
                  if torch.equal(translate(images[b:b + 1], torch.tensor([[dy, dx]]))[0], batch["image"][b])]
        assert shifts, f"sequence {b} is not one shift of its images"
    assert not torch.equal(batch["image"], images)  # 7×7 shifts: B sequences all unshifted is ~1e-7
    plain, _, _ = make_agent().split_sample(sample)
    assert torch.equal(plain["image"], images)
