"""tools/sweep.py: the jobs (dry run), skipping finished runs, bad input, the SLURM array, and the
checkpoint-and-requeue path of TrainRun through submitit's LocalExecutor (a stand-in trainer),
plus one slow test with two tiny real runs at once."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from tools import sweep

ROOT = Path(__file__).resolve().parent.parent
SWEEP = [sys.executable, str(ROOT / "tools" / "sweep.py")]

# A stand-in for train.py with its signal behaviour: ignores nothing itself (the preemption
# signal it sends itself at start must have been set to ignored by TrainRun), counts SIGTERMs for
# one second after the first, then "saves" and exits 143; started again after a save it "resumes"
# and exits 0.
FAKE_TRAIN = textwrap.dedent("""
    import os, pathlib, signal, sys, time
    state = pathlib.Path(sys.argv[1])
    def note(text):
        with open(state / "log", "a") as handle:
            handle.write(text + "\\n")
    os.kill(os.getpid(), signal.SIGUSR2)
    if (state / "saved").exists():
        note("resumed")
        sys.exit(0)
    note("started")
    received = []
    signal.signal(signal.SIGTERM, lambda *_: received.append(1))
    signal.signal(signal.SIGINT, lambda *_: received.append(1))
    for _ in range(1200):
        if received:
            time.sleep(1.0)
            (state / "saved").write_text("x")
            note(f"saved after {len(received)} signal(s)")
            sys.exit(143)
        time.sleep(0.05)
    note("never stopped")
    sys.exit(1)
