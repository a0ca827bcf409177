"""tools/gpu_check.py: the projection arithmetic, the no-GPU error, and (slow) the whole --quick check."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import gpu_check  # noqa: E402


def test_projection_of_a_paper_run():
    """1.01M frames at ratio 512, B·T = 16·64, repeat 2: 252,500 updates; 505,000 agent steps of
    collection; 102 evaluations of 10 × 500 steps, written out."""
    p = gpu_check.projection(update_s=0.2, agent_steps_per_s=100.0)
    assert p["updates"] == 252_500
    assert p["updates_h"] == pytest.approx(252_500 * 0.2 / 3600)
    assert p["collection_h"] == pytest.approx(505_000 / 100 / 3600)
    assert p["evaluation_h"] == pytest.approx(102 * 10 * 500 / 100 / 3600)
    assert p["total_h"] == pytest.approx(p["updates_h"] + p["collection_h"] + p["evaluation_h"])


def test_without_a_gpu_it_says_so_in_one_line(tmp_path):
    import torch
    if torch.cuda.is_available():
        pytest.skip("a GPU is visible")
    done = subprocess.run([sys.executable, "tools/gpu_check.py", "--out", str(tmp_path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stderr.strip().startswith("error:") and len(done.stderr.splitlines()) == 1


@pytest.mark.slow
def test_quick_check_runs_every_step_on_the_cpu(tmp_path):
    done = subprocess.run(["bash", "tools/gpu_check.sh", "--quick", "--out", str(tmp_path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=1800)
    report = json.loads((tmp_path / "report.json").read_text())
    assert done.returncode == 0, (tmp_path / "summary.txt").read_text()
    assert report["ok"] and report["steps"]["resume"]["resumed"] and report["steps"]["replay_parity"]["exit_code"] == 0
    assert report["train"]["checkpoint"] and report["train"]["updates"] > 0 and report["train"]["videos"]
    assert {"r2/fp32/fast", "dreamer/fp32/fast"} <= set(report["bench_eager"]["updates"])
    assert report["compile"]["first_update_s"] > 0 and report["projection"]["total_h"] > 0
    assert "a 1.01M-frame run" in (tmp_path / "summary.txt").read_text()
    assert report["update_sync"]["skipped"].startswith("no CUDA")


def test_the_update_sync_step_says_it_needs_cuda_on_a_cpu():
    report = gpu_check.update_without_host("debug", "cpu", (4, 16))
    assert report == {"skipped": "no CUDA: host synchronisations and the CUDA-graph capture need a GPU"}
    text = gpu_check.summary({"device": {"machine": "x86_64", "device": "cpu", "torch": "2"}, "steps": {},
                              "update_sync": report})
    assert "update host syncs and CUDA graph: no CUDA" in text
