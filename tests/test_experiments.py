"""tools/experiments.py: every experiment's grid at both scales (--dry), the cpu scale's printed
differences, flags that train.py does not have yet, launching (sweep's runner stubbed), and the
report on small fake run folders. No training."""

import dataclasses
import json
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from suites import distracting
import train
from tools import experiments, sweep

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = [sys.executable, str(ROOT / "tools" / "experiments.py")]
PAPER_RUNS = {"dmc": 4 * 20 * 5, "subtle": 4 * 5 * 5, "metaworld": 4 * 50 * 5, "augmentation": 4 * 25 * 5,
              "batch": 2 * 20 * 5, "saliency": 4 * 1 * 5, "speed": 1, "distracting": 3 * 20 * 5,
              "atari100k": 2 * 26 * 5}
# train.py refuses the Distracting Control Suite's runs without its optional extra (one line, tested below).
DISTRACTING_MISSING = distracting.missing_extra()
ALL = [pytest.param(name, marks=pytest.mark.skipif(DISTRACTING_MISSING is not None, reason=DISTRACTING_MISSING or ""))
       if name == "distracting" else name for name in experiments.EXPERIMENTS]


def run(capsys, *args):
    """main() in this process: (exit code, stdout lines, stderr)."""
    code = experiments._common.run_tool(experiments.main, [str(arg) for arg in args])
    out, err = capsys.readouterr()
    return code, out.splitlines(), err


def cpu_runs(name):
    tasks, _, arms = experiments.CPU[name]
    return 1 if name == "speed" else len(tasks) * len(arms) * len(experiments.CPU_SEEDS)


def earlier_or_same(name):
    """The experiments listed up to ``name`` in EXPERIMENTS (where its shared runs may lie)."""
    names = list(experiments.EXPERIMENTS)
    return names[:names.index(name) + 1]


def make_run(folder: Path, task: str, rep_loss: str, returns: dict, key: str = "eval/return", **config):
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({"task": task, "obs": "pixels", "rep_loss": rep_loss, **config}))
    (folder / "metrics.jsonl").write_text("".join(json.dumps({"step": frame, key: value}) + "\n"
                                                  for frame, value in returns.items()))


# ------------------------------------------------------------------------------------ the grids
def test_the_cpu_table_names_every_experiment_with_known_tasks_and_arms():
    envs = experiments._common.import_envs_quietly()
    known = {task for tasks in envs.TASKS.values() for task in tasks}
    assert set(experiments.CPU) == set(experiments.EXPERIMENTS)
    for name, (tasks, frames, arms) in experiments.CPU.items():
        assert set(tasks) <= known and set(arms) <= set(experiments.ARMS), name
        assert (frames is None) == (experiments.EXPERIMENTS[name].kind != "train"), name
        assert set(arms) <= set(experiments.EXPERIMENTS[name].arms), name  # a part of the paper's agents
    subtle_tasks, _, subtle_arms = experiments.CPU["subtle"]
    tasks, _, arms = experiments.CPU["saliency"]  # saliency reads the subtle runs
    assert set(tasks) <= set(subtle_tasks) and set(arms) <= set(subtle_arms)
    assert experiments.CPU_SEEDS == (0, 100, 200) and experiments.PAPER_SEEDS == (0, 100, 200, 300, 400)


@pytest.mark.parametrize("name", ALL)
def test_dry_run_at_the_paper_scale_lists_the_paper_grid(name, capsys, tmp_path):
    root = tmp_path / "runs"
    code, lines, err = run(capsys, name, "--scale", "paper", "--dry", "--root", root)
    assert code == 0, err
    assert len(lines) == PAPER_RUNS[name]
    assert f"{PAPER_RUNS[name]} run(s) to start" in err and "nothing started" in err
    assert not root.exists()
    experiment = experiments.EXPERIMENTS[name]
    words = [shlex.split(line) for line in lines]
    if experiment.kind == "train":
        assert all(line[:2] == ["python", "train.py"] for line in words)
        protocol = f" --steps {experiment.paper_frames} {shlex.join(experiment.paper_flags)} "
        assert all(protocol in line for line in lines)
        if name != "atari100k":  # Atari 100k: its own frames, its suite's 100 evaluation episodes
            assert protocol == " --steps 1010000 --eval-every 10000 --eval-episodes 10 "
        assert {int(line[line.index("--seed") + 1]) for line in words} == set(experiments.PAPER_SEEDS)
        arms = set()
        for line in words:
            owner, arm, task, seed = Path(line[line.index("--logdir") + 1]).relative_to(root / "paper").parts
            assert owner in earlier_or_same(name)  # a shared run lies in the first experiment that has it
            assert task == line[line.index("--task") + 1] and seed == "seed" + line[line.index("--seed") + 1]
            assert shlex.join(experiments.ARMS[arm][1]) in shlex.join(line)  # the arm's own flags
            arms |= {arm} if owner == name else set()
        assert arms <= set(experiment.arms)
    elif name == "saliency":
        assert all(line[:2] == ["python", "tools/saliency.py"] for line in words)
        assert {Path(line[2]).relative_to(root / "paper" / "subtle").parts[1] for line in words} == {"reacher_subtle"}
        assert all(line[3] == "--out" and line[4].startswith(str(root / "paper" / "saliency")) for line in words)
        assert all(line[5] == "--json" and line[6] == line[4][:-len(".png")] + ".json" for line in words)
        assert "wait for their subtle run" in err
    else:
        assert words[0][:4] == ["python", "tools/bench.py", "--rep-losses", "r2,dreamer,dreamerpro"]
        assert words[0][-2:] == ["--json", str(root / "paper" / "speed" / "bench.json")]