""")


def run_sweep(*args, env=None):
    return subprocess.run(SWEEP + [str(arg) for arg in args], capture_output=True, text=True, cwd=ROOT,
                          timeout=600, env=env)


def make_run(logdir: Path, task: str, records: list, **config):
    logdir.mkdir(parents=True)
    (logdir / "config.json").write_text(json.dumps({"task": task, "obs": "pixels", "size": "12M", "rep_loss": "r2",
                                                    **config}))
    (logdir / "metrics.jsonl").write_text("".join(json.dumps(record) + "\n" for record in records))


def wait_for(path: Path, text: str, seconds: float = 60.0) -> None:
    deadline = time.time() + seconds
    while time.time() < deadline:
        if path.exists() and text in path.read_text():
            return
        time.sleep(0.1)
    raise AssertionError(f"{text!r} not in {path} after {seconds} s")


# ------------------------------------------------------------------------------------ jobs
def test_dry_run_prints_one_command_per_task_and_seed(tmp_path):
    root = tmp_path / "runs"
    result = run_sweep("--tasks", "walker_walk,cheetah_run", "--seeds", "0,100", "--root", root, "--dry-run",
                       "--", "--size", "debug", "--steps", "2e4")
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == [
        f"python train.py --task {task} --seed {seed} --logdir {root}/dmc/{task}/seed{seed} --size debug --steps 2e4"
        for task in ("walker_walk", "cheetah_run") for seed in (0, 100)]
    assert "4 job(s) to run" in result.stderr and "nothing submitted" in result.stderr
    assert not root.exists()  # nothing written


def test_suite_names_expand_and_state_runs_get_their_own_folder(tmp_path):
    result = run_sweep("--tasks", "dmc_subtle", "--seeds", "7", "--root", "r", "--dry-run", "--", "--obs", "state")
    assert result.returncode == 0, result.stderr
    assert [line.split()[3] for line in result.stdout.splitlines()] == [
        "ball_in_cup_catch_subtle", "cartpole_swingup_subtle", "finger_turn_subtle", "point_mass_subtle",
        "reacher_subtle"]
    assert result.stdout.splitlines()[0].split()[6:9] == ["--logdir", "r/dmc_subtle_state/ball_in_cup_catch_subtle/seed7", "--obs"]
    result = run_sweep("--tasks", "dmc,metaworld", "--seeds", "0", "--root", "r", "--dry-run", "--", "--obs", "state")
    lines = result.stdout.splitlines()
    assert len(lines) == 20 + 50
    assert lines[0].split()[7] == "r/dmc_proprio/acrobot_swingup/seed0"
    assert lines[-1].split()[7] == "r/metaworld_state/mw_window-close/seed0"
    result = run_sweep("--tasks", "walker_walk", "--seeds", "0", "--suite", "mine", "--root", "r", "--dry-run")
    assert result.stdout.split()[7] == "r/mine/walker_walk/seed0"


def test_finished_runs_are_skipped(tmp_path):
    root = tmp_path / "runs"
    # --steps 600: seed0 evaluated at 600 (finished), seed1 only up to 300, seed2 has an episode
    # record at 600 but no evaluation there, seed3 has no metrics.jsonl records at all
    make_run(root / "dmc/walker_walk/seed0", "walker_walk", [{"step": 0, "eval/return": 1}, {"step": 600, "eval/return": 2}])
    make_run(root / "dmc/walker_walk/seed1", "walker_walk", [{"step": 0, "eval/return": 1}, {"step": 300, "eval/return": 2}])
    make_run(root / "dmc/walker_walk/seed2", "walker_walk", [{"step": 300, "eval/return": 1}, {"step": 600, "episode/return": 2}])
    make_run(root / "dmc/walker_walk/seed3", "walker_walk", [])
    result = run_sweep("--tasks", "walker_walk", "--seeds", "0,1,2,3,4", "--root", root, "--dry-run", "--", "--steps", "600")
    assert result.returncode == 0, result.stderr
    assert [line.split()[5] for line in result.stdout.splitlines()] == ["1", "2", "3", "4"]
    assert f"skip {root}/dmc/walker_walk/seed0: finished" in result.stderr
    # without --steps the run's steps are train.Config's default (1,010,000): seed0 is not finished
    result = run_sweep("--tasks", "walker_walk", "--seeds", "0", "--root", root, "--dry-run")
    assert len(result.stdout.splitlines()) == 1


def test_finished_reads_train_config_default(tmp_path):
    import train
    assert train.Config.steps == 1_010_000
    logdir = tmp_path / "run"
    make_run(logdir, "walker_walk", [{"step": 1_000_000, "eval/return": 5}])
    assert not sweep._common.is_finished(logdir, train.Config.steps)
    with open(logdir / "metrics.jsonl", "a") as handle:
        handle.write(json.dumps({"step": 1_010_000, "eval/return": 6}) + "\n")
    assert sweep._common.is_finished(logdir, train.Config.steps)


def test_tasks_list_without_rendering():
    """Reading envs.TASKS and checking the jobs loads no OpenGL library and sets no MUJOCO_GL, also
    for a dm_control task outside the lists (looking it up imports dm_control, which, left to
    itself, picks a backend and loads libEGL and libGL)."""
    code = textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {str(ROOT)!r})
        from tools import sweep
        jobs = sweep.make_jobs("dmc,metaworld,hopper_stand,cartpole_two_poles", "0", ["--size", "debug"], "runs", None)
        maps = open("/proc/self/maps").read()
        print(len(jobs), os.environ.get("MUJOCO_GL"), "libEGL" in maps, "libGL" in maps, "OSMesa" in maps,
              "OpenGL" in sys.modules)
    """)
    env = {key: value for key, value in os.environ.items() if key != "MUJOCO_GL"}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 0, result.stderr
    # 20 + 50 + cartpole_two_poles (hopper_stand is in dmc already)
    assert result.stdout.split() == ["71", "None", "False", "False", "False", "False"]


