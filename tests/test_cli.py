"""The command line as a newcomer meets it (infra/cli.py, train.py): recipes, the default run
folder that the same command finds again, `--help` grouped like the sheet, bad input, the bar."""

import dataclasses
import json
import re
import types

import pytest

import train
from infra import cli
from infra.logger import Logger
from infra.run import Progress, Run

# A run of a few seconds: synthetic task, one in-process env, 16×16 images, ~10 updates.
TINY = ["--task", "synthetic_dot", "--size", "debug", "--envs", "1", "--batch-size", "4", "--batch-length", "8",
        "--train-ratio", "8", "--eval-episodes", "1", "--eval-every", "200", "--log-every", "1000",
        "--image-size", "16", "--replay-capacity", "400"]


# ------------------------------------------------------------------------------ recipes
def test_recipes_apply_before_the_size_preset_and_the_flags():
    paper = train.parse_args([])
    assert paper.recipe == "paper" and paper == train.Config()  # the paper's settings stay the default
    cpu = train.parse_args(["--recipe", "cpu"])
    for name, value in train.RECIPES["cpu"].items():
        assert getattr(cpu, name) == value, name
    assert {name: getattr(cpu, name) for name in train.MODEL_FIELDS} == train.SIZES["small"]
    mixed = train.parse_args(["--recipe", "cpu", "--size", "debug", "--lr", "1e-4", "--deter", "128"])
    assert (mixed.size, mixed.hidden, mixed.deter) == ("debug", train.SIZES["debug"]["hidden"], 128)
    assert (mixed.lr, mixed.train_ratio) == (1e-4, train.RECIPES["cpu"]["train_ratio"])  # flag wins, rest stays
    smoke = train.parse_args(["--recipe", "smoke"])
    assert smoke.size == "debug" and smoke.steps == train.RECIPES["smoke"]["steps"]
    for recipe in train.RECIPES.values():  # every recipe names real fields and passes the checks
        assert set(recipe) <= {item.name for item in dataclasses.fields(train.Config)}
    for name in train.RECIPES:
        cli.check_config(train.parse_args(["--recipe", name]), train.MODEL_FIELDS)


def test_a_suite_s_protocol_applies_before_the_recipe_the_size_and_the_flags():
    """Atari, Crafter and Memory Maze runs take their benchmark's numbers (the official env configs),
    DMC keeps the defaults; a recipe, a --size and explicit flags override them, in that order."""
    atari = train.parse_args(["--task", "atari_pong"])
    assert (atari.envs, atari.action_repeat, atari.train_ratio, atari.eval_episodes, atari.steps, atari.size) == \
        (1, 4, 128, 100, 410_000, "200M") and atari.deter == train.SIZES["200M"]["deter"]
    crafter = train.parse_args(["--task", "crafter_reward"])
    assert (crafter.envs, crafter.action_repeat, crafter.train_ratio, crafter.size) == (1, 1, 512, "200M")
    maze = train.parse_args(["--task", "memorymaze_9x9"])
    assert (maze.envs, maze.action_repeat, maze.steps, maze.size) == (1, 2, 100_100_000, "12M")
    assert train.parse_args(["--task", "walker_walk"]) == train.parse_args([])  # DMC: the defaults
    cpu = train.parse_args(["--task", "atari_pong", "--recipe", "cpu"])
    assert (cpu.envs, cpu.size, cpu.action_repeat) == (4, "small", 4)  # the recipe wins, the repeat stays
    flags = train.parse_args(["--task", "atari_pong", "--size", "debug", "--action-repeat", "2"])
    assert (flags.size, flags.action_repeat, flags.envs) == ("debug", 2, 1)
    assert cli.default_logdir(atari, train.RECIPES, train.SIZES, train.suite_settings) == \
        "runs/atari_pong/pixels-r2-200M-seed0"  # the protocol is the baseline: no hash
    assert train.suite_settings("no_such_task") == {}


# ------------------------------------------------------------------------------ run folder
def folder(*args):
    return cli.default_logdir(train.parse_args(list(args)), train.RECIPES, train.SIZES)


def test_default_run_folder_is_the_runs_identity():
    assert folder() == "runs/walker_walk/pixels-r2-12M-seed0"
    assert folder() == folder()  # the same command, the same folder
    assert folder("--recipe", "cpu", "--task", "cheetah_run", "--seed", "100") == \
        "runs/cheetah_run/pixels-r2-small-seed100-cpu"
    assert folder("--rep-loss", "dreamerpro", "--augment", "shift") == "runs/walker_walk/pixels-dreamerpro-shift-12M-seed0"
    assert folder("--obs", "state", "--size", "debug") == "runs/walker_walk/state-r2-debug-seed0"
    # How long and how it is watched does not make another run: these resume the same folder.
    assert folder("--steps", "2e6", "--eval-every", "5000", "--eval-episodes", "3", "--device", "cpu",
                  "--no-fast", "--video-every", "0") == folder()
    # Any setting of the method does; the hash tells them apart and is stable.
    changed = [folder("--lr", "1e-4"), folder("--lr", "2e-4"), folder("--train-ratio", "256"),
               folder("--deter", "1024"), folder("--recipe", "cpu", "--lr", "1e-4")]
    assert len(set(changed)) == len(changed) and all(re.search(r"-[0-9a-f]{8}$", name) for name in changed)
    assert folder("--lr", "1e-4") == folder("--lr", "0.0001")


