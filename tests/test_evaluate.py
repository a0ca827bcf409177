"""tools/evaluate.py: a tiny real run's checkpoint evaluated again on more episodes, and bad input."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from test_saliency import folder_digest, tiny_run

ROOT = Path(__file__).resolve().parents[1]


def tool(*args):
    return subprocess.run([sys.executable, "tools/evaluate.py", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)


@pytest.mark.slow
def test_evaluate_a_tiny_run_on_more_episodes(tmp_path):
    run = tiny_run(tmp_path / "run")
    before = folder_digest(run)
    out = tmp_path / "eval.json"
    result = tool(run, "--episodes", "6", "--envs", "2", "--json", out)
    assert result.returncode == 0, result.stderr[-2000:]
    (row,) = json.loads(out.read_text())
    assert (row["task"], row["episodes"], row["env_seed"], row["frames"]) == ("synthetic_dot", 6, 1_000_000, 120)
    low, high = row["return_ci95"]
    assert low == pytest.approx(row["return"] - 1.96 * row["return_std"] / math.sqrt(6))
    assert high == pytest.approx(row["return"] + 1.96 * row["return_std"] / math.sqrt(6))
    logged = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert row["logged_return"] == [r for r in logged if "eval/return" in r][-1]["eval/return"]
    assert f"6 greedy episodes (env seed 1000000): return {row['return']:.1f}" in result.stdout
    # Another env seed plays other episodes: the tool reads it.
    again = tool(run, "--episodes", "6", "--envs", "2", "--seed", "7")
    assert again.returncode == 0 and "(env seed 7)" in again.stdout, again.stderr[-2000:]
    assert folder_digest(run) == before  # the run folder is only read
    # --save writes the numbers into the run folder as evaluation.json, and nothing else there.
    saved = tool(run, "--episodes", "6", "--envs", "2", "--save")
    assert saved.returncode == 0, saved.stderr[-2000:]
    assert json.loads((run / "evaluation.json").read_text()) == row
    (run / "evaluation.json").unlink()
    assert folder_digest(run) == before


def test_bad_input_gives_one_line_errors(tmp_path):
    """Checked before anything is loaded: a folder stands in for a run (config.json, checkpoint.pt)."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    (run / "checkpoint.pt").write_bytes(b"")
    for args, message in (((tmp_path,), "not a run folder"),
                          ((tmp_path / "missing",), "no such folder"),
                          ((run, "--episodes", "0"), "--episodes must be a positive integer"),
                          ((run, "--envs", "-1"), "--envs must be a positive integer"),
                          ((run, "--json", tmp_path / "x.txt"), "give a .json file"),
                          ((run, "--json", run / "x.json"), "inside the run folder")):
        result = tool(*args)
        assert result.returncode == 2 and message in result.stderr and len(result.stderr.splitlines()) == 1, \
            (args, result.stderr)
