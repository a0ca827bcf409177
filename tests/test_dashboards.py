"""infra/dashboards.py and infra/logger.py: every metrics.jsonl scalar in the run folder's TensorBoard
event file under its name and step, evaluation videos as GIFs, a resume's purge, W&B offline, and the
one-line answers when a dashboard's package is missing."""

import io
import json
import sys

import numpy as np
import pytest
from PIL import Image
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import train
from infra import cli
from infra.dashboards import gif_bytes
from infra.logger import Logger


def events(logdir) -> EventAccumulator:
    accumulator = EventAccumulator(str(logdir), size_guidance={"scalars": 0, "images": 0})
    accumulator.Reload()
    return accumulator


def jsonl_scalars(logdir) -> dict:
    """{name: [(step, value), ...]} of metrics.jsonl, in file order."""
    scalars = {}
    for line in (logdir / "metrics.jsonl").read_text().splitlines():
        record = json.loads(line)
        step = record.pop("step")
        for name, value in record.items():
            scalars.setdefault(name, []).append((step, value))
    return scalars


def test_a_runs_scalars_are_in_its_tensorboard_file_under_the_same_names_and_steps(tmp_path):
    code = train.cli(["--task", "synthetic_dot", "--size", "debug", "--envs", "1", "--steps", "120",
                      "--eval-every", "60", "--eval-episodes", "1", "--batch-size", "2", "--batch-length", "8",
                      "--train-ratio", "4", "--log-every", "40", "--video-every", "1", "--video-size", "32",
                      "--device", "cpu", "--logdir", str(tmp_path)])
    assert code == 0
    logged, board = jsonl_scalars(tmp_path), events(tmp_path)
    assert {"eval/return", "train/loss/r2", "episode/return"} <= set(logged)
    assert set(board.Tags()["scalars"]) == set(logged)
    for name, points in logged.items():
        written = [(event.step, event.value) for event in board.Scalars(name)]
        assert [step for step, _ in written] == [step for step, _ in points], name
        np.testing.assert_allclose([value for _, value in written], [value for _, value in points], rtol=1e-6)
    # Each video the run wrote (--video-every 1: every evaluation after frame 0's) as an animated GIF.
    videos, files = board.Images("eval/video"), sorted((tmp_path / "videos").glob("*.mp4"))
    assert [image.step for image in videos] == [int(path.stem) for path in files] == [60, 120]
    gif = Image.open(io.BytesIO(videos[-1].encoded_image_string))
    assert gif.format == "GIF" and gif.n_frames > 1 and gif.size == (videos[-1].width, videos[-1].height)


def test_gif_frames_are_the_frames_given():
    frames = np.zeros((3, 8, 10, 3), dtype=np.uint8)
    for index in range(3):
        frames[index, :, index * 3:(index + 1) * 3] = (255, 0, 0)  # a red bar moving right
    gif = Image.open(io.BytesIO(gif_bytes(frames, fps=10)))
    assert (gif.size, gif.n_frames, gif.info["duration"], gif.info["loop"]) == ((10, 8), 3, 100, 0)
    for index in range(3):
        gif.seek(index)
        np.testing.assert_array_equal(np.asarray(gif.convert("RGB")), frames[index])


def test_a_resumed_logger_replaces_the_events_after_its_checkpoint(tmp_path):
    first = Logger(tmp_path, 100)
    for step in (10, 20, 30):
        first.write(step, {"eval/return": float(step)})
    first.close()
    resumed = Logger(tmp_path, 100, start=10)  # the checkpoint was at frame 10
    resumed.write(20, {"eval/return": -1.0})
    resumed.close()
    assert [(event.step, event.value) for event in events(tmp_path).Scalars("eval/return")] == [(10, 10.0), (20, -1.0)]


def test_without_tensorboard_the_run_says_so_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import fails as if not installed
    logger = Logger(tmp_path, 10)
    logger.write(5, {"eval/return": 1.0})
    logger.close()
    notes = [line for line in capsys.readouterr().err.splitlines() if "tensorboard" in line]
    assert notes == ["note: tensorboard is not installed, so only metrics.jsonl is written "
                     "(pip install -r requirements.txt installs it)"]
    assert not list(tmp_path.glob("events.out.tfevents.*")) and (tmp_path / "metrics.jsonl").is_file()


def test_wandb_without_its_package_is_one_line_before_anything_starts(monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)
    with pytest.raises(cli.ConfigError, match=r"^--wandb needs the wandb package: pip install -r "
                                              r"requirements-wandb.txt"):
        train.check_config(train.parse_args(["--wandb", "r2dreamer"]))
    train.check_config(train.parse_args([]))  # without --wandb nothing asks for it


def test_wandb_offline_mirrors_the_scalars_and_keeps_its_run_id_across_a_resume(tmp_path, monkeypatch):
    pytest.importorskip("wandb")  # requirements-wandb.txt, an optional extra
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    logger = Logger(tmp_path, 100, wandb_project="r2dreamer-test", config={"task": "synthetic_dot"})
    logger.write(10, {"eval/return_marker_metric": 1.5})
    logger.video("eval/video", np.zeros((4, 8, 8, 3), dtype=np.uint8), 10)
    logger.close()
    run_id = (tmp_path / "wandb_id").read_text().strip()
    (record,) = tmp_path.glob(f"wandb/offline-run-*-{run_id}/run-{run_id}.wandb")
    assert b"eval/return_marker_metric" in record.read_bytes()
    resumed = Logger(tmp_path, 100, start=10, wandb_project="r2dreamer-test")
    assert resumed.dashboards[-1].run.id == run_id  # the resumed run continues the same W&B run
    resumed.close()
    assert (tmp_path / "wandb_id").read_text().strip() == run_id
