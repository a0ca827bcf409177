"""bench.py: a smoke test at the debug size (a benchmark is not a timed test)."""

import json

import pytest
import torch

import bench


def test_bench_smoke_prints_and_writes_every_field(tmp_path, capsys):
    out = tmp_path / "bench.json"
    result = bench.main(["--size", "debug", "--reps", "1", "--warmup", "1", "--batch-size", "4",
                         "--batch-length", "8", "--env-tasks", "synthetic_dot", "--env-counts", "1",
                         "--env-steps", "20", "--json", str(out)])
    printed = capsys.readouterr().out
    for name in ("r2/fp32", "dreamer/fp32", "r2/bf16", "dreamer/bf16"):
        row = result["updates"][name]
        assert row["median_s"] > 0 and row["min_s"] <= row["median_s"]
        assert row["gflop"] > 0 and row["achieved_gflops"] > 0
        assert name in printed
    # The decoder baseline does more work than R2 at the same size.
    assert result["updates"]["dreamer/fp32"]["gflop"] > result["updates"]["r2/fp32"]["gflop"]
    assert "faster than the decoder baseline (fp32)" in printed
    assert result["matmul_peak_gflops"]["fp32"] > 0
    assert result["collection"]["synthetic_dot/envs1_frames_per_s"] > 0
    assert result["collection"]["synthetic_dot/envs1_vs_bare"] > 0
    assert set(result["info"]["matmul_peak_before_after"]) == {"fp32", "bf16"}
    assert json.loads(out.read_text())["updates"].keys() == result["updates"].keys()


@pytest.mark.parametrize("argv, message", [
    (["--env-tasks", "walker_wlak"], "walker_wlak"),
    (["--device", "cuda"], "no GPU is visible"),
])
def test_bench_bad_input_is_one_error_line_before_any_work(argv, message, capsys, monkeypatch):
    if "cuda" in argv and torch.cuda.is_available():
        pytest.skip("the premise is a machine without a GPU")
    monkeypatch.setattr(bench, "matmul_peak", lambda *a, **k: pytest.fail("started measuring"))
    with pytest.raises(SystemExit) as exit_info:
        bench.main(["--size", "debug", *argv])
    assert exit_info.value.code == 2
    error_lines = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
    assert len(error_lines) == 1 and message in error_lines[0]
