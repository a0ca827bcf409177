"""tools/bench.py: a smoke test at the debug size (a benchmark is not a timed test), and its
bad-input errors."""

import json

import pytest
import torch

import fast
from tools import bench


def test_bench_smoke_prints_and_writes_every_field(tmp_path, capsys):
    out = tmp_path / "bench.json"
    threads = torch.get_num_threads()
    result = bench.main(["--size", "debug", "--reps", "1", "--warmup", "1", "--batch-size", "4",
                         "--batch-length", "8", "--env-tasks", "synthetic_dot", "--env-counts", "1",
                         "--env-steps", "20", "--threads", "1", "--json", str(out)])
    assert torch.get_num_threads() == 1 == result["info"]["cpus"]
    torch.set_num_threads(threads)
    printed = capsys.readouterr().out
    names = [f"{rep}/{amp}/{form}" for rep in ("r2", "dreamer") for amp in ("fp32", "bf16") for form in ("fast", "plain")]
    assert sorted(result["updates"]) == sorted(names)
    for name in names:
        row = result["updates"][name]
        assert row["median_s"] > 0 and row["min_s"] <= row["median_s"] and row["cpu_median_s"] > 0
        assert row["gflop"] > 0 and row["achieved_gflops"] > 0
        assert name in printed
    updates = result["updates"]
    # The decoder baseline does more work than R2 at the same size, and its plain form (upsample
    # then conv5) more than its sub-pixel form; R2's forms do the same multiply-adds.
    assert updates["dreamer/fp32/fast"]["gflop"] > updates["r2/fp32/fast"]["gflop"]
    assert updates["dreamer/fp32/plain"]["gflop"] > updates["dreamer/fp32/fast"]["gflop"]
    assert abs(updates["r2/fp32/plain"]["gflop"] - updates["r2/fp32/fast"]["gflop"]) < 1e-6 * updates["r2/fp32/fast"]["gflop"]
    for key in ("fp32, fast", "fp32, plain", "bf16, fast", "bf16, plain"):
        assert f"faster than the decoder baseline ({key})" in printed
    assert "speedup_fast_over_plain/dreamer/fp32" in result
    assert not fast.is_enabled()  # the bench leaves the switch as it found it
    assert result["matmul_peak_gflops"]["fp32"] > 0
    assert result["collection"]["synthetic_dot/envs1_frames_per_s"] > 0
    assert result["collection"]["synthetic_dot/envs1_vs_bare"] > 0
    assert set(result["info"]["matmul_peak_before_after"]) == {"fp32", "bf16"}
    assert json.loads(out.read_text())["updates"].keys() == result["updates"].keys()


@pytest.mark.parametrize("argv, message", [
    (["--env-tasks", "walker_wlak"], "walker_wlak"),
    (["--device", "cuda"], "no GPU is visible"),
    (["--forms", "fast,quick"], "--forms"),
    (["--threads", "-1"], "--threads"),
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