# ------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("args, message", [
    (["--tasks", "walker_wlak", "--seeds", "0", "--dry-run"], "unknown task 'walker_wlak'; did you mean walker_walk"),
    (["--tasks", "walker_walk", "--seeds", "0,a", "--dry-run"], "--seeds expects comma-separated integers"),
    (["--tasks", "walker_walk", "--seeds", "", "--dry-run"], "--seeds expects a comma-separated list"),
    (["--tasks", "walker_walk", "--seeds", "0"], "choose where to run"),
    (["--tasks", "walker_walk", "--seeds", "0", "--local", "0"], "--local expects a positive number"),
    (["--tasks", "walker_walk", "--seeds", "0", "--local", "1", "--slurm", "gpu"], "not allowed with argument"),
    (["--tasks", "walker_walk", "--seeds", "0", "--dry-run", "--", "--seed", "3"], "--seed is set by the sweep"),
    (["--tasks", "walker_walk", "--seeds", "0", "--dry-run", "--", "--logdir=x"], "--logdir is set by the sweep"),
    (["--tasks", "walker_walk", "--seeds", "0", "--dry-run", "--", "--bogus"], "unrecognized arguments: --bogus"),
    (["--tasks", "walker_walk", "--seeds", "0", "--dry-run", "--", "--steps", "-5"], "--steps must be a positive"),
    (["--seeds", "0", "--dry-run"], "the following arguments are required: --tasks"),
    (["--tasks", "walker_walk", "--seeds", "0", "--local", "1", "--time", "2"], "leaves no time before the checkpoint"),
    (["--tasks", "walker_walk", "--seeds", "0", "--dry-run", "--suite", "a/b"], "--suite must be a plain folder"),
])
def test_bad_input_is_one_error_line_and_exit_code_2(args, message, tmp_path):
    result = run_sweep("--root", tmp_path / "runs", *args)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], result.stderr
    assert result.stdout == "" and not (tmp_path / "runs").exists()


def test_a_folder_holding_another_run_is_an_error(tmp_path):
    root = tmp_path / "runs"
    make_run(root / "mine/walker_walk/seed0", "walker_walk", [{"step": 0, "eval/return": 1}], obs="pixels")
    before = (root / "mine/walker_walk/seed0/metrics.jsonl").read_bytes()
    result = run_sweep("--tasks", "walker_walk", "--seeds", "0", "--suite", "mine", "--root", root, "--dry-run",
                       "--", "--obs", "state", "--size", "12M")
    assert result.returncode == 2
    assert result.stderr.strip() == (f"error: {root}/mine/walker_walk/seed0 holds a run with obs=pixels; this sweep "
                                     "asks obs=state: choose another --root or --suite")
    assert (root / "mine/walker_walk/seed0/metrics.jsonl").read_bytes() == before


def test_slurm_without_sbatch_is_an_error(tmp_path):
    env = {**os.environ, "PATH": str(tmp_path)}  # no sbatch, no srun
    result = subprocess.run(SWEEP + ["--tasks", "walker_walk", "--seeds", "0", "--slurm", "gpu",
                                     "--root", str(tmp_path / "runs")], capture_output=True, text=True, cwd=ROOT,
                            env=env, timeout=120)
    assert result.returncode == 2
    assert result.stderr.strip().startswith("error: `sbatch` not found: --slurm needs a SLURM login node")


def test_help():
    result = run_sweep("--help")
    assert result.returncode == 0
    for flag in ("--tasks", "--seeds", "--suite", "--slurm", "--local", "--dry-run", "--time", "--gpus", "--cpus", "--mem"):
        assert flag in result.stdout