@pytest.mark.parametrize("name", ALL)
def test_dry_run_at_the_cpu_scale_lists_the_table_and_prints_what_differs(name, capsys, tmp_path):
    root = tmp_path / "runs"
    code, lines, err = run(capsys, name, "--scale", "cpu", "--dry", "--root", root)
    assert code == 0, err
    assert len(lines) == cpu_runs(name)
    tasks, frames, arms = experiments.CPU[name]
    assert "what differs from the paper" in err
    if name != "speed":
        assert "seeds: 0,100,200 (the paper's: 0,100,200,300,400)" in err
    paper_tasks = experiments.expand(experiments.EXPERIMENTS[name].tasks)
    added = [task for task in tasks if task not in paper_tasks]  # saliency: the miniature's cartpole
    if list(tasks) != paper_tasks:
        kept = f"({len(tasks) - len(added)} of the paper's {len(paper_tasks)}"
        assert f"tasks: {', '.join(tasks)} {kept}" + (f"; {', '.join(added)} not among them)" if added else ")") in err
    if experiments.EXPERIMENTS[name].kind == "train":
        assert all(f" {shlex.join(experiments.CPU_TRAIN_FLAGS)} --steps {frames} " in line for line in lines)
        assert f"frames: {frames:,} per run (the paper's: {experiments.EXPERIMENTS[name].paper_frames:,})" in err
        assert "train.py settings of --recipe cpu" in err or "train.py has no --recipe yet" in err
        words = [shlex.split(line) for line in lines]
        assert {line[line.index("--task") + 1] for line in words} == set(tasks)
        assert {int(line[line.index("--seed") + 1]) for line in words} == set(experiments.CPU_SEEDS)
        folders = [Path(line[line.index("--logdir") + 1]).relative_to(root / "cpu").parts for line in words]
        assert all(owner in earlier_or_same(name) for owner, *_ in folders)
        assert {arm for owner, arm, *_ in folders if owner == name} <= set(arms)
        # the cpu recipe's 100-update prototype freeze, the paper's 4 %, is shown; it ends inside the run
        pro = any(experiments.ARMS[arm][1][1] == "dreamerpro" for arm in arms)
        assert ("pro_freeze 100 (paper 10000)" in err) == pro
        assert "prototypes stay frozen for the whole run" not in err
    if name == "speed":
        assert " --size small " in lines[0] and "bench.py --size small" in err


def test_augmentation_and_batch_arms_carry_their_flags(capsys, tmp_path):
    code, lines, _ = run(capsys, "augmentation", "--scale", "paper", "--dry", "--root", tmp_path, "--tasks",
                         "walker_walk,reacher_subtle", "--seeds", "0")
    assert code == 0
    by_arm = {shlex.split(line)[7].split("/")[-3]: line for line in lines if "walker_walk" in line}
    assert by_arm["r2"].endswith("--rep-loss r2")
    assert by_arm["r2-shift"].endswith("--rep-loss r2 --augment shift")
    assert by_arm["dreamerpro"].endswith("--rep-loss dreamerpro")  # its augmentation is part of the agent
    assert by_arm["dreamerpro-noaug"].endswith("--rep-loss dreamerpro --shift-pad 0")
    assert len(lines) == 4 * 2
    code, lines, _ = run(capsys, "batch", "--scale", "cpu", "--dry", "--root", tmp_path, "--seeds", "100")
    assert sorted(line.split(" --rep-loss ")[1] for line in lines) == ["r2 --batch-size 16", "r2 --batch-size 8"]


