"""The CUDA defaults on the CPU: torch.compile (infra/compile.py) and bf16 autocast.

torch.compile and bf16 autocast both run on the CPU, so the path a GPU run takes by default is
checked here before any GPU: the compiled agent's losses equal eager's for three updates (acting
included), and bf16 updates stay finite and close to float32.
"""

import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from agent import Agent
from infra.compile import compile_agent
from test_agent import DEBUG, OBS, A, B, T, random_replay

ROOT = Path(__file__).resolve().parents[1]
LOSSES = ("loss/total", "loss/dyn", "loss/rep", "loss/r2", "loss/reward", "loss/cont", "loss/policy",
          "loss/value", "loss/repval")


def twin_agents(**kwargs):
    torch.manual_seed(0)
    eager = Agent(OBS, A, model=DEBUG, **kwargs)
    other = Agent(OBS, A, model=DEBUG, **kwargs)
    other.load_state_dict(eager.state_dict())
    return eager, other


def run_updates(agent, samples):
    out = []
    for index, sample in enumerate(samples):
        torch.manual_seed(100 + index)  # the same Gumbel and action noise for both agents
        metrics = agent.update(sample).floats()
        out.append(metrics)
    return out


@pytest.mark.slow  # compiling the update takes minutes on a CPU; torch.compile is on by default only on CUDA
def test_compiled_agent_matches_eager_for_three_updates_and_acting(monkeypatch):
    """Losses of three updates within 1e-3 relative (fused kernels reorder float32 sums: the
    first update agrees to ~1e-6, and the weights the next updates start from differ by the
    optimiser steps of those roundings), greedy actions to 1e-4; no graph falls back to eager."""
    import torch._dynamo
    import torch._inductor.config
    monkeypatch.setattr(torch._inductor.config, "fallback_random", True)  # eager's random streams
    torch._dynamo.reset()
    eager, compiled = twin_agents()
    compile_agent(compiled)
    replay = random_replay(eager)
    gen_samples = [replay.sample(B, T) for _ in range(3)]
    expected = run_updates(eager, gen_samples)
    got = run_updates(compiled, gen_samples)
    for step, (want, have) in enumerate(zip(expected, got)):
        for name in LOSSES:
            assert have[name] == pytest.approx(want[name], rel=1e-3, abs=1e-5), (step, name)
    obs = {key: value[:, 1] for key, value in gen_samples[0].items() if key in ("image", "is_first")}
    torch.manual_seed(7)  # the posterior sample draws noise: the same for both
    action_eager, _ = eager.act(obs, eager.initial_state(B), explore=False)
    torch.manual_seed(7)
    action_compiled, _ = compiled.act(obs, compiled.initial_state(B), explore=False)
    torch.testing.assert_close(action_compiled, action_eager, rtol=1e-4, atol=1e-4)
    counters = torch._dynamo.utils.counters
    assert not counters["frames"].get("recompile_limit_hit"), "a compiled piece fell back to eager"
    assert sum(counters["stats"].values()) > 0  # something was compiled at all


def test_bf16_autocast_update_is_finite_and_close_to_float32():
    """One update under bf16 autocast (the CUDA default) against the same update in float32:
    every loss finite, the world-model and critic losses within 5 % (bf16 keeps 8 bits of
    mantissa: ~0.4 % per rounding, compounded over the recurrent steps), R2 to 1 % (it is
    computed in float32 from bf16 inputs)."""
    fp32, bf16 = twin_agents(amp=False)
    bf16.amp = True
    sample = random_replay(fp32).sample(B, T)
    want, have = run_updates(fp32, [sample])[0], run_updates(bf16, [sample])[0]
    assert have["opt/finite"] == 1.0 and all(math.isfinite(have[name]) for name in LOSSES)
    for name in ("loss/dyn", "loss/rep", "loss/reward", "loss/cont", "loss/value", "loss/repval"):
        assert have[name] == pytest.approx(want[name], rel=5e-2), name
    assert have["loss/r2"] == pytest.approx(want["loss/r2"], rel=1e-2)


@pytest.mark.slow
def test_dry_run_with_compile_prints_the_eager_first_update_loss():
    """``train.py --dry-run --size debug --device cpu --compile`` runs (it crashed in the first
    update before the compiled pieces got static shapes) and prints eager's first loss."""
    losses = []
    for flag in ("--no-compile", "--compile"):
        done = subprocess.run([sys.executable, "train.py", "--task", "synthetic_dot", "--dry-run", "--size", "debug",
                               "--device", "cpu", flag], cwd=ROOT, capture_output=True, text=True, timeout=900)
        assert done.returncode == 0, done.stderr[-2000:]
        losses.append(float(re.search(r"loss (-?[\d.]+)", done.stderr).group(1)))
    assert losses[1] == pytest.approx(losses[0], rel=1e-3)
