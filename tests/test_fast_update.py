"""One whole update in float64 gives the same losses, gradients and new weights with the fast forms
(``fast.apply(agent)``, training's default) and with the plain forms the code defines (``--no-fast``)."""

import pytest
import torch

import agent as agent_module
import fast
import fast.update as fast_update_module
from agent import Agent
from baselines import representation_term
from test_agent import DEBUG, OBS, A, B, T, random_replay


@pytest.mark.parametrize("rep_loss, extra", [("r2", {}), ("dreamer", {}),
                                              ("dreamerpro", {"shift_pad": 0, "pro_freeze": 0}),
                                              ("dreamerpro", {"shift_pad": 3, "pro_freeze": 0})],
                         ids=["r2", "dreamer", "dreamerpro-noaug", "dreamerpro"])
def test_fast_and_plain_updates_agree_in_float64(rep_loss, extra, monkeypatch):
    """(DreamerPro without augmentation, shift 0: its views' embeddings and targets are the clean
    pass's, fast/dreamerpro.py; the prototypes unfrozen so that their gradient is compared too.)"""
    torch.manual_seed(0)
    term = representation_term({"rep_loss": rep_loss, **extra})
    agents = [Agent(OBS, A, model={**DEBUG, "representation": term}).double() for _ in range(2)]
    agents[1].load_state_dict(agents[0].state_dict())
    sample = random_replay(agents[0]).sample(B, T)
    sample = {k: v.double() if v.is_floating_point() else v for k, v in sample.items()}
    grads = []
    real_clip = agent_module.clip_grad_agc_

    def recording_clip(params, *args):
        grads.append([p.grad.clone() for p in params])
        return real_clip(params, *args)

    for module in (agent_module, fast_update_module):  # the plain and the device-side update
        monkeypatch.setattr(module, "clip_grad_agc_", recording_clip)
    results = []
    for agent, flag in zip(agents, (True, False)):
        with fast.applied_to(agent, flag):
            torch.manual_seed(1)  # the same Gumbel and action noise
            result = agent.update(sample)
            results.append((result.floats(), result.stoch, result.deter))
    assert len(grads) == 2  # each update recorded its gradients once
    (fast_metrics, fast_stoch, fast_deter), (plain_metrics, plain_stoch, plain_deter) = results
    for name in fast_metrics:
        if name.startswith("loss/"):
            assert fast_metrics[name] == pytest.approx(plain_metrics[name], rel=1e-9, abs=1e-12), name
    torch.testing.assert_close(fast_deter, plain_deter, rtol=1e-10, atol=1e-12)
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-12)
    assert any(g.abs().sum() > 0 for g in grads[0])
    for a, b in zip(agents[0].trained, agents[1].trained):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-12)
