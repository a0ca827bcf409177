"""tools/correlation.py: C and its numbers against written-out loops, the replay slices against a
step-by-step posterior loop on a tiny agent, the command's errors, and a tiny real run (slow)."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import distributions
from agent import Agent
from replay import Replay, replay_spec
from tools import _common, _run, correlation

ROOT = Path(__file__).resolve().parent.parent
TINY = dict(deter=16, hidden=8, stoch=4, classes=3, blocks=2, depth=2, units=8)


# ------------------------------------------------------------------------------ the numbers
def naive_correlation(y, e):
    """C_ij = (1/N) Σ_n ŷ_ni ê_nj with the columns standardised by their mean and unbiased std + 1e-8."""
    y, e = np.asarray(y, np.float64), np.asarray(e, np.float64)
    count, size = y.shape

    def standardise(x):
        out = np.empty_like(x)
        for j in range(size):
            mean = sum(x[:, j]) / count
            std = math.sqrt(sum((x[:, j] - mean) ** 2) / (count - 1))
            out[:, j] = (x[:, j] - mean) / (std + 1e-8)
        return out

    ys, es = standardise(y), standardise(e)
    corr = np.zeros((size, size))
    for i in range(size):
        for j in range(size):
            corr[i, j] = sum(ys[n, i] * es[n, j] for n in range(count)) / count
    return corr


def test_summary_matches_written_out_loops():
    generator = torch.Generator().manual_seed(0)
    e = torch.randn(40, 6, generator=generator)
    y = e @ torch.randn(6, 6, generator=generator) + 0.3 * torch.randn(40, 6, generator=generator)
    summary = correlation.correlation_summary(y, e, lambd=0.01)
    corr = naive_correlation(y, e)
    np.testing.assert_allclose(summary["corr"], corr, rtol=1e-5, atol=1e-6)
    diag = [corr[i, i] for i in range(6)]
    off = [corr[i, j] for i in range(6) for j in range(6) if i != j]
    assert summary["diag_mean"] == pytest.approx(sum(diag) / 6, rel=1e-5)
    assert summary["offdiag_sq"] == pytest.approx(sum(c * c for c in off) / 30, rel=1e-5)
    assert summary["loss"] == pytest.approx(sum((1 - d) ** 2 for d in diag) + 0.01 * sum(c * c for c in off), rel=1e-5)
    np.testing.assert_allclose(np.sort(summary["offdiag"]), np.sort(off), atol=1e-6)
    # Spectrum: singular values of the centred y, normalised; effective rank exp(entropy).
    centred = y.double().numpy() - y.double().numpy().mean(0)
    singular = np.linalg.svd(centred, compute_uv=False)
    prob = singular / singular.sum()
    np.testing.assert_allclose(summary["spectrum"], prob, rtol=1e-8)
    assert summary["rank"] == pytest.approx(math.exp(-sum(p * math.log(p) for p in prob)), rel=1e-4)
    assert summary["samples"] == 40


def test_summary_sees_a_perfect_match_and_a_collapse():
    generator = torch.Generator().manual_seed(1)
    e = torch.randn(500, 8, generator=generator)
    match = correlation.correlation_summary(e.clone(), e)
    assert match["diag_mean"] == pytest.approx(499 / 500, abs=1e-5)  # (N − 1)/N: unbiased std, mean over N
    collapsed = correlation.correlation_summary(torch.randn(500, 1, generator=generator) * torch.ones(1, 8), e)
    assert collapsed["rank"] == pytest.approx(1.0, abs=1e-3) and match["rank"] > 7.0


# ------------------------------------------------------------------------------ the replay slices
def tiny_agent_and_replay(seed=0):
    torch.manual_seed(seed)
    obs_space = {"image": ((16, 16, 3), np.uint8)}
    agent = Agent(obs_space, 2, model=TINY).eval()
    spec = replay_spec(obs_space, 2, TINY["stoch"], TINY["classes"], TINY["deter"])
    replay = Replay(2 * 30, 2, spec, seed=seed)
    generator = torch.Generator().manual_seed(seed + 1)
    for step in range(30):
        replay.add({
            "image": torch.randint(0, 256, (2, 16, 16, 3), generator=generator, dtype=torch.uint8),
            "action": torch.rand(2, 2, generator=generator) * 2 - 1,
            "reward": torch.rand(2, generator=generator), "is_first": torch.tensor([step % 11 == 0, step % 7 == 3]),
            "is_last": torch.zeros(2, dtype=torch.bool), "is_terminal": torch.zeros(2, dtype=torch.bool),
            "stoch": torch.nn.functional.one_hot(torch.randint(0, 3, (2, 4), generator=generator), 3).float(),
            "deter": torch.randn(2, TINY["deter"], generator=generator)})
    return agent, replay


def test_projections_follow_the_training_slices_step_by_step(monkeypatch):
    # The posterior's mode instead of its sample, so that both sides are deterministic.
    monkeypatch.setattr(distributions.OneHotCategorical, "sample", distributions.OneHotCategorical.mode)
    agent, replay = tiny_agent_and_replay()
    rng_state = replay.rng.bit_generator.state
    y, e = correlation.replay_projections(agent, replay, batches=2, batch_size=3, length=5)
    assert y.shape == e.shape == (2 * 3 * 5, agent.world_model.encoder.out_features)
    replay.rng.bit_generator.state = rng_state  # the same slices again
    wm = agent.world_model
    expected_y, expected_e = [], []
    with torch.no_grad():
        for _ in range(2):
            sample = replay.sample(3, 5)  # positions 0 … 5; position 0 gives only the context latent
            for b in range(3):
                stoch, deter = sample["stoch"][b, 0][None], sample["deter"][b, 0][None]
                for t in range(1, 6):
                    embed = wm.encoder({"image": sample["image"][b, t][None]})
                    prev_action = sample["action"][b, t - 1][None]  # a_{t−1} goes with o_t
                    stoch, deter, _ = wm.rssm.obs_step(stoch, deter, prev_action, embed, sample["is_first"][b, t][None])
                    expected_y.append(wm.projector(wm.rssm.feature(stoch, deter))[0])
                    expected_e.append(embed[0])
    torch.testing.assert_close(e, torch.stack(expected_e), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(y, torch.stack(expected_y), rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------------------ the command
def run_main(argv, capsys):
    code = _common.run_tool(correlation.main, argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def write_config(folder, checkpoint=b"", **config):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps({"task": "synthetic_dot", **config}))
    if checkpoint is not None:
        (folder / "checkpoint.pt").write_bytes(checkpoint)
    return str(folder)


def test_errors_are_one_line_and_exit_code_2(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    cases = [
        ([str(tmp_path / "missing")], "no such folder"),
        ([str(tmp_path / "empty")], "not a run folder (no config.json"),
        ([write_config(tmp_path / "nockpt", None, rep_loss="r2")], "no checkpoint.pt"),
        ([write_config(tmp_path / "decoder", rep_loss="dreamer")], "--rep-loss dreamer run has no projector P"),
        ([write_config(tmp_path / "pro", rep_loss="dreamerpro")], "--rep-loss dreamerpro run has no projector P"),
        ([write_config(tmp_path / "broken", b"junk", rep_loss="r2"), "--out", str(tmp_path / "c.png")],
         "not a readable checkpoint"),
        ([str(tmp_path / "broken"), "--out", str(tmp_path / "broken" / "c.png")], "inside the run folder"),
        ([str(tmp_path / "broken"), "--out", str(tmp_path / "c.txt")], "give a .png"),
        ([str(tmp_path / "broken"), "--batches", "0"], "--batches must be a positive integer"),
    ]
    for argv, message in cases:
        code, out, err = run_main(argv, capsys)
        assert code == 2, (argv, err)
        assert err.startswith("error: ") and err.count("\n") == 1 and message in err, (argv, err)
    assert not (tmp_path / "c.png").exists()


def test_unknown_config_keys_are_dropped_with_a_warning(tmp_path, capsys):
    write_config(tmp_path / "old", None, rep_loss="r2", obs="pixels", retired_setting=3)
    cfg = _run.read_config(tmp_path / "old")
    assert cfg.task == "synthetic_dot" and cfg.compile is False and cfg.amp is False and cfg.device == "cpu"
    assert "retired_setting" in capsys.readouterr().err


def test_help_smoke():
    result = subprocess.run([sys.executable, "tools/correlation.py", "--help"], cwd=ROOT, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0 and "--batches" in result.stdout


# ------------------------------------------------------------------------------ a tiny real run
@pytest.mark.slow
def test_tiny_real_run(tmp_path):
    from test_saliency import folder_digest, tiny_run

    run = tiny_run(tmp_path / "r2")
    before = folder_digest(run)
    out = tmp_path / "corr.png"
    result = subprocess.run([sys.executable, "tools/correlation.py", str(run), "--out", str(out), "--batches", "3"],
                            cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert result.returncode == 0, result.stderr[-2000:]
    printed = {line.split()[0] + " " + line.split()[1]: line.split()[2] for line in result.stdout.splitlines()[1:5]}
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert folder_digest(run) == before, "the tool changed the run folder"
    # The printed numbers are those of the same slices recomputed here (seed 0, as the tool's default).
    loaded = _run.load_run(run)
    replay = _run.load_replay(loaded, 100_000, seed=0)
    torch.manual_seed(0)
    y, e = correlation.replay_projections(loaded.agent, replay, 3, loaded.cfg.batch_size, loaded.cfg.batch_length)
    summary = correlation.correlation_summary(y, e)
    assert float(printed["diag mean"]) == pytest.approx(summary["diag_mean"], abs=1e-4)
    assert float(printed["off-diag mean²"]) == pytest.approx(summary["offdiag_sq"], rel=1e-3)
    assert float(printed["effective rank"]) == pytest.approx(summary["rank"], abs=0.1)
    # The newest steps only: the last rows of the full ring.
    newest = _run.load_replay(loaded, 20, seed=0)
    full = _run.load_replay(loaded, 0, seed=0)
    assert newest.size == 20 and full.size > 20
    order = lambda r: (torch.arange(r.size) + r.pos - r.size) % r.length  # noqa: E731  oldest → newest slots
    torch.testing.assert_close(newest.data["image"][order(newest)], full.data["image"][order(full)][-20:])
    torch.testing.assert_close(newest.data["deter"][order(newest)], full.data["deter"][order(full)][-20:])
