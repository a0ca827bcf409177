"""config.Config is the one hyperparameter sheet: the model modules' own defaults equal it, every
field is a --flag whose help shows its default, and build_agent hands every number down."""

import dataclasses
import inspect

import pytest
import torch

import config
import train
from agent import LOSS_SCALES, Agent
import baselines
from baselines.augment import random_shift, shift_batch
from baselines.dreamerpro import DreamerProHead
from distributions import BoundedNormal
from behavior import ActorCritic, ReturnNormalizer
from optim import LaProp, clip_grad_agc_, warmup_lr
from rssm import RSSM
from world_model import WorldModel

CFG = config.Config()


def defaults(function) -> dict:
    return {name: p.default for name, p in inspect.signature(function).parameters.items()
            if p.default is not inspect.Parameter.empty}


def test_module_defaults_equal_the_config():
    world_model = defaults(WorldModel.__init__)
    for name in ("unimix", "free_nats", "r2_lambda", "bins", *config.MODEL_FIELDS):
        assert world_model[name] == getattr(CFG, name), name
    # The default representation term is R2's own (rep_loss "r2"), the default batch is unaugmented.
    assert world_model["representation"] is None and baselines.representation_term(CFG) is None
    assert CFG.rep_loss == "r2" and CFG.augment == "none" and baselines.batch_transform(CFG) is None
    rssm = defaults(RSSM.__init__)
    for name in ("deter", "hidden", "stoch", "classes", "blocks", "unimix"):
        assert rssm[name] == getattr(CFG, name), name
    behavior = defaults(ActorCritic.__init__)
    assert behavior["gamma"] == pytest.approx(1 - 1 / CFG.discount_horizon, rel=1e-15)
    pairs = {"horizon": "horizon", "lam": "return_lambda", "entropy": "entropy",
             "slow_fraction": "slow_critic_fraction", "slow_every": "slow_critic_every", "unimix": "unimix",
             "bins": "bins", "ret_decay": "return_decay", "ret_low": "return_low", "ret_high": "return_high",
             "units": "units", "actor_layers": "actor_layers", "critic_layers": "critic_layers",
             "min_std": "min_std", "max_std": "max_std"}
    for module_name, config_name in pairs.items():
        assert behavior[module_name] == getattr(CFG, config_name), module_name
    assert defaults(ReturnNormalizer.__init__) == {"decay": CFG.return_decay, "low": CFG.return_low,
                                                   "high": CFG.return_high}
    optimizer = defaults(LaProp.__init__)
    assert (optimizer["lr"], tuple(optimizer["betas"]), optimizer["eps"]) == (CFG.lr, (CFG.beta1, CFG.beta2), CFG.eps)
    assert defaults(clip_grad_agc_) == {"clip": CFG.agc, "pmin": CFG.agc_pmin}
    assert defaults(warmup_lr) == {"lr": CFG.lr, "warmup": CFG.warmup}
    agent = defaults(Agent.__init__)
    assert (agent["lr"], tuple(agent["betas"]), agent["eps"], agent["agc"], agent["agc_pmin"], agent["warmup"]) == \
        (CFG.lr, (CFG.beta1, CFG.beta2), CFG.eps, CFG.agc, CFG.agc_pmin, CFG.warmup)
    assert agent["transform"] is None
    assert defaults(random_shift)["pad"] == CFG.shift_pad
    assert defaults(BoundedNormal.__init__) == {"min_std": CFG.min_std, "max_std": CFG.max_std}
    pro = defaults(DreamerProHead.__init__)
    assert (pro["num_prototypes"], pro["proto_dim"], pro["temperature"], pro["sinkhorn_eps"], pro["sinkhorn_iters"],
            pro["ema_fraction"], pro["freeze_prototypes"], pro["shift"]) == \
        (CFG.pro_prototypes, CFG.pro_dim, CFG.pro_temperature, CFG.pro_sinkhorn_eps, CFG.pro_sinkhorn_iters,
         CFG.pro_ema, CFG.pro_freeze, CFG.shift_pad)
    assert LOSS_SCALES == {name: getattr(CFG, f"scale_{name}") for name in LOSS_SCALES}
    assert config.SIZES[CFG.size] == {name: getattr(CFG, name) for name in config.MODEL_FIELDS}