def test_the_distraction_types_name_one_run_in_any_order():
    """--distraction is a set: its order and repeats do not make another run folder."""
    dcs = ("--task", "dcs_walker_walk", "--distraction")
    assert folder(*dcs, "camera,color") == folder(*dcs, "color,camera") == folder(*dcs, " color, camera,color") \
        == folder("--task", "dcs_walker_walk")  # the default types
    assert folder(*dcs, "background,color") == folder(*dcs, "color,background") != folder(*dcs, "color")
    assert train.Config(distraction="color,camera,color").distraction == "camera,color"
    assert train.parse_args([*dcs, "color,background"]).distraction == "background,color"
    assert folder("--recipe", "cpu", "--lr", str(train.RECIPES["cpu"]["lr"])) == folder("--recipe", "cpu")


def test_the_same_command_resumes_its_default_folder(tmp_path, monkeypatch, capsys):
    """Without --logdir: a run, the same command again (complete), a longer --steps (resumes the
    same folder), another seed (its own folder)."""
    monkeypatch.chdir(tmp_path)
    assert train.cli([*TINY, "--steps", "200"]) == 0
    (run,) = (tmp_path / "runs" / "synthetic_dot").iterdir()
    assert run.name.startswith("pixels-r2-debug-seed0-")  # the TINY flags differ from the paper's: hashed
    assert f"run folder: runs/synthetic_dot/{run.name}" in capsys.readouterr().err
    assert train.cli([*TINY, "--steps", "200"]) == 0
    assert "is complete (200 frames)" in capsys.readouterr().err
    assert train.cli([*TINY, "--steps", "400"]) == 0
    assert "resuming at frame 200" in capsys.readouterr().err
    evals = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()
             if "eval/return" in line]
    assert evals == [0, 200, 400]
    # --log-every 1000 exceeds --steps: the first update still writes a train record.
    assert any("train/loss/total" in line for line in (run / "metrics.jsonl").read_text().splitlines())
    assert train.cli([*TINY, "--steps", "200", "--seed", "1"]) == 0
    names = sorted(path.name for path in (tmp_path / "runs" / "synthetic_dot").iterdir())
    assert len(names) == 2 and any("-seed1-" in name for name in names)


# ------------------------------------------------------------------------------ --help
def test_help_is_grouped_like_the_sheet_with_one_default_each(capsys):
    with pytest.raises(SystemExit):
        train.parse_args(["--help"])
    text = capsys.readouterr().out
    groups = cli.sections(train.Config)
    assert [title for title, _ in groups][:2] == ["the run", "data and the train ratio (paper §3, Algorithm 1)"]
    grouped = [name for _, names in groups for name in names]
    assert sorted(grouped) == sorted(item.name for item in dataclasses.fields(train.Config))  # each once
    for title, names in groups:  # each flag's help sits under its section's heading
        start = text.index(f"\n{title}:\n")
        end = min([text.index(f"\n{other}:\n") for other, _ in groups if text.index(f"\n{other}:\n") > start]
                  or [len(text)])
        for name in names:
            assert "--" + name.replace("_", "-") in text[start:end], (title, name)
    helps = re.split(r"\n  (?=--)", text.split("the run:")[1])
    for entry in helps:
        assert len(re.findall(r"\(default", " ".join(entry.split()))) <= 1, entry
    assert "--no-dry-run" not in text and "--dry-run" in text


SHEET_SECTIONS = ["the run", "data and the train ratio (paper §3, Algorithm 1)",
                  "world model and representation (paper §2–3)", "loss scales (paper §3: L = Σ scale · term)",
                  "behaviour learning in imagination (paper §3; DreamerV3)",
                  "DreamerPro, the prototype baseline (paper §4; its official settings)", "optimisation (paper §3)",
                  "model sizes: filled from the --size preset unless given (paper §4)",
                  "engineering: the same method, faster or safer (docs/speed.md, docs/runs.md)",
                  "Distracting Control Suite (docs/benchmarks.md)"]


def test_help_groups_are_the_sections_the_fields_declare(capsys):
    """--help's headings, in order, are the sheet's sections; they come from the fields' metadata,
    so a Config without source text (made at run time) is grouped the same way."""
    with pytest.raises(SystemExit):
        train.parse_args(["--help"])
    headings = re.findall(r"^(\S.*):$", capsys.readouterr().out, re.MULTILINE)
    assert headings == ["options", *SHEET_SECTIONS]
    made = dataclasses.make_dataclass("Made", [
        ("first", int, cli.field(1, "one", section="A")), ("second", int, cli.field(2, "two")),
        ("third", int, cli.field(3, "three", section="B"))], frozen=True)
    assert cli.sections(made) == [("A", ("first", "second")), ("B", ("third",))]