def test_a_run_that_an_earlier_experiment_trains_is_shared_not_trained_twice(capsys, tmp_path):
    """augmentation's and batch's R2-Dreamer runs on walker_stand are dmc's (the same train.py
    configuration, folder aside), so dry runs name dmc's folders; DreamerPro and B = 8 keep their
    own; a run of a shared folder is read by the later experiment's report."""
    root = tmp_path / "runs"
    dmc = {seed: experiments.run_folder(str(root), "cpu", "dmc", "r2", "walker_stand", seed)
           for seed in experiments.CPU_SEEDS}
    for name, arm, own in (("augmentation", "r2", "dreamerpro"), ("batch", "b16", "b8")):
        code, lines, err = run(capsys, name, "--scale", "cpu", "--dry", "--root", root)
        assert code == 0, err
        for seed, folder in dmc.items():
            assert f"shared {folder}: the same run as {name}'s {arm} on walker_stand, seed {seed}" in err
            assert sum(f"--logdir {folder} " in line for line in lines) == 1
        assert not any(f"/{name}/{arm}/" in line for line in lines)
        assert sum(f"/{name}/{own}/walker_stand/" in line for line in lines) == 3
        grid = experiments.make_grid(name, "cpu")
        shared = {job.seed: job for job_arm, job in experiments.train_jobs(grid, str(root), []) if job_arm == arm}
        theirs = {job.seed: job for job_arm, job in experiments.own_jobs(experiments.make_grid("dmc", "cpu"), str(root),
                                                                         []) if job_arm == "r2" and
                  job.task == "walker_stand"}
        assert {seed: job.config for seed, job in shared.items()} == {seed: job.config for seed, job in theirs.items()}
    # another experiment's own settings make another run: distracting's R2-Dreamer is not dmc's
    assert experiments.run_key({"task": "a", "logdir": "x"}) == experiments.run_key({"logdir": "y", "task": "a"})
    assert experiments.run_key({"task": "a", "seed": 0}) != experiments.run_key({"task": "a", "seed": 100})
    make_run(Path(dmc[0]), "walker_stand", "r2", {0: 0.0, experiments.CPU["augmentation"][1]: 600.0})
    code, lines, err = run(capsys, "report", "augmentation", "--scale", "cpu", "--root", root, "--reps", "50")
    assert code == 0, err
    text = "\n".join(lines)
    assert "| walker_stand | 600 [600, 600] (1/3; logged evaluation) | — (0/3) | — (0/3) |" in text
    assert f"r2's runs in {Path(dmc[0]).parent.parent}/TASK/seedS (the same runs as there)" in text


@pytest.mark.skipif(DISTRACTING_MISSING is not None, reason=DISTRACTING_MISSING or "")
def test_distracting_runs_carry_the_distraction_at_both_scales(capsys, tmp_path):
    """Every run of both scales: a dcs_ task, its arm's flags and the experiment's distraction."""
    flags = " ".join(experiments.DISTRACTING_FLAGS)
    assert flags == "--distraction color,camera --distraction-difficulty easy --distraction-dynamic"
    train = sweep.import_train()
    for scale, count in (("paper", 300), ("cpu", 9)):
        code, lines, err = run(capsys, "distracting", "--scale", scale, "--dry", "--root", tmp_path)
        assert code == 0 and len(lines) == count, err
        assert all(line.endswith(" " + flags) for line in lines)
        cfg = train.parse_args(shlex.split(lines[-1])[2:])
        assert cfg.task.startswith("dcs_") and (cfg.rep_loss, cfg.augment) == ("r2", "shift")
        assert distracting.from_config(cfg) == distracting.Distraction(("camera", "color"), "easy", True)
    assert {shlex.split(line)[3] for line in lines} == {"dcs_walker_stand"}
    assert experiments.EXPERIMENTS["distracting"].pairs == (("r2", "dreamer"), ("r2-shift", "r2"))


def test_distracting_without_the_extra_is_one_line_naming_the_install(capsys, tmp_path, monkeypatch):
    real_find_spec = distracting.importlib.util.find_spec
    monkeypatch.setattr(distracting.importlib.util, "find_spec",
                        lambda name, *a: None if name == "distracting_control" else real_find_spec(name, *a))
    for scale in ("paper", "cpu"):
        code, lines, err = run(capsys, "distracting", "--scale", scale, "--dry", "--root", tmp_path)
        assert code == 2 and lines == [] and len(err.strip().splitlines()) == 1, err
        assert err.startswith("error: train.py would refuse dcs_") and \
            "pip install -r requirements-distracting.txt" in err


def test_parts_of_the_grid_and_extra_flags_are_differences(capsys, tmp_path):
    code, lines, err = run(capsys, "dmc", "--scale", "paper", "--dry", "--root", tmp_path, "--arms", "dreamer,r2",
                           "--tasks", "cheetah_run", "--", "--device", "cuda:1")
    assert code == 0
    assert [shlex.split(line)[7].split("/")[-3] for line in lines] == ["r2"] * 5 + ["dreamer"] * 5  # grid order
    assert all(line.endswith("--device cuda:1") for line in lines)
    assert "a part of the grid: --arms dreamer,r2 --tasks cheetah_run" in err
    assert "extra flags for every run: --device cuda:1" in err


def test_the_printed_lines_are_train_py_runs(capsys, tmp_path):
    train = sweep.import_train()
    code, lines, _ = run(capsys, "dmc", "--scale", "paper", "--dry", "--root", tmp_path, "--tasks", "walker_walk")
    cfg = train.parse_args(shlex.split(lines[0])[2:])
    assert (cfg.task, cfg.seed, cfg.rep_loss, cfg.steps, cfg.eval_every, cfg.eval_episodes, cfg.size) == \
        ("walker_walk", 0, "r2", 1_010_000, 10_000, 10, "12M")
    assert cfg.logdir == str(tmp_path / "paper" / "dmc" / "r2" / "walker_walk" / "seed0")


