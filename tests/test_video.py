"""tools/video.py: one greedy episode of a tiny real run's checkpoint, the view beside the render."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from test_saliency import folder_digest, tiny_run

ROOT = Path(__file__).resolve().parents[1]


def tool(*args):
    return subprocess.run([sys.executable, "tools/video.py", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)


@pytest.mark.slow
def test_video_of_a_tiny_run(tmp_path):
    run = tiny_run(tmp_path / "run")
    before = folder_digest(run)
    out, stills = tmp_path / "episode.gif", tmp_path / "stills.png"
    result = tool(run, "--out", out, "--size", "128", "--stills", stills, "--count", "3")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "greedy episode (env seed 0): return" in result.stdout and stills.stat().st_size > 0
    import imageio.v2 as imageio
    frames = np.stack(list(imageio.mimread(out, memtest=False)))[..., :3]
    # synthetic_dot: 50 agent steps; the 64×64 view drawn 2× (128 px), a 4 px bar, the 128 px render.
    assert frames.shape == (50, 128, 128 + 4 + 128, 3)
    view, bar, render = frames[:, :, :128], frames[:, :, 128:132], frames[:, :, 132:]
    assert (bar == 255).all()
    assert np.array_equal(view, view[:, ::2, ::2].repeat(2, 1).repeat(2, 2))  # each pixel a 2×2 block
    # The scene drawn larger: the same colours (black, green target, red agent) in the same places.
    assert np.array_equal(view[:, ::2, ::2], render[:, ::2, ::2]) or \
        np.mean(view[:, ::2, ::2] != render[:, ::2, ::2]) < 0.02  # disc edges may round differently
    assert folder_digest(run) == before  # the run folder is only read



def test_bad_input_gives_one_line_errors(tmp_path):
    """Checked before anything is loaded: a folder stands in for a run (config.json, checkpoint.pt)."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    (run / "checkpoint.pt").write_bytes(b"")
    for args, message in (((tmp_path, "--out", tmp_path / "x.mp4"), "not a run folder"),
                          ((run, "--out", tmp_path / "x.avi"), "give a .mp4 or .gif file"),
                          ((run, "--out", run / "x.mp4"), "inside the run folder"),
                          ((run, "--stills", tmp_path / "x.txt"), "--stills"),
                          ((run, "--size", "8"), "--size must be 16 or more")):
        result = tool(*args)
        assert result.returncode == 2 and message in result.stderr and len(result.stderr.splitlines()) == 1, \
            (args, result.stderr)