# ------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("args, message", [
    (["--batch-length", "1"], "--batch-length must be at least 2"),
    (["--lr", "abc"], "argument --lr: expects a number, got 'abc'"),
    (["--shadow-size", "-1"], "--shadow-size must be 0 (the task's own) or more texels, got -1"),
])
def test_bad_values_are_one_line(args, message, capsys):
    assert train.cli(["--task", "synthetic_dot", "--size", "debug", "--dry-run", *args]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert errors == [f"error: {message}"] or (len(errors) == 1 and message in errors[0])
    assert errors[0].count("--lr") <= 1


def test_a_dry_run_whose_update_is_not_finite_fails(capsys):
    code = train.cli(["--task", "synthetic_dot", "--size", "debug", "--image-size", "16", "--batch-size", "2",
                      "--batch-length", "4", "--lr", "1e30", "--warmup", "1", "--dry-run"])
    assert code == 3
    assert "the dry run's update is not finite" in capsys.readouterr().err


# ------------------------------------------------------------------------------ the run's words
def test_no_video_of_the_untrained_policy_and_one_of_the_last_evaluation():
    def due(step, next_eval, steps=100_000, every=10):
        run = types.SimpleNamespace(progress=Progress(step=step, next_eval=next_eval),
                                    cfg=types.SimpleNamespace(video_every=every, eval_every=10_000, steps=steps))
        return Run.video_due(run)
    assert not due(0, 0)  # frame 0: the untrained policy
    assert not due(10_000, 10_000) and due(100_000, 100_000, steps=200_000)
    assert due(30_000, 30_000, steps=30_000)  # the last evaluation
    assert not due(30_000, 30_000, steps=30_000, every=0)


def test_progress_bar_counts_whole_frames_and_leaves_evaluations_out_of_the_rate(tmp_path):
    clock = [1000.0]
    logger = Logger(tmp_path, total=3000)
    logger.bar._time = lambda: clock[0]
    logger.bar.start_t = logger.bar.last_print_t = clock[0]
    logger.progress(4, 0)
    assert "4/3,000 frames" in str(logger.bar)
    clock[0] += 300.0  # a five-minute evaluation
    logger.write(4, {"eval/return": 1.0})
    clock[0] += 10.0
    logger.progress(104, 5)
    assert logger.bar.format_dict["elapsed"] == pytest.approx(10.0)  # the evaluation is left out
    assert "5 updates" in str(logger.bar) and "104/3,000" in str(logger.bar)
    logger.progress(3004, 9)  # a run ends a few frames past --steps: the bar stops at its total
    assert "3,000/3,000" in str(logger.bar)
    logger.close()


def test_the_bar_s_last_line_gives_the_whole_run_s_time_and_rate(tmp_path, capsys):
    """In a log file the bar prints once a minute at most: an evaluation leaves out its own time,
    not the training since the last print, and the last line is the whole run's wall-clock time."""
    clock = [1000.0]
    logger = Logger(tmp_path, total=1000)
    assert logger.bar.mininterval == 60.0  # pytest's stderr is no terminal
    logger.bar._time = lambda: clock[0]
    logger.bar.start_t = logger.bar.last_print_t = clock[0]
    clock[0] += 30.0  # the frame-0 evaluation
    logger.write(0, {"eval/return": 0.0})
    for frame in range(100, 1001, 100):  # 100 s of training, 10 s per 100 frames
        clock[0] += 10.0
        logger.progress(frame, frame // 10)
    clock[0] += 20.0  # the last evaluation
    logger.write(1000, {"eval/return": 5.0})
    assert logger.bar.format_dict["elapsed"] == pytest.approx(100.0)  # the training alone
    logger.close()
    last = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()[-1]
    assert re.search(r"1,000/1,000 frames \[02:30<00:00, +6\.67frame/s, eval 5\.0\]", last), last  # 1000 / 150 s


def test_a_run_whose_suite_extra_is_missing_prints_its_error_line_alone(monkeypatch, capsys, tmp_path):
    """Not the suite's protocol first and the error after it: the one line a user needs, exit 2."""
    from suites import atari
    monkeypatch.setattr(atari, "missing_extra", lambda: "Atari needs ale-py, not installed: pip install -r "
                                                        "requirements-atari.txt (docs/benchmarks.md)")
    code = train.cli(["--task", "atari_pong", "--logdir", str(tmp_path / "run")])
    assert code == 2
    assert capsys.readouterr().err.splitlines() == [
        "error: Atari needs ale-py, not installed: pip install -r requirements-atari.txt (docs/benchmarks.md)"]
    assert not (tmp_path / "run").exists()  # nothing started, nothing written
