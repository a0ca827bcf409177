"""tools/plot.py: curves over seeds (runs in progress too), the reference band and final values,
the table, and the command line (bad input, run folders left as they were)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tools import plot

ROOT = Path(__file__).resolve().parent.parent
PLOT = [sys.executable, str(ROOT / "tools" / "plot.py")]


def make_run(folder: Path, task: str, evals: dict, seed: int = 0, obs: str = "pixels", rep_loss: str = "r2",
             key: str = "eval/return", extra: list = (), tail: str = "") -> Path:
    """A run folder as train.py leaves it: config.json and metrics.jsonl ({frame: value} evals)."""
    folder.mkdir(parents=True)
    config = {"task": task, "obs": obs, "seed": seed, "rep_loss": rep_loss, "size": "debug", "steps": 1_010_000}
    (folder / "config.json").write_text(json.dumps(config))
    lines = [json.dumps({"step": frame, key: value, "eval/length": 500.0}) for frame, value in evals.items()]
    lines += [json.dumps(record) for record in extra]
    (folder / "metrics.jsonl").write_text("\n".join(lines) + "\n" + tail)
    return folder


def run_plot(*args):
    return subprocess.run(PLOT + [str(arg) for arg in args], capture_output=True, text=True, cwd=ROOT, timeout=120)


def snapshot(folder: Path) -> dict:
    return {path: (path.read_bytes(), path.stat().st_mtime_ns) for path in sorted(folder.rglob("*")) if path.is_file()}


# ------------------------------------------------------------------------------------ numbers
def test_aggregate_uses_the_seeds_that_have_a_point_at_each_frame():
    curve = plot.aggregate([{0: 1.0, 10: 3.0}, {0: 3.0, 10: 5.0, 20: 7.0}])
    assert curve.frames == [0, 10, 20]
    assert curve.mean == [2.0, 4.0, 7.0]
    assert curve.low == [1.0, 3.0, 7.0]
    assert curve.high == [3.0, 5.0, 7.0]
    assert curve.count == [2, 2, 1]


def test_seed_points_average_records_at_one_frame_and_in_bins():
    records = [{"step": 100, "episode/return": 1.0}, {"step": 100, "episode/return": 3.0},
               {"step": 150, "episode/return": 10.0}, {"step": 250, "other": 1.0},
               {"step": 260, "episode/return": float("nan")}]
    assert plot.seed_points(records, "episode/return") == {100: 2.0, 150: 10.0}
    # bins of 100 frames: [100, 200) holds 1, 3, 10; put at the bin centre
    assert plot.seed_points(records, "episode/return", bin_frames=100) == {150: pytest.approx(14 / 3)}


def test_final_score_is_the_last_50k_frames_mean_over_the_seeds_in_the_window():
    full = {frame: frame / 1000 for frame in range(0, 1_000_001, 10_000)}  # 960..1000 in (950k, 1M]: 980
    short = {frame: 500.0 for frame in range(0, 970_001, 10_000)}  # 960k, 970k in the window: 500
    early = {frame: 1.0 for frame in range(0, 600_001, 10_000)}  # nothing in the window
    final = plot.final_score([full, short, early])
    assert (final.mean, final.low, final.high) == (740.0, 500.0, 980.0)
    assert (final.seeds, final.total, final.last) == (2, 3, 1_000_000)


def test_reference_final_is_the_seeds_weighted_mean_of_the_last_50k_frames(tmp_path):
    table = tmp_path / "reference.csv"
    table.write_text("suite,method,task,frames,mean,min,max,seeds\n"
                     "dmc_vision,dreamerv3,walker_walk,1000000,200,200,200,1\n"
                     "dmc_vision,dreamerv3,walker_walk,940000,0,0,0,10\n"
                     "dmc_vision,dreamerv3,walker_walk,960000,100,50,150,10\n")
    curve = plot.read_reference(table)[("dmc_vision", "dreamerv3", "walker_walk")]
    assert curve.frames == [940000, 960000, 1000000]  # sorted
    assert plot.reference_final(curve) == pytest.approx((100 * 10 + 200) / 11)
    assert plot.reference_window_mean(curve, 950_000) == pytest.approx(0.0)


def test_shipped_reference_table_and_its_attribution():
    references = plot.read_reference()
    assert len({key[2] for key in references if key[:2] == ("dmc_vision", "dreamerv3")}) == 20
    assert len({key[2] for key in references if key[:2] == ("dmc_vision", "drqv2")}) == 20
    assert len({key[2] for key in references if key[:2] == ("dmc_proprio", "dreamerv3")}) == 18
    walker = references[("dmc_vision", "dreamerv3", "walker_walk")]
    assert plot.reference_final(walker) == pytest.approx(959.88, abs=0.01)  # "walker_walk 960" in the README
    assert plot.reference_final(references[("dmc_proprio", "dreamerv3", "walker_walk")]) == pytest.approx(940.8)
    readme = (ROOT / "docs" / "data" / "README.md").read_text()
    for needed in ("danijar/dreamerv3", "MIT", "Copyright (c) 2024 Danijar Hafner", "Permission is hereby granted"):
        assert needed in readme


def test_state_runs_compare_with_proprio_and_pixels_with_vision():
    assert plot.reference_suite("state") == "dmc_proprio"
    assert plot.reference_suite("pixels") == "dmc_vision"
    assert plot.default_metric("mw_reach") == "eval/success"
    assert plot.default_metric("walker_walk") == "eval/return"


def test_partial_last_line_is_skipped_silently_a_broken_line_with_a_warning(tmp_path, capsys):
    run = make_run(tmp_path / "run", "walker_walk", {0: 1.0, 10_000: 2.0},
                   extra=[], tail='{"step": 20000, "eval/ret')  # a run in progress, mid-write
    assert [record["step"] for record in plot._common.read_metrics(run)] == [0, 10_000]
    assert capsys.readouterr().err == ""
    (run / "metrics.jsonl").write_text('{"step": 0, "eval/return": 1}\nnot json\n{"step": 10, "eval/return": 2}\n')
    assert [record["step"] for record in plot._common.read_metrics(run)] == [0, 10]
    assert "metrics.jsonl:2: not a metrics record" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ figure
def test_figure_panels_bands_and_references(tmp_path):
    make_run(tmp_path / "dmc/walker_walk/seed0", "walker_walk", {0: 10.0, 10_000: 30.0}, seed=0)
    make_run(tmp_path / "dmc/walker_walk/seed1", "walker_walk", {0: 20.0}, seed=1)
    make_run(tmp_path / "mw/mw_reach/seed0", "mw_reach", {0: 0.0, 10_000: 0.5}, key="eval/success")
    make_run(tmp_path / "proprio/walker_walk/seed0", "walker_walk", {0: 5.0}, obs="state")
    runs = plot.load_runs([tmp_path])
    panels, _ = plot.group_runs(runs, None, 0)
    assert list(panels) == [("mw_reach", "pixels"), ("walker_walk", "pixels"), ("walker_walk", "state")]
    fig = plot.make_figure(panels, plot.read_reference(), plot.REFERENCE_METHODS)
    axes = {axis.get_title(): axis for axis in fig.axes if axis.get_visible()}
    assert set(axes) == {"mw_reach", "walker_walk", "walker_walk (state)"}
    assert axes["mw_reach"].get_ylabel() == "success rate"
    assert axes["mw_reach"].get_ylim() == pytest.approx((-0.03, 1.03))
    assert axes["walker_walk"].get_ylabel() == "return"
    # walker_walk pixels: DreamerV3 and DrQ-v2 dashed means, then ours (mean over seeds at 0: 15)
    lines = axes["walker_walk"].get_lines()
    assert [line.get_linestyle() for line in lines] == ["--", "--", "-"]
    assert list(lines[2].get_ydata()) == [15.0, 30.0]
    assert len(axes["walker_walk (state)"].get_lines()) == 2  # proprio: DreamerV3 only
    assert len(axes["mw_reach"].get_lines()) == 1  # no Meta-World reference
    # --xlim runs: each reference up to its first bin at or past the runs' last frame (10k here)
    cropped = plot.make_figure(panels, plot.read_reference(), plot.REFERENCE_METHODS, xlim="runs")
    [walker] = [axis for axis in cropped.axes if axis.get_title() == "walker_walk"]
    assert [list(line.get_xdata()) for line in walker.get_lines()] == [[10_000], [0, 20_000], [0, 10_000]]
    labels = [text.get_text() for text in fig.legends[0].get_texts()]
    assert labels == ["R2-Dreamer (this code)", "DreamerV3 (published)", "DrQ-v2 (published)"]
    # --seeds: each seed's own curve after the mean, thin, in the agent's colour
    each = plot.make_figure(panels, plot.read_reference(), plot.REFERENCE_METHODS, seeds=True)
    [walker] = [axis for axis in each.axes if axis.get_title() == "walker_walk"]
    mean, *own = walker.get_lines()[2:]
    assert [list(line.get_ydata()) for line in own] == [[10.0, 30.0], [20.0]]
    assert all(line.get_color() == mean.get_color() and line.get_linewidth() < mean.get_linewidth() for line in own)
    # another metric: no reference band (the published curves are returns)
    runs[0].records.append({"step": 5000, "train/loss/r2": 0.5})
    panels, left_out = plot.group_runs(runs, "train/loss/r2", 0)
    assert len(left_out) == 3  # the runs without train/loss/r2
    fig = plot.make_figure(panels, plot.read_reference(), plot.REFERENCE_METHODS)
    [axis] = [axis for axis in fig.axes if axis.get_visible()]
    assert len(axis.get_lines()) == 1 and axis.get_ylabel() == "train/loss/r2"


def test_agents_are_grouped_by_rep_loss_and_odd_seeds_are_named(tmp_path, capsys):
    make_run(tmp_path / "a/seed0", "cheetah_run", {0: 1.0}, rep_loss="r2")
    make_run(tmp_path / "b/seed0", "cheetah_run", {0: 3.0}, rep_loss="dreamer")
    make_run(tmp_path / "b/seed1", "cheetah_run", {0: 5.0}, rep_loss="dreamer", seed=1)
    panels, _ = plot.group_runs(plot.load_runs([tmp_path]), None, 0)
    groups = panels[("cheetah_run", "pixels")]
    assert list(groups) == ["r2", "dreamer"]  # R2-Dreamer first
    assert plot.final_score(groups["dreamer"].seeds).mean == 4.0
    assert capsys.readouterr().err == ""
    run = make_run(tmp_path / "b/seed2", "cheetah_run", {0: 7.0}, rep_loss="dreamer", seed=1)
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**config, "size": "12M"}))
    plot.group_runs(plot.load_runs([tmp_path]), None, 0)
    assert capsys.readouterr().err.splitlines() == [
        "warning: the runs of cheetah_run (pixels, dreamer) differ in size (12M, debug): plotted as seeds of one "
        "agent all the same",
        "warning: cheetah_run (pixels, dreamer): seed 1 appears in more than one run folder"]


# ------------------------------------------------------------------------------------ command line
def test_command_writes_the_figure_and_the_table_and_leaves_runs_alone(tmp_path):
    runs = tmp_path / "runs"
    evals = {frame: 900.0 + frame / 100_000 for frame in range(0, 1_000_001, 10_000)}  # 909.6..910 at the end
    make_run(runs / "dmc/walker_walk/seed0", "walker_walk", evals, seed=0)
    make_run(runs / "dmc/walker_walk/seed100", "walker_walk", {f: v - 100 for f, v in evals.items()}, seed=100)
    make_run(runs / "dmc/walker_walk/seed200", "walker_walk", {0: 1.0, 10_000: 2.0}, seed=200)  # just started
    make_run(runs / "mw/mw_reach/seed0", "mw_reach", {0: 0.0, 10_000: 0.6, 20_000: 0.8}, key="eval/success")
    before = snapshot(runs)
    out = tmp_path / "curves.png"
    result = run_plot(runs, "--out", out)
    assert result.returncode == 0, result.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert snapshot(runs) == before
    rows = {tuple(line.split()[:3]): line.split() for line in result.stdout.splitlines()[1:3]}
    walker = rows[("walker_walk", "pixels", "r2")]
    # seeds 0 and 100 in (950k, 1M]: means 909.8 and 809.8 -> 859.8; seed 200 has no point there
    assert walker[3:9] == ["eval/return", "2/3", "1,000,000", "859.8", "[809.8,", "909.8]"]
    assert walker[9:] == ["959.9", "767.6"]  # DreamerV3 and DrQ-v2 final, dmc_vision
    reach = rows[("mw_reach", "pixels", "r2")]
    assert reach[3:9] == ["eval/success", "1/1", "20,000", "0.467", "[0.467,", "0.467]"]
    assert reach[9:] == ["—", "—"]
    assert "runs in progress" in result.stdout


def test_command_reference_choice_and_a_short_run(tmp_path):
    make_run(tmp_path / "run", "walker_walk", {0: 10.0, 300_000: 50.0}, obs="state")
    result = run_plot(tmp_path / "run", "--out", tmp_path / "c.png", "--reference", "dreamerv3")
    assert result.returncode == 0, result.stderr
    header, row = result.stdout.splitlines()[:2]
    assert header.split()[-2:] == ["dreamerv3", "final"] and "drqv2" not in header
    # the dmc_proprio final value, and beside it the reference in the run's own window (250k, 300k]
    assert row.endswith("940.8 (894.4 at 300k)")
    result = run_plot(tmp_path / "run", "--out", tmp_path / "c.png", "--reference", "none")
    assert "dreamerv3" not in result.stdout and result.returncode == 0


@pytest.mark.parametrize("case", ["missing", "file", "empty", "no_metrics", "no_config", "bad_config",
                                  "bad_reference", "out_in_run", "no_metric"])
def test_bad_input_is_one_error_line_and_exit_code_2(tmp_path, case):
    run = make_run(tmp_path / "run", "walker_walk", {0: 1.0})
    (tmp_path / "empty").mkdir()
    args = {"missing": [tmp_path / "nope"], "file": [run / "config.json"], "empty": [tmp_path / "empty"],
            "no_metrics": [run], "no_config": [run], "bad_config": [run],
            "bad_reference": [run, "--reference", "dreamer"], "out_in_run": [run, "--out", run / "c.png"],
            "no_metric": [run, "--metric", "train/loss/r2"]}[case]
    if case == "no_metrics":
        (run / "metrics.jsonl").unlink()
    if case == "no_config":
        (run / "config.json").unlink()
    if case == "bad_config":
        (run / "config.json").write_text("{not json")
    before = snapshot(tmp_path)
    result = run_plot(*args, *([] if "--out" in args else ["--out", tmp_path / "x.png"]))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert not (tmp_path / "x.png").exists() and not (run / "c.png").exists()
    assert snapshot(tmp_path) == before


def test_help():
    result = run_plot("--help")
    assert result.returncode == 0 and "--reference" in result.stdout and "--metric" in result.stdout


@pytest.mark.slow
def test_smoke_plot_of_a_real_tiny_run(tmp_path):
    logdir = tmp_path / "runs" / "synthetic_dot" / "seed0"
    train = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--task", "synthetic_dot", "--size", "debug", "--envs", "1",
         "--steps", "600", "--eval-every", "300", "--eval-episodes", "1", "--batch-size", "2", "--batch-length", "8",
         "--train-ratio", "32", "--log-every", "200", "--logdir", str(logdir)],
        capture_output=True, text=True, cwd=ROOT, timeout=900, env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"})
    assert train.returncode == 0, train.stderr[-2000:]
    result = run_plot(tmp_path / "runs", "--out", tmp_path / "c.png")
    assert result.returncode == 0, result.stderr
    row = result.stdout.splitlines()[1].split()
    assert row[:6] == ["synthetic_dot", "pixels", "r2", "eval/return", "1/1", "600"]
    result = run_plot(tmp_path / "runs", "--out", tmp_path / "r2.png", "--metric", "train/loss/r2")
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "r2.png").stat().st_size > 0


def test_crafter_runs_get_their_crafter_score_from_the_training_episodes(tmp_path):
    """The score over all training episodes' final achievement counts: with two achievements
    unlocked in 1 of 2 episodes and in both, and the other 20 never, S = exp((ln 51 + ln 101)/22) − 1."""
    import json
    import math
    from suites import crafter
    folder = tmp_path / "crafter"
    make_run(folder, "crafter_reward", {0: 0.0, 1000: 1.0})
    with open(folder / "metrics.jsonl", "a") as file:
        for index, (wood, sapling) in enumerate([(1, 2), (0, 1)]):
            counts = {f"episode/{key}": 0.0 for key in crafter.LOG_KEYS}
            counts["episode/log_achievement_collect_wood"] = float(wood)
            counts["episode/log_achievement_collect_sapling"] = float(sapling)
            file.write(json.dumps({"step": 500 * (index + 1), "episode/return": 1.0, **counts}) + "\n")
    (line,) = plot.crafter_lines(plot.load_runs([folder]))
    expected = math.exp((math.log(51) + math.log(101)) / 22) - 1
    assert f"{expected:.2f} % over 2 training episodes (22 achievements)" in line
    # and the command line prints it:
    result = run_plot(folder, "--out", tmp_path / "c.png", "--reference", "none")
    assert result.returncode == 0, result.stderr
    assert "Crafter score of" in result.stdout