# ------------------------------------------------------------------------------------ SLURM
def test_slurm_submits_one_array_of_checkpointable_jobs(tmp_path):
    """A stand-in sbatch records the submission file; the pickled jobs hold the train.py commands."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "sbatch").write_text(f'#!/bin/sh\ncp "$1" {tmp_path}/sbatch.sh\necho "Submitted batch job 4242"\n')
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 0\n")
    for tool in ("sbatch", "srun"):
        (bin_dir / tool).chmod(0o755)
    root = tmp_path / "runs"
    make_run(root / "dmc/cheetah_run/seed1", "cheetah_run", [{"step": 1_010_000, "eval/return": 3}],
             size="debug")  # finished
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"}
    result = run_sweep("--tasks", "walker_walk,cheetah_run", "--seeds", "0,1", "--root", root, "--slurm", "gpu",
                       "--time", "90", "--gpus", "2", "--cpus", "8", "--mem", "32", "--array-parallelism", "2",
                       "--", "--size", "debug", env=env)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == [
        f"submitted 4242_0: walker_walk seed 0 → {root}/dmc/walker_walk/seed0",
        f"submitted 4242_1: walker_walk seed 1 → {root}/dmc/walker_walk/seed1",
        f"submitted 4242_2: cheetah_run seed 0 → {root}/dmc/cheetah_run/seed0"]
    script = (tmp_path / "sbatch.sh").read_text().splitlines()
    for line in ("#SBATCH --array=0-2%2", "#SBATCH --partition=gpu", "#SBATCH --time=90", "#SBATCH --gpus-per-node=2",
                 "#SBATCH --cpus-per-task=8", "#SBATCH --mem=32GB", "#SBATCH --signal=USR2@180",
                 "export SUBMITIT_EXECUTOR=slurm"):
        assert line in script
    from submitit.core.utils import DelayedSubmission
    for index, (task, seed) in enumerate([("walker_walk", 0), ("walker_walk", 1), ("cheetah_run", 0)]):
        job = DelayedSubmission.load(root / "submitit" / f"4242_{index}_submitted.pkl").function
        assert job.command[1:] == [str(ROOT / "train.py"), "--task", task, "--seed", str(seed), "--logdir",
                                   f"{root}/dmc/{task}/seed{seed}", "--size", "debug"]
        assert job.grace_s == 165 and hasattr(job, "checkpoint")
        again = job.checkpoint().function  # what a requeued job runs: the same command
        assert type(again) is type(job) and again.command == job.command


# ------------------------------------------------------------------------------------ TrainRun
class StandIn:
    """A job for run_local whose command is the stand-in trainer."""

    task, seed = "fake", 0

    def __init__(self, state: Path):
        self.logdir = str(state)
        self.script = state / "fake_train.py"
        self.script.write_text(FAKE_TRAIN)

    def command(self):
        return [sys.executable, str(self.script), self.logdir]


def test_time_limit_checkpoints_and_the_requeued_job_resumes(tmp_path, monkeypatch):
    """LocalExecutor sends the preemption signal (USR2) 20 s before a 30 s limit: TrainRun stops
    the trainer with one SIGTERM, waits for it to save, and submitit requeues the same job, which
    starts the trainer again; it ignores the USR2 it sends itself."""
    monkeypatch.chdir(ROOT)
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    job = StandIn(tmp_path)
    code = sweep.run_local([job], 1, tmp_path / "submitit", time_min=0.5, signal_delay=20, max_timeouts=3, poll_s=0.2)
    assert code == 0
    assert (tmp_path / "log").read_text().splitlines() == ["started", "saved after 1 signal(s)", "resumed"]
    logs = "".join(path.read_text() for path in (tmp_path / "submitit").glob("*_log.*"))
    assert "Calling checkpoint method" in logs and "Requeued job" in logs


def test_stop_signals_reach_the_trainer_exactly_once(tmp_path):
    """Ctrl-C at a terminal (SIGINT to the process group), then SIGTERM and SIGINT to the job: the
    trainer gets one SIGTERM (a second SIGINT would stop train.py without a checkpoint)."""
    job = StandIn(tmp_path)
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        from tools.sweep import TrainRun
        try:
            TrainRun({job.command()!r}, {str(tmp_path)!r}, 5)()
        except RuntimeError as exc:
            print("raised:", exc)
    """)
    env = {key: value for key, value in os.environ.items() if key != "SUBMITIT_EXECUTOR"}
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                               start_new_session=True, env=env)
    try:
        wait_for(tmp_path / "log", "started")
        os.killpg(process.pid, signal.SIGINT)
        process.send_signal(signal.SIGTERM)
        process.send_signal(signal.SIGINT)
        out, _ = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert (tmp_path / "log").read_text().splitlines() == ["started", "saved after 1 signal(s)"]
    assert out.strip().splitlines()[-1].startswith(
        "raised: train.py was stopped by a signal and saved its checkpoint (exit code 143)")