def test_every_field_is_a_flag_whose_help_shows_its_default(capsys):
    with pytest.raises(SystemExit):
        config.parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for item in dataclasses.fields(config.Config):
        flag = "--" + item.name.replace("_", "-")
        assert flag in text, flag
        explained = "default" in item.metadata["help"]  # e.g. --amp, --logdir: the help says it in words
        if item.name not in config.MODEL_FIELDS and item.default is not False and not explained:
            assert f"(default {item.default})" in text, item.name
    cfg = config.parse_args(["--scale-r2", "0.1", "--discount-horizon", "100", "--no-fast", "--beta1", "0.5"])
    assert (cfg.scale_r2, cfg.discount_horizon, cfg.fast, cfg.beta1) == (0.1, 100.0, False, 0.5)


def test_build_agent_hands_every_number_to_the_modules():
    """Non-default values of the sheet reach the modules (an ablation is one flag away)."""
    cfg = config.Config(size="debug", **config.SIZES["debug"], unimix=0.02, free_nats=0.5, r2_lambda=1e-3,
                       scale_r2=0.1, scale_repval=0.2, horizon=7, discount_horizon=100.0, return_lambda=0.9,
                       entropy=1e-3, slow_critic_fraction=0.05, slow_critic_every=2, return_low=0.1,
                       return_high=0.9, return_decay=0.9, lr=1e-4, beta1=0.8, beta2=0.99, eps=1e-8, agc=0.5,
                       agc_pmin=1e-2, warmup=10, actor_layers=2, critic_layers=1, min_std=0.2, max_std=0.8,
                       shift_pad=2, augment="shift")
    agent = train.build_agent(cfg, {"image": ((64, 64, 3), torch.uint8)}, 3, torch.device("cpu"))
    wm, ac = agent.world_model, agent.behavior
    assert (wm.rssm.unimix, wm.free_nats, wm.r2_lambda) == (0.02, 0.5, 1e-3)
    assert (agent.scales["r2"], agent.scales["repval"]) == (0.1, 0.2)
    assert (ac.horizon, ac.gamma, ac.lam, ac.entropy) == (7, pytest.approx(0.99), 0.9, 1e-3)
    assert (ac.slow_fraction, ac.slow_every, ac.ret_norm.decay, ac.ret_norm.quantiles) == (0.05, 2, 0.9, (0.1, 0.9))
    group = agent.optimizer.param_groups[0]
    assert (group["betas"], group["eps"]) == ((0.8, 0.99), 1e-8)
    assert (agent.lr, agent.agc, agent.agc_pmin, agent.warmup) == (1e-4, 0.5, 1e-2, 10)
    assert (ac.min_std, ac.max_std) == (0.2, 0.8)
    assert agent.transform.func is shift_batch and agent.transform.keywords == {"pad": 2}
    linear = lambda mlp: sum(isinstance(m, torch.nn.Linear) for m in mlp.modules())  # noqa: E731
    assert (linear(ac.actor), linear(ac.critic)) == (2 + 1, 1 + 1)  # hidden layers + the output layer
    pro = train.build_agent(dataclasses.replace(cfg, rep_loss="dreamerpro", pro_prototypes=100, pro_dim=8,
                                                pro_temperature=0.2, pro_sinkhorn_eps=0.1, pro_sinkhorn_iters=2,
                                                pro_ema=0.1, pro_freeze=50),
                            {"image": ((64, 64, 3), torch.uint8)}, 3, torch.device("cpu")).world_model.dreamerpro
    assert tuple(pro.prototypes.shape) == (100, 8)
    assert (pro.temperature, pro.sinkhorn_eps, pro.sinkhorn_iters, pro.ema_fraction, pro.freeze_prototypes,
            pro.shift) == (0.2, 0.1, 2, 0.1, 50, 2)