def test_finished_runs_are_skipped(capsys, tmp_path):
    tasks, frames, _ = experiments.CPU["dmc"]
    folder = Path(experiments.run_folder(str(tmp_path), "cpu", "dmc", "dreamer", tasks[0], 100))
    make_run(folder, tasks[0], "dreamer", {0: 10.0, frames: 20.0})
    code, lines, err = run(capsys, "dmc", "--scale", "cpu", "--dry", "--root", tmp_path)
    assert code == 0 and len(lines) == cpu_runs("dmc") - 1
    assert f"skip {folder}: finished" in err and str(folder) not in "\n".join(lines)


# ------------------------------------------------------------------------------------ differences
@dataclasses.dataclass(frozen=True)
class FakeConfig:
    task: str = "walker_walk"
    seed: int = 0
    steps: int = 1_010_000
    eval_every: int = 10_000
    eval_episodes: int = 10
    recipe: str = "paper"
    size: str = "12M"
    lr: float = 4e-5
    rep_loss: str = "r2"
    batch_size: int = 16


class FakeTrain:
    """train.py's parser in miniature: --recipe cpu sets size and lr, explicit flags win."""

    Config = FakeConfig

    @staticmethod
    def parse_args(argv):
        flags = dict(zip(argv[::2], argv[1::2]))
        values = {"size": "small", "lr": 3e-4} if flags.get("--recipe") == "cpu" else {}
        for flag, value in flags.items():
            name = flag[2:].replace("-", "_")
            kind = type(getattr(FakeConfig, name))
            values[name] = kind(float(value)) if kind is int else kind(value)
        return FakeConfig(**values)


def test_recipe_differences_come_from_train_py_s_parser():
    grid = experiments.make_grid("batch", "cpu")
    assert experiments.recipe_differences(grid, FakeTrain) == [
        "train.py settings of --recipe cpu --eval-every 10000 --eval-episodes 5: eval_episodes 5 (paper 10), "
        "size small (paper 12M), lr 0.0003 (paper 4e-05)"]


def test_a_prototype_freeze_that_outlasts_the_run_is_a_note(monkeypatch):
    # the official 10,000-update freeze on a 20,000-frame cpu run (16 frames an update: 1,250 updates)
    monkeypatch.setattr(experiments, "CPU_TRAIN_FLAGS", (*experiments.CPU_TRAIN_FLAGS, "--pro-freeze", "10000"))
    lines = experiments.recipe_differences(experiments.make_grid("augmentation", "cpu"), train)
    assert lines[-1] == ("DreamerPro's prototypes stay frozen for the whole run: --pro-freeze 10,000 updates (the "
                         "official setting) against the run's 1,250 (the paper's runs: frozen for the first 10,000 "
                         "of 252,500)")
    grid = experiments.make_grid("augmentation", "cpu", arms="r2")
    assert not any("frozen" in line for line in experiments.recipe_differences(grid, train))


# ------------------------------------------------------------------------------------ launching
def test_a_local_launch_hands_the_checked_jobs_to_the_sweep(capsys, tmp_path, monkeypatch):
    seen = {}

    def fake_run_local(jobs, parallel, folder, time_min, signal_delay, max_timeouts):
        seen.update(jobs=jobs, parallel=parallel, folder=folder, time=time_min)
        return 0

    monkeypatch.setattr(sweep, "run_local", fake_run_local)
    code, _, err = run(capsys, "subtle", "--scale", "paper", "--local", "3", "--time", "600", "--root", tmp_path)
    assert code == 0, err
    assert len(seen["jobs"]) == 100 and seen["parallel"] == 3 and seen["time"] == 600
    assert seen["folder"] == tmp_path / "paper" / "subtle" / "submitit"
    command = seen["jobs"][0].command()
    assert command[:2] == [sys.executable, str(ROOT / "train.py")] and "--rep-loss" in command


def test_saliency_waits_for_finished_subtle_runs(capsys, tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(sweep, "run_local", lambda jobs, *a: seen.extend(jobs) or 0)
    code, _, err = run(capsys, "saliency", "--scale", "cpu", "--local", "1", "--root", tmp_path)
    assert code == 2 and "none of the subtle runs is finished yet" in err
    tasks, frames, arms = experiments.CPU["subtle"]
    source = Path(experiments.run_folder(str(tmp_path), "cpu", "subtle", arms[0], "reacher_subtle", 0))
    make_run(source, "reacher_subtle", arms[0], {0: 1.0, frames: 2.0})
    code, _, err = run(capsys, "saliency", "--scale", "cpu", "--local", "1", "--root", tmp_path)
    assert code == 0, err
    assert [job.args[0] for job in seen] == [str(source)]
    out = Path(seen[0].logdir)
    assert out == tmp_path / "cpu" / "saliency" / arms[0] / "reacher_subtle" / "seed0.png" and out.parent.is_dir()
    assert seen[0].command()[1] == str(ROOT / "tools" / "saliency.py")


# ------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("args, message", [
    (["walker"], "invalid choice: 'walker'"),
    (["dmc", "--dry"], "the following arguments are required: --scale"),
    (["dmc", "--scale", "gpu", "--dry"], "invalid choice: 'gpu'"),
    (["dmc", "--scale", "paper"], "choose where to run"),
    (["dmc", "--scale", "paper", "--local", "0"], "--local expects a positive number"),
    (["dmc", "--scale", "cpu", "--dry", "--arms", "infonce"], "--arms infonce: not in this experiment at this scale"),
    (["dmc", "--scale", "paper", "--dry", "--seeds", "0,x"], "--seeds expects comma-separated integers"),
    (["dmc", "--scale", "paper", "--dry", "--", "--seed", "3"], "--seed is set by the sweep"),
    (["dmc", "--scale", "paper", "--dry", "--", "--bogus"], "unrecognized arguments: --bogus"),
    (["report", "dmc", "--scale", "paper"], "no runs of dmc at the paper scale"),
    (["report", "speed", "--scale", "cpu"], "no benchmark of the cpu scale"),
    (["report", "dmc", "--scale", "cpu", "--reps", "0"], "--reps, --last and --columns must be positive"),
])
def test_bad_input_is_one_error_line_and_exit_code_2(args, message, capsys, tmp_path):
    code, lines, err = run(capsys, *args, "--root", tmp_path / "runs") if "--" not in args else \
        run(capsys, *args[:args.index("--")], "--root", tmp_path / "runs", *args[args.index("--"):])
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: ") and message in err, err
    assert lines == [] and not (tmp_path / "runs").exists()