def test_a_failing_run_is_reported_and_the_exit_code_is_1(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    monkeypatch.setenv("PYTHONPATH", str(ROOT))

    class Failing(StandIn):
        def command(self):
            return [sys.executable, "-c", "import sys; sys.exit(3)"]

    code = sweep.run_local([Failing(tmp_path)], 1, tmp_path / "submitit", time_min=None, signal_delay=30,
                           max_timeouts=3, poll_s=0.2)
    assert code == 1
    out, err = capsys.readouterr()
    [line] = [line for line in out.splitlines() if line.startswith("failed")]
    assert line.startswith(f"failed   fake seed 0: {tmp_path}: RuntimeError: train.py exited with code 3 (2: bad input")
    assert "error: 1 of 1 job(s) failed: fake seed 0" in err


# ------------------------------------------------------------------------------------ real runs
@pytest.mark.slow
def test_local_sweep_of_two_tiny_real_runs_then_nothing_to_do(tmp_path):
    root = tmp_path / "runs"
    flags = ["--size", "debug", "--envs", "1", "--steps", "200", "--eval-every", "100", "--eval-episodes", "1",
             "--batch-size", "2", "--batch-length", "8", "--train-ratio", "8"]
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    result = run_sweep("--tasks", "synthetic_dot", "--seeds", "0,1", "--root", root, "--local", "2", "--", *flags, env=env)
    assert result.returncode == 0, result.stdout + result.stderr
    for seed in (0, 1):
        logdir = root / "synthetic" / "synthetic_dot" / f"seed{seed}"
        records = [json.loads(line) for line in (logdir / "metrics.jsonl").read_text().splitlines()]
        assert [record["step"] for record in records if "eval/return" in record] == [0, 100, 200]
        assert json.loads((logdir / "config.json").read_text())["seed"] == seed
        assert f"finished synthetic_dot seed {seed}" in result.stdout
    again = run_sweep("--tasks", "synthetic_dot", "--seeds", "0,1", "--root", root, "--local", "2", "--", *flags)
    assert again.returncode == 0 and again.stdout == ""
    assert "nothing to do: all 2 run(s) are finished" in again.stderr


def test_the_cpu_recipe_takes_the_thread_share_its_runner_exports():
    """The cpu recipe sets no thread count of its own, so a run of --local N has the
    OMP_NUM_THREADS that local_setup exports (torch reads it when it loads) and a run alone one
    thread per core (docs/speed.md: two 2-thread runs side by side on 2 cores are 2x slower)."""
    code = ("import torch, train; cfg = train.parse_args(['--recipe', 'cpu']); "
            "assert cfg.threads == 0, cfg.threads; print(torch.get_num_threads())")
    shared = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert shared.returncode == 0, shared.stderr
    assert shared.stdout.strip() == "1"


def test_local_jobs_share_the_cores_out(monkeypatch):
    """--local N: each job's torch gets cores / N threads (an OMP_NUM_THREADS set by the user stays)."""
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    assert "export OMP_NUM_THREADS=2" in sweep.local_setup(2)
    assert "export OMP_NUM_THREADS=1" in sweep.local_setup(8)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert "export OMP_NUM_THREADS=3" in sweep.local_setup(2)


def test_a_busy_cpu_gets_a_note_when_the_jobs_take_every_core(monkeypatch):
    """Two --local 1 sweeps side by side on 2 cores each run 2-thread jobs: the second is told."""
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    monkeypatch.setattr(os, "getloadavg", lambda: (1.6, 1.0, 0.5))
    note = sweep.busy_cores_note(1)
    assert note.startswith("note: the CPU is already busy (load 1.6 on 2 cores) and these 1 job(s) at once take "
                           "2 thread(s) each") and "OMP_NUM_THREADS=1" in note and "--local N" in note
    assert sweep.busy_cores_note(2) is not None  # 1 thread each, both cores
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert sweep.busy_cores_note(1) is None  # one thread beside the busy core
    monkeypatch.delenv("OMP_NUM_THREADS")
    monkeypatch.setattr(os, "getloadavg", lambda: (0.3, 1.0, 0.5))
    assert sweep.busy_cores_note(1) is None  # an idle machine