def test_help_and_an_error_from_the_command_line():
    result = subprocess.run(EXPERIMENTS + ["--help"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 0
    for word in ("list", "report", *experiments.EXPERIMENTS):
        assert word in result.stdout
    result = subprocess.run(EXPERIMENTS + ["dmc", "--help"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    for flag in ("--scale", "--dry", "--slurm", "--local", "--time", "--gpus", "--arms", "--root"):
        assert flag in result.stdout
    result = subprocess.run(EXPERIMENTS + ["subtle", "--scale", "tiny", "--dry"], capture_output=True, text=True,
                            cwd=ROOT, timeout=120)
    assert result.returncode == 2 and result.stderr.startswith("error: ") and result.stdout == ""


def test_list_names_every_experiment_at_both_scales(capsys):
    code, lines, _ = run(capsys, "list")
    text = "\n".join(lines)
    assert code == 0
    assert "| dmc |" in text and "4 arms × 20 tasks × 5 seeds = 400 runs, 1,010,000 frames" in text
    assert f"= {cpu_runs('augmentation')} runs, {experiments.CPU['augmentation'][1]:,} frames" in text


# ------------------------------------------------------------------------------------ report
def test_report_of_fake_runs_writes_the_table_and_the_figures(capsys, tmp_path):
    tasks, frames, arms = experiments.CPU["dmc"]
    assert {"r2", "dreamer"} <= set(arms) and len(tasks) >= 2
    curve = lambda final: {0: 0.0, frames // 2: final / 2, frames: final}  # noqa: E731
    finals = {("r2", tasks[0]): [500, 600, 700], ("r2", tasks[1]): [800, 900, None],
              ("dreamer", tasks[0]): [100, 200, 300], ("dreamer", tasks[1]): [400, 500, "short"]}
    for (arm, task), values in finals.items():
        for seed, final in zip(experiments.CPU_SEEDS, values):
            if final is None:
                continue  # never started
            folder = Path(experiments.run_folder(str(tmp_path), "cpu", "dmc", arm, task, seed))
            make_run(folder, task, arm, {0: 0.0, frames // 2: 999.0} if final == "short" else curve(final))
    code, lines, err = run(capsys, "report", "dmc", "--scale", "cpu", "--root", tmp_path, "--reps", "300")
    assert code == 0, err
    out = tmp_path / "cpu" / "dmc" / "report"
    text = (out / "dmc.md").read_text()
    assert "\n".join(lines) + "\n" == text
    for name in ("dmc_curves.png", "dmc_intervals.png"):
        assert (out / name).stat().st_size > 10_000
    assert "| agent | runs | tasks | IQM | mean | median | optimality gap |" in text
    rows = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines()
            if line.count(" | ") == 6 and line.split(" | ")[0] in ("| R2-Dreamer", "| DreamerV3 (decoder)")}
    # R2-Dreamer: finished normalised scores 0.5 0.6 0.7 | 0.8 0.9: IQM of 5 = mean(0.6, 0.7, 0.8)
    r2 = rows["R2-Dreamer"].split(" | ")
    assert r2[1:3] == [f"5/{3 * len(tasks)}", f"2/{len(tasks)}"]
    assert r2[3].startswith("0.700 [") and r2[4].startswith("0.725 [")
    # the decoder: 0.1 0.2 0.3 | 0.4 0.5 (the short run is unfinished and left out)
    assert rows["DreamerV3 (decoder)"].split(" | ")[1] == f"5/{3 * len(tasks)}"
    assert f"| R2-Dreamer | DreamerV3 (decoder) | 2/{len(tasks)} | 1.000 [1.000, 1.000] |" in text
    assert f"| {tasks[0]} | 600 [500, 700] (3/3; logged evaluation) | 200 [100, 300] (3/3; logged evaluation) |" in text
    assert f"| {tasks[1]} | 850 [800, 900] (2/3; logged evaluation) | 450 [400, 500] (2/3; logged evaluation) |" in text
    assert "11 started, 10 finished" in text  # started: 3 + 2 + 3 + 3
    assert "One finished run only" not in text  # every arm and task has two or more
    assert "on different tasks" not in text  # both arms have finished runs on both tasks


def test_a_report_names_the_settings_its_runs_recorded(capsys, tmp_path):
    """The differences a report prints are those of its runs' config.json, not of today's recipe:
    a setting the runs did not record (or left null) is not named, nor the run's own folder or
    an "auto" setting the run resolved."""
    tasks, frames, arms = experiments.CPU["dmc"]
    recorded = dict(envs=4, lr=0.0003, threads=1, shadow_size=None, logdir="runs/elsewhere", replay_on_device=True)
    for arm in ("r2", "dreamer"):
        folder = Path(experiments.run_folder(str(tmp_path), "cpu", "dmc", arm, tasks[0], 0))
        make_run(folder, tasks[0], arm, {0: 0.0, frames: 500.0}, **recorded)
    code, lines, err = run(capsys, "report", "dmc", "--scale", "cpu", "--root", tmp_path, "--reps", "50")
    assert code == 0, err
    assert any(line.startswith("**One finished run only** (dreamer on ") and "r2 on " in line for line in lines)
    line = next(line for line in lines if line.startswith("Differences from the paper: "))
    assert "the runs' settings (their config.json): envs 4 (paper 16), lr 0.0003 (paper 4e-05), threads 1 (paper 0)." in line
    assert not any(word in line for word in ("shadow_size", "logdir", "replay_on_device", "batch_length", "--recipe"))


def test_report_warns_when_the_arms_aggregate_over_different_tasks(capsys, tmp_path):
    tasks, frames, arms = experiments.CPU["dmc"]
    for arm, task in (("r2", tasks[0]), ("r2", tasks[1]), ("dreamer", tasks[0])):
        folder = Path(experiments.run_folder(str(tmp_path), "cpu", "dmc", arm, task, 0))
        make_run(folder, task, arm, {0: 0.0, frames: 500.0})
    folder = Path(experiments.run_folder(str(tmp_path), "cpu", "dmc", "dreamer", tasks[1], 0))
    make_run(folder, tasks[1], "dreamer", {0: 0.0})  # started, unfinished: not scored
    code, lines, err = run(capsys, "report", "dmc", "--scale", "cpu", "--root", tmp_path, "--reps", "50")
    assert code == 0, err
    assert (f"The arms' finished runs are on different tasks (R2-Dreamer: {tasks[0]}, {tasks[1]}; "
            f"DreamerV3 (decoder): {tasks[0]})") in "\n".join(lines)


def test_report_shows_the_collapse_monitor_of_each_arm(capsys, tmp_path):
    """The monitor's final value of a run is the mean of its last 3 logged values; the table gives
    mean [min, max] over the runs of an arm, and only the monitors an arm logs."""
    tasks, frames, arms = experiments.CPU["augmentation"]
    task = tasks[0]
    ranks = {"r2": ([9, 8, 7, 6, 5], [1, 2, 3, 4, 5]), "dreamerpro-noaug": ([5, 4, 3, 2, 1], [9, 9, 9, 1, 2])}
    for arm, per_seed in ranks.items():
        for seed, values in zip(experiments.CPU_SEEDS, per_seed):
            owner = "dmc" if arm == "r2" else "augmentation"  # augmentation's R2-Dreamer runs are dmc's
            folder = Path(experiments.run_folder(str(tmp_path), "cpu", owner, arm, task, seed))
            make_run(folder, task, experiments.arm_settings(arm)["rep_loss"], {0: 0.0, frames: 500.0})
            with open(folder / "metrics.jsonl", "a") as file:
                for index, value in enumerate(values):
                    record = {"step": 1000 * (index + 1), "train/wm/feature_rank": float(value)}
                    if arm == "r2":
                        record["train/wm/r2/diag_mean"] = 0.5
                    file.write(json.dumps(record) + "\n")
    code, lines, err = run(capsys, "report", "augmentation", "--scale", "cpu", "--root", tmp_path, "--reps", "50")
    assert code == 0, err
    text = "\n".join(lines)
    # r2: seeds' last three (7, 6, 5) → 6 and (3, 4, 5) → 4; DreamerPro without: (3, 2, 1) → 2 and (9, 1, 2) → 4
    row = next(line for line in lines if line.startswith(f"| {task} | effective rank of f_t |"))
    cells = row.split(" | ")[2:]
    assert cells[0] == "5 [4, 6] (2)" and cells[2].rstrip(" |") == "3 [2, 4] (2)" and cells[1] == "—"
    assert f"| {task} | mean diag(C) | 0.5 [0.5, 0.5] (2) | — | — |" in text
    assert "prototypes used" not in text and "## Collapse monitor" in text
    assert (tmp_path / "cpu" / "augmentation" / "report" / "augmentation_monitor.png").stat().st_size > 10_000


def test_a_re_evaluation_of_the_final_checkpoint_replaces_the_logged_final_score(capsys, tmp_path):
    """evaluation.json (tools/evaluate.py --save) at the final frame replaces that evaluation; one
    of a frame the run never logged (the checkpoint moved on) is ignored; the report names them."""
    tasks, frames, arms = experiments.CPU["dmc"]
    task = tasks[0]
    for seed, (logged, evaluated_at) in zip(experiments.CPU_SEEDS, ((0.0, frames), (100.0, frames - 1), (300.0, None))):
        folder = Path(experiments.run_folder(str(tmp_path), "cpu", "dmc", "r2", task, seed))
        make_run(folder, task, "r2", {0: 0.0, frames: logged})
        if evaluated_at is not None:
            (folder / "evaluation.json").write_text(json.dumps(
                {"frames": evaluated_at, "episodes": 20, "return": 500.0, "success": None}))
    code, lines, err = run(capsys, "report", "dmc", "--scale", "cpu", "--root", tmp_path, "--reps", "50")
    assert code == 0, err
    text = "\n".join(lines)
    assert f"| {task} | 300 [100, 500] (3/3; 1 on 20 fresh episodes, 2 on logged evaluation) |" in text  # 500, 100, 300
    assert f"1 of the 3 runs (r2 {task} seed {experiments.CPU_SEEDS[0]}) scored at their final checkpoint by 20 " \
           "fresh greedy episodes" in text
    (folder / "evaluation.json").write_text("{\"frames\": 1}")
    code, _, err = run(capsys, "report", "dmc", "--scale", "cpu", "--root", tmp_path, "--reps", "50")
    assert code == 2 and "not a tools/evaluate.py evaluation" in err and len(err.splitlines()) == 1


def test_each_final_score_is_marked_with_its_scoring_protocol(capsys, tmp_path):
    """The per-task table says what each arm's scores are the mean of: its runs' logged evaluation
    (config.json's eval_episodes) or their final checkpoint's evaluation.json, and how many runs of
    each where an arm mixes the two."""
    tasks, frames, arms = experiments.CPU["dmc"]
    task = tasks[0]
    for arm in ("r2", "dreamer"):
        for seed in experiments.CPU_SEEDS:
            folder = Path(experiments.run_folder(str(tmp_path), "cpu", "dmc", arm, task, seed))
            make_run(folder, task, arm, {0: 0.0, frames: 200.0}, eval_episodes=5)
            if arm == "dreamer" or seed == experiments.CPU_SEEDS[0]:
                (folder / "evaluation.json").write_text(json.dumps(
                    {"frames": frames, "episodes": 20, "return": 400.0, "success": None}))
    folder = Path(experiments.run_folder(str(tmp_path), "cpu", "dmc", "r2", tasks[1], 0))
    make_run(folder, tasks[1], "r2", {0: 0.0})  # started, unfinished: no mark
    code, lines, err = run(capsys, "report", "dmc", "--scale", "cpu", "--root", tmp_path, "--reps", "50")
    assert code == 0, err
    text = "\n".join(lines)
    assert ("| " + task + " | 267 [200, 400] (3/3; 1 on 20 fresh episodes, 2 on 5 logged episodes) | "
            "400 [400, 400] (3/3; 20 fresh episodes) |") in text
    assert f"| {tasks[1]} | — (0/3) | — (0/3) |" in text
    assert '"N logged episodes", the run\'s own evaluation at the budget' in text
    result = experiments.RunResult("r2", task, 0, folder, {}, 0.1, logged_episodes=10)
    assert result.protocol() == "10 logged episodes"
    assert dataclasses.replace(result, reevaluated=20).protocol() == "20 fresh episodes"
    assert experiments.protocol_text([result, result]) == "10 logged episodes"


def test_report_counts_runs_and_leaves_out_runs_of_another_agent(capsys, tmp_path):
    tasks, frames, arms = experiments.CPU["metaworld"]
    folder = Path(experiments.run_folder(str(tmp_path), "cpu", "metaworld", arms[0], tasks[0], 0))
    make_run(folder, tasks[0], arms[0], {0: 0.0, frames: 0.8}, key="eval/success")
    other = Path(experiments.run_folder(str(tmp_path), "cpu", "metaworld", arms[0], tasks[0], 100))
    make_run(other, tasks[0], "infonce", {0: 0.0, frames: 0.1}, key="eval/success")
    code, lines, err = run(capsys, "report", "metaworld", "--scale", "cpu", "--root", tmp_path, "--reps", "100")
    assert code == 0, err
    assert f"{other}: trained with rep_loss=infonce, not the arm {arms[0]}'s rep_loss={arms[0]}: left out" in err
    text = "\n".join(lines)
    assert "1 started, 1 finished" in text and "## Meta-World MT1" in text
    assert f"| {tasks[0]} | 0.80 [0.80, 0.80] (1/3; logged evaluation) |" in text
    assert "Final success rate per task" in text


def test_report_of_the_benchmark_and_of_the_saliency_pictures(capsys, tmp_path):
    speed = tmp_path / "cpu" / "speed" / "bench.json"
    speed.parent.mkdir(parents=True)
    speed.write_text(json.dumps({"info": {"device": "cpu", "machine": "x86_64", "size": "small", "batch": [16, 32]},
                                 "updates": {"r2/fp32/plain": {"median_s": 2.0}, "dreamer/fp32/plain": {"median_s": 3.0}}}))
    code, lines, err = run(capsys, "report", "speed", "--scale", "cpu", "--root", tmp_path)
    assert code == 0, err
    assert "| dreamer | fp32 | plain | 3.000 | 1.5 | — |" in lines
    assert (tmp_path / "cpu" / "speed" / "report" / "speed.png").is_file()

    import matplotlib.pyplot as plt
    picture = tmp_path / "cpu" / "saliency" / "r2" / "reacher_subtle" / "seed0.png"
    picture.parent.mkdir(parents=True)
    plt.imsave(picture, np.zeros((20, 10, 3)))
    code, lines, err = run(capsys, "report", "saliency", "--scale", "cpu", "--root", tmp_path)
    assert code == 0, err
    text = "\n".join(lines)
    assert f"1 of {cpu_runs('saliency')} pictures" in text and "(../r2/reacher_subtle/seed0.png)" in text
    assert (tmp_path / "cpu" / "saliency" / "report" / "saliency.png").is_file()
    assert "Where the saliency mass sits" not in text  # no numbers beside the picture

    def regions(target, arm):  # tools/saliency.py --json's summary: mass and ratio of each map's regions
        cell = lambda mass, area: {"mass": mass, "area": area, "ratio": mass / area}  # noqa: E731
        shares = {"target": cell(target, 0.001), "arm": cell(arm, 0.01), "background": cell(1 - target - arm, 0.989)}
        return {"regions": {"names": ["target", "arm", "background"], "mean": {"actor": shares, "critic": shares}}}

    picture.with_suffix(".json").write_text(json.dumps(regions(0.02, 0.5)))
    other = tmp_path / "cpu" / "saliency" / "r2" / "reacher_subtle" / "seed100.png"
    plt.imsave(other, np.zeros((20, 10, 3)))
    other.with_suffix(".json").write_text(json.dumps(regions(0.04, 0.3)))
    code, lines, err = run(capsys, "report", "saliency", "--scale", "cpu", "--root", tmp_path)
    assert code == 0, err
    rows = [line for line in lines if line.startswith("| R2-Dreamer |") and "×" in line]
    assert rows == ["| R2-Dreamer | 0 | 0.02 (×20) | 0.5 (×50) | 0.48 (×0.49) | 0.02 (×20) | 0.5 (×50) | 0.48 (×0.49) |",
                    "| R2-Dreamer | 100 | 0.04 (×40) | 0.3 (×30) | 0.66 (×0.67) | 0.04 (×40) | 0.3 (×30) | 0.66 (×0.67) |",
                    "| R2-Dreamer | mean of 2 | 0.03 (×30) | 0.4 (×40) | 0.57 (×0.58) | 0.03 (×30) | 0.4 (×40) | 0.57 (×0.58) |"]
    assert "| agent | seed | actor target | actor arm | actor background | critic target | critic arm | critic background |" in lines
    # A second task gets its own section, with its own regions (cartpole: the pole, the cart).
    pole = tmp_path / "cpu" / "saliency" / "dreamer" / "cartpole_swingup_subtle" / "seed0.png"
    pole.parent.mkdir(parents=True)
    plt.imsave(pole, np.zeros((20, 10, 3)))
    shares = {"pole": {"mass": 0.0011, "area": 0.00033, "ratio": 3.3}, "cart": {"mass": 0.2, "area": 0.02, "ratio": 10.0},
              "background": {"mass": 0.7989, "area": 0.97967, "ratio": 0.7989 / 0.97967}}
    pole.with_suffix(".json").write_text(json.dumps({"regions": {"names": ["pole", "cart", "background"],
                                                                 "mean": {"actor": shares, "critic": shares}}}))
    code, lines, err = run(capsys, "report", "saliency", "--scale", "cpu", "--root", tmp_path)
    assert code == 0, err
    assert lines.index("## reacher_subtle") < lines.index("## cartpole_swingup_subtle")
    for task in ("reacher_subtle", "cartpole_swingup_subtle"):  # every seed's picture of a task in one figure
        assert (tmp_path / "cpu" / "saliency" / "report" / f"saliency_{task}.png").is_file()
        assert f"![every picture of {task}: a row per agent, a column per seed](saliency_{task}.png)" in lines
    assert "| agent | seed | actor pole | actor cart | actor background | critic pole | critic cart | critic background |" in lines
    # A pole's share of the mass keeps its digits (two significant ones), not a fixed 0.00.
    assert "| DreamerV3 (decoder) | 0 | 0.0011 (×3.3) | 0.2 (×10) | 0.8 (×0.82) | 0.0011 (×3.3) | 0.2 (×10) | 0.8 (×0.82) |" in lines
    assert f"3 of {cpu_runs('saliency')} pictures" in "\n".join(lines)
