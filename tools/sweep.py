r"""Train over tasks × seeds: one SLURM job array, or N runs at once on this machine (paper §4's runs).

    python tools/sweep.py --tasks dmc --seeds 0,100,200,300,400 --slurm gpu --time 1440
    python tools/sweep.py --tasks dmc --seeds 0,100,200,300,400 --slurm gpu -- --obs state --steps 510000
    python tools/sweep.py --tasks walker_walk,cheetah_run --seeds 0,100 --local 2 -- --size debug
    python tools/sweep.py --tasks metaworld --seeds 0 --dry-run

Every job runs ``python train.py --task T --seed S --logdir ROOT/SUITE/T/seedS <train.py flags>``
(the flags after ``--`` are passed to every job; ``--task``, ``--seed`` and ``--logdir`` are the
sweep's). ``--tasks`` takes task names and suite names (``dmc``, ``dmc_subtle``, ``metaworld``:
the lists of ``envs.TASKS``), comma-separated. SUITE is ``--suite`` when given, otherwise the
suite the task belongs to (``dmc``, ``dmc_subtle``, ``metaworld``), with ``_proprio`` appended
for ``--obs state`` runs of DMC (``_state`` for other suites) so that pixel and state runs never
share a run folder: the README's layout, ``runs/dmc/walker_walk/seed0``,
``runs/dmc_proprio/walker_walk/seed0``.

**Finished runs are skipped**, so a sweep can be run again after anything went wrong: a run is
finished when its metrics.jsonl holds an ``eval/return`` at a frame ≥ the run's ``--steps``
(the flag passed after ``--``, else ``train.Config``'s default); a run folder that holds an
unfinished run is resumed by its job (train.py resumes a run folder from its checkpoint). Do not
rerun a sweep while its earlier jobs still train: two processes would write one run folder.
A run folder holding a run of another task, observation type, size or agent is an error before
anything is submitted (train.py would refuse to resume it).

**SLURM** (``--slurm PARTITION``): one job array over all jobs, built with submitit
(``--time`` minutes, ``--gpus``, ``--cpus``, ``--mem`` GB per job, ``--array-parallelism``).
Each job is a ``TrainRun`` (a submitit ``Checkpointable``). A job that reaches its time limit or
is preempted resumes when it is requeued: submitit asks SLURM for the preemption signal
(``USR2``) ``--signal-delay`` seconds before the time limit; ``TrainRun.checkpoint`` then sends
train.py one SIGTERM, waits for it to save its checkpoint and exit (exit code 143), and hands
submitit the same job, which SLURM requeues; the requeued job runs the same command, which
resumes from the checkpoint. A preemption that SLURM announces with SIGTERM reaches train.py
directly (SLURM signals every process of the job): it saves and stops, and the job, requeued by
SLURM, resumes the same way. train.py ignores the ``USR2`` that SLURM sends to all the job's
processes (only the job's own process acts on it). ``--max-timeouts`` bounds the requeues after
time limits (preemptions are not counted). Logs: ``ROOT/submitit/<job id>_0_log.{out,err}``.

**This machine** (``--local N``): N jobs at once, the next one started when one ends, through
submitit's ``LocalExecutor`` (each job in its own process, with the same ``TrainRun`` and
checkpoint-and-requeue path; ``--time``, when given, is a per-job limit after which the job
checkpoints and restarts itself, as on SLURM). The command waits for all jobs and prints each one
as it starts and ends. LocalExecutor sets ``CUDA_VISIBLE_DEVICES`` itself (empty when no GPU is
requested, which would hide the GPU from train.py): the sweep puts the variable back as it is in
the sweep's own environment, so every job sees the GPUs that ``python train.py`` would see.
Ctrl-C stops the jobs: each train.py saves a checkpoint and exits; run the same command again to
go on.

``--dry-run`` prints the jobs, one command line each, runnable from the current folder (and
skipped runs on stderr), and submits nothing. The run folders are only read by the sweep itself;
its jobs are the ones that write them.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

import submitit  # noqa: E402
from submitit.helpers import Checkpointable, DelayedSubmission  # noqa: E402

from tools import _common  # noqa: E402
from tools._common import ToolError  # noqa: E402

TRAIN = _common.REPO / "train.py"
SWEEP_FLAGS = ("--task", "--seed", "--logdir")  # set per job by the sweep
STOPPED_CODES = (128 + signal.SIGTERM, 128 + signal.SIGINT)  # train.py saved a checkpoint and stopped
LOCAL_NO_LIMIT_MIN = 60 * 24 * 365  # LocalExecutor always has a time limit; a year stands for none


def preemption_signal() -> int:
    """The signal submitit treats as "preempted or about to time out" (USR2 unless
    SUBMITIT_PREEMPT_SIGNAL names another)."""
    return getattr(signal, "SIG" + os.environ.get("SUBMITIT_PREEMPT_SIGNAL", "USR2"))


class TrainRun(Checkpointable):
    """One training run as a submitit job: ``command`` (train.py and its flags) run in ``cwd``.

    On the preemption/timeout signal submitit calls ``checkpoint``: train.py gets one SIGTERM,
    saves its checkpoint and exits; the same command is handed back for the requeued job, and
    rerunning it resumes the run. train.py is sent one stop signal (it ignores a repeated SIGTERM, but a
    second SIGINT makes it exit at once, without saving), so:

    - under SLURM, train.py stays in the job's process group and is never sent SIGTERM/SIGINT
      by this process, which SLURM signals together with every other process of the job;
    - elsewhere (LocalExecutor) train.py runs in its own session, out of reach of a terminal's
      Ctrl-C, and the first SIGTERM or SIGINT this process gets is passed on as one SIGTERM;
    - train.py ignores the preemption signal itself (SLURM sends it to every process of the job;
      its default action would kill train.py without a checkpoint).
    """

    def __init__(self, command, cwd: str, grace_s: float = 165.0):
        self.command = [str(part) for part in command]
        self.cwd = str(cwd)
        self.grace_s = float(grace_s)
        self._process = None
        self._waiter = None
        self._stop_sent = False

    def __getstate__(self):  # a running process does not travel with the pickled job
        return {"command": self.command, "cwd": self.cwd, "grace_s": self.grace_s}

    def __setstate__(self, state):
        self.__init__(**state)

    def __call__(self) -> str:
        under_slurm = os.environ.get("SUBMITIT_EXECUTOR") == "slurm"
        ignored = preemption_signal()

        def ignore_preemption_signal():  # in the child, between fork and exec: SIG_IGN survives exec
            signal.signal(ignored, signal.SIG_IGN)

        def on_stop(signum, frame):
            if under_slurm:
                self._stop_sent = True  # SLURM signalled train.py too: do not send a second signal
            else:
                self._stop()

        previous = {sig: signal.signal(sig, on_stop) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            print("running: " + shlex.join(self.command), flush=True)
            self._process = subprocess.Popen(self.command, cwd=self.cwd, preexec_fn=ignore_preemption_signal,
                                             start_new_session=not under_slurm)
            # A thread waits for train.py, so that the signal handler (checkpoint) can wait for it
            # too: Popen.wait holds a lock that a handler interrupting it could never take.
            self._waiter = threading.Thread(target=self._process.wait, daemon=True)
            self._waiter.start()
            while self._waiter.is_alive():
                self._waiter.join(0.5)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        code = self._process.returncode
        if code == 0:
            return f"finished: {shlex.join(self.command)}"
        if code in STOPPED_CODES:
            raise RuntimeError(f"train.py was stopped by a signal and saved its checkpoint (exit code {code}); "
                               "run the sweep again to resume it")
        raise RuntimeError(f"train.py exited with code {code} (2: bad input, 3: non-finite updates; "
                           "its message is in this job's log)")

    def _stop(self) -> None:
        """Send train.py one SIGTERM (it saves a checkpoint and exits), once."""
        if self._stop_sent or self._process is None or self._process.returncode is not None:
            return
        self._stop_sent = True
        try:
            os.kill(self._process.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass

    def checkpoint(self, *args, **kwargs) -> DelayedSubmission:
        """Called by submitit on the preemption/timeout signal: stop train.py (it checkpoints),
        wait up to ``grace_s`` for it, and return the same job for the requeue."""
        self._stop()
        if self._waiter is not None:
            self._waiter.join(self.grace_s)
            if self._waiter.is_alive():
                print(f"train.py is still saving after {self.grace_s:.0f} s; requeueing anyway (the requeued "
                      "job resumes from the last complete checkpoint)", file=sys.stderr, flush=True)
        return DelayedSubmission(TrainRun(self.command, self.cwd, self.grace_s))


# ------------------------------------------------------------------------------------ jobs
@dataclass
class Job:
    task: str
    seed: int
    logdir: str  # as given on the command line (relative to the current folder, or absolute)
    args: list  # train.py's arguments
    config: dict  # the run's train.Config as train.py will build it from args

    def shown(self) -> str:
        """The job as one command line, runnable from the current folder."""
        try:
            train = os.path.relpath(TRAIN)
        except ValueError:
            train = str(TRAIN)
        return shlex.join(["python", train, *self.args])

    def command(self) -> list:
        return [sys.executable, str(TRAIN), *self.args]


def import_train():
    """train.py's module (``Config``, ``parse_args``, ``check_config``), nothing rendered."""
    _common.import_envs_quietly()  # train imports envs: no backend probing
    import train
    return train


def parse_list(text: str, what: str) -> list:
    items = [item.strip() for item in text.split(",")]
    if not text.strip() or not all(items):
        raise ToolError(f"--{what} expects a comma-separated list, got {text!r}")
    return list(dict.fromkeys(items))  # in order, each once


def expand_tasks(text: str, envs) -> list:
    """[(task, suite or None)]: suite names expand to their ``envs.TASKS`` lists (the suite
    recorded); task names are kept as given (checked later by train.check_config)."""
    tasks = []
    for item in parse_list(text, "tasks"):
        if item in envs.TASKS:
            tasks += [(task, item) for task in envs.TASKS[item]]
        else:
            tasks.append((item, None))
    seen, unique = set(), []
    for task, suite in tasks:
        if task not in seen:
            seen.add(task)
            unique.append((task, suite))
    return unique


def suite_folder(task: str, listed_suite: str | None, obs: str, envs) -> str:
    """The runs' suite folder: the suite named in --tasks, else the task's own suite; state runs
    of DMC go to ``dmc_proprio`` (other suites ``<suite>_state``)."""
    suite = listed_suite or envs.check_task(task)
    if obs == "state":
        suite = "dmc_proprio" if suite == "dmc" else f"{suite}_state"
    return suite


def check_train_flags(flags: list) -> None:
    for flag in flags:
        for own in SWEEP_FLAGS:
            if flag == own or flag.startswith(own + "="):
                raise ToolError(f"{own} is set by the sweep for every job: use --tasks/--seeds (and --root, --suite "
                                "for the run folders), not a train.py flag")
        if flag in ("-h", "--help", "--list-tasks"):
            raise ToolError(f"{flag} is not a training flag (see `python train.py {flag}`)")


def make_jobs(tasks_text: str, seeds_text: str, flags: list, root: str, suite: str | None,
              layout: tuple = ("{suite}", "{task}", "seed{seed}"), check_folders: bool = True) -> list:
    """The sweep's jobs, each checked by train.py's own parser and config checks (bad flags,
    unknown tasks and impossible values are errors here, before anything is submitted).

    ``layout``: the run folder's parts below ``root`` (``{suite}``, ``{task}`` and ``{seed}``
    filled in; the sweep's own ROOT/SUITE/T/seedS by default). train.py's parser runs once per
    task: the seeds of a task differ in ``seed`` and ``logdir`` only, set in its Config directly.
    ``check_folders``: refuse folders that hold a run of another configuration (``check_existing``)."""
    check_train_flags(flags)
    envs = _common.import_envs_quietly()
    train = import_train()
    try:
        seeds = [int(seed) for seed in parse_list(seeds_text, "seeds")]
    except ValueError:
        raise ToolError(f"--seeds expects comma-separated integers, got {seeds_text!r}") from None
    jobs = []
    for task, listed_suite in expand_tasks(tasks_text, envs):
        try:
            with _common.no_rendering():
                cfg = train.parse_args(["--task", task, "--seed", str(seeds[0])] + flags)
                train.check_config(cfg, train.MODEL_FIELDS)
                folder = suite or suite_folder(task, listed_suite, cfg.obs, envs)
        except (train.ConfigError, ValueError) as exc:
            raise ToolError(f"train.py would refuse {task} (seed {seeds[0]}): {exc}") from None
        for seed in seeds:
            logdir = os.path.join(root, *(part.format(suite=folder, task=task, seed=seed) for part in layout))
            args = ["--task", task, "--seed", str(seed), "--logdir", logdir]
            config = dataclasses.asdict(dataclasses.replace(cfg, seed=seed, logdir=logdir))
            jobs.append(Job(task, seed, logdir, args + flags, config))
    if check_folders:
        check_existing(jobs, train)
    return jobs


def check_existing(jobs: list, train) -> None:
    """A run folder that holds a run of another configuration (one train.py cannot resume with
    these flags) is an error, named with the settings that differ."""
    must_match = getattr(train, "RESUME_MUST_MATCH", ("task", "obs", "size", "rep_loss"))
    for job in jobs:
        path = Path(job.logdir) / _common.CONFIG
        if not path.is_file():
            continue
        old, new = _common.read_config(Path(job.logdir)), job.config
        differ = [name for name in must_match if name in old and old[name] != new.get(name)]
        if differ:
            raise ToolError(f"{job.logdir} holds a run with " + ", ".join(f"{name}={old[name]}" for name in differ)
                            + "; this sweep asks " + ", ".join(f"{name}={new.get(name)}" for name in differ)
                            + ": choose another --root or --suite")


def split_finished(jobs: list) -> tuple:
    """(to run, finished) by ``_common.is_finished`` (eval/return at a frame ≥ --steps)."""
    todo, done = [], []
    for job in jobs:
        (done if _common.is_finished(Path(job.logdir), job.config["steps"]) else todo).append(job)
    return todo, done


# ------------------------------------------------------------------------------------ running
def local_setup(parallel: int = 1) -> list:
    """Shell lines run before each LocalExecutor job: CUDA_VISIBLE_DEVICES as in this process
    (LocalExecutor overwrites it: empty when no GPUs are requested), and OMP_NUM_THREADS = the
    cores shared out among the ``parallel`` jobs (unless set already): two 2-thread updates on two
    cores spin against each other, and a small update then runs several times slower."""
    value = os.environ.get("CUDA_VISIBLE_DEVICES")
    lines = ["unset CUDA_VISIBLE_DEVICES"] if value is None else [f"export CUDA_VISIBLE_DEVICES={shlex.quote(value)}"]
    return lines + [f"export OMP_NUM_THREADS={shlex.quote(local_threads(parallel))}"]


def local_threads(parallel: int) -> str:
    """Each local job's OMP_NUM_THREADS: the user's, or the cores shared out among ``parallel`` jobs."""
    return os.environ.get("OMP_NUM_THREADS") or str(max(1, (os.cpu_count() or 1) // max(1, parallel)))


def busy_cores_note(parallel: int) -> str | None:
    """A note when the jobs' threads (``local_setup``'s OMP_NUM_THREADS × ``parallel``) take every
    core while other work already keeps one busy (the 1-minute load average ≥ 1): two sweeps of
    ``--local 1`` side by side on two cores ran at 2-thread updates each and made about a fifth
    of the frames per second of one sweep of ``--local 2``. None otherwise."""
    cores = os.cpu_count() or 1
    value = local_threads(parallel)
    threads = int(value) if value.isdigit() else 1
    load = os.getloadavg()[0]
    if cores < 2 or threads * parallel < cores or load < 1.0:
        return None
    return (f"note: the CPU is already busy (load {load:.1f} on {cores} cores) and these {parallel} job(s) at "
            f"once take {threads} thread(s) each, every core; beside that work each runs several times slower: "
            f"run all the jobs in one command with --local N, or give these fewer threads (OMP_NUM_THREADS=1) "
            f"or fewer jobs at once")


def run_local(jobs: list, parallel: int, folder: Path, time_min: float | None, signal_delay: int,
              max_timeouts: int, poll_s: float = 1.0) -> int:
    """Run the jobs through submitit's LocalExecutor, ``parallel`` at once; 0 when all finished."""
    note = busy_cores_note(parallel)
    if note:
        print(note, file=sys.stderr, flush=True)
    executor = submitit.LocalExecutor(folder=str(folder), max_num_timeout=max_timeouts)
    executor.update_parameters(timeout_min=time_min or LOCAL_NO_LIMIT_MIN, signal_delay_s=signal_delay,
                               setup=local_setup(parallel))
    grace = max(5, signal_delay - 15)
    pending, running, failed = list(jobs), [], []
    try:
        while pending or running:
            while pending and len(running) < parallel:
                job = pending.pop(0)
                handle = executor.submit(TrainRun(job.command(), os.getcwd(), grace))
                running.append((job, handle))
                print(f"started  {job.task} seed {job.seed}: {job.logdir} (log {handle.paths.stderr})", flush=True)
            time.sleep(poll_s)
            for job, handle in list(running):
                if not handle.done():
                    continue
                running.remove((job, handle))
                try:
                    handle.result()
                    print(f"finished {job.task} seed {job.seed}: {job.logdir}", flush=True)
                except Exception as exc:  # the job's exception, or submitit's when the job died
                    reason = failure_reason(exc)
                    failed.append(job)
                    print(f"failed   {job.task} seed {job.seed}: {job.logdir}: {reason.strip()} "
                          f"(log {handle.paths.stderr})", flush=True)
    except KeyboardInterrupt:
        print(f"\ninterrupted: the {len(running)} running job(s) save a checkpoint and stop; "
              "run the same command again to resume", file=sys.stderr)
        return 130
    if failed:
        print(f"error: {len(failed)} of {len(jobs)} job(s) failed: "
              + ", ".join(f"{job.task} seed {job.seed}" for job in failed), file=sys.stderr)
        return 1
    return 0


def failure_reason(exc: Exception) -> str:
    """One line for a failed job: the last line of the job's traceback (submitit's FailedJobError
    puts it between two dashed rules, followed by the log paths), else the error's last line."""
    lines = [line.strip() for line in str(exc).strip().splitlines()]
    rules = [index for index, line in enumerate(lines) if line and set(line) == {"-"}]
    if len(rules) >= 2:
        lines = lines[rules[0] + 1:rules[1]]
    return next((line for line in reversed(lines) if line), type(exc).__name__)


def submit_slurm(jobs: list, args, folder: Path) -> list:
    """One SLURM job array of TrainRun jobs; returns submitit's job handles."""
    for tool in ("sbatch", "srun"):
        if shutil.which(tool) is None:
            raise ToolError(f"`{tool}` not found: --slurm needs a SLURM login node (use --local N here, "
                            "or --dry-run to list the jobs)")
    executor = submitit.SlurmExecutor(folder=str(folder), max_num_timeout=args.max_timeouts)
    memory = f"{int(args.mem)}GB" if args.mem == int(args.mem) else f"{math.ceil(args.mem * 1024)}MB"
    parameters = dict(partition=args.slurm, time=math.ceil(args.time or 1440), nodes=1, ntasks_per_node=1,
                      cpus_per_task=args.cpus, mem=memory, signal_delay_s=args.signal_delay,
                      array_parallelism=args.array_parallelism or len(jobs), job_name="r2dreamer-sweep")
    if args.gpus:
        parameters["gpus_per_node"] = args.gpus
    executor.update_parameters(**parameters)
    grace = max(5, args.signal_delay - 15)
    return executor.submit_array([TrainRun(job.command(), os.getcwd(), grace) for job in jobs])


# ------------------------------------------------------------------------------------ main
def parse_args(argv):
    parser = _common.ArgumentParser(
        prog="python tools/sweep.py",
        usage="python tools/sweep.py --tasks A,B --seeds 0,100 [--suite NAME] [--root DIR] "
              "[--slurm PARTITION | --local N] [--dry-run] [options] [-- <train.py flags>]",
        description="Run train.py over tasks × seeds: one SLURM job array (submitit), or N runs at once on this "
                    "machine. Finished runs are skipped; unfinished ones resume from their checkpoint.",
        epilog="Each job: python train.py --task T --seed S --logdir ROOT/SUITE/T/seedS <train.py flags>. "
               "Flags after -- go to every job.")
    parser.add_argument("--tasks", required=True,
                        help="comma-separated task names and/or suite names (dmc, dmc_subtle, metaworld)")
    parser.add_argument("--seeds", required=True, help="comma-separated seeds, e.g. 0,100,200,300,400")
    parser.add_argument("--suite", default=None,
                        help="run-folder name between ROOT and the task (default: the task's suite; "
                             "dmc_proprio for --obs state DMC runs)")
    parser.add_argument("--root", default="runs", help="folder of the run folders (default runs)")
    parser.add_argument("--dry-run", action="store_true", help="print the jobs (one command line each); submit nothing")
    add_runner_options(parser)
    args = parser.parse_args(argv)
    check_runner_options(args, args.dry_run)
    if args.suite is not None and (not args.suite or os.sep in args.suite or args.suite in (".", "..")):
        raise ToolError(f"--suite must be a plain folder name, got {args.suite!r}")
    return args


def add_runner_options(parser) -> None:
    """Where and how the jobs run: ``--slurm PARTITION`` or ``--local N`` and their knobs (also
    the options of tools/experiments.py)."""
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--slurm", metavar="PARTITION", help="submit one SLURM job array to this partition")
    mode.add_argument("--local", type=int, metavar="N", help="run here, N jobs at once (waits for all)")
    parser.add_argument("--time", type=float, default=None, metavar="MINUTES",
                        help="time limit per job in minutes (SLURM --time, default 1440; locally none unless "
                             "given); a job that reaches it checkpoints and is requeued")
    parser.add_argument("--gpus", type=int, default=1, help="GPUs per SLURM job (default 1; 0 for none)")
    parser.add_argument("--cpus", type=int, default=16, help="CPUs per SLURM job (default 16, one per env)")
    parser.add_argument("--mem", type=float, default=64, metavar="GB", help="host memory per SLURM job in GB (default 64)")
    parser.add_argument("--array-parallelism", type=int, default=None, metavar="N",
                        help="at most N array jobs at once on SLURM (default: all)")
    parser.add_argument("--signal-delay", type=int, default=180, metavar="SECONDS",
                        help="the checkpoint signal comes this long before the time limit (default 180; "
                             "train.py gets this minus 15 s to save)")
    parser.add_argument("--max-timeouts", type=int, default=3, metavar="N",
                        help="requeues after reaching the time limit, at most (default 3; preemptions do not count)")


def check_runner_options(args, dry_run: bool) -> None:
    """One ToolError for a runner option that cannot work (``add_runner_options``'s)."""
    if args.local is not None and args.local < 1:
        raise ToolError(f"--local expects a positive number of jobs at once, got {args.local}")
    if args.time is not None and args.time <= 0:
        raise ToolError(f"--time must be a positive number of minutes, got {args.time:g}")
    for name in ("gpus", "max_timeouts"):
        if getattr(args, name) < 0:
            raise ToolError(f"--{name.replace('_', '-')} must not be negative")
    for name in ("cpus", "mem", "signal_delay"):
        if getattr(args, name) <= 0:
            raise ToolError(f"--{name.replace('_', '-')} must be positive")
    if args.time is not None and args.time * 60 <= args.signal_delay:
        raise ToolError(f"--time {args.time:g} minutes leaves no time before the checkpoint signal, which comes "
                        f"--signal-delay {args.signal_delay} s before the limit")
    if args.array_parallelism is not None and args.array_parallelism < 1:
        raise ToolError("--array-parallelism must be positive")
    if not (args.slurm or args.local or dry_run):
        raise ToolError("choose where to run: --slurm PARTITION or --local N (or --dry-run to list the jobs)")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    flags = []
    if "--" in argv:
        split = argv.index("--")
        argv, flags = argv[:split], argv[split + 1:]
    args = parse_args(argv)
    jobs = make_jobs(args.tasks, args.seeds, flags, args.root, args.suite)
    todo, done = split_finished(jobs)
    for job in done:
        print(f"skip {job.logdir}: finished (eval/return at frame ≥ {job.config['steps']:,})", file=sys.stderr)
    if args.dry_run:
        for job in todo:
            print(job.shown())
        where = f" on SLURM partition {args.slurm}" if args.slurm else f", {args.local} at once here" if args.local else ""
        print(f"{len(todo)} job(s) to run{where}, {len(done)} finished run(s) skipped; dry run: nothing submitted",
              file=sys.stderr)
        return 0
    if not todo:
        print(f"nothing to do: all {len(jobs)} run(s) are finished", file=sys.stderr)
        return 0
    folder = Path(args.root) / "submitit"
    if args.slurm:
        handles = submit_slurm(todo, args, folder)
        for job, handle in zip(todo, handles):
            print(f"submitted {handle.job_id}: {job.task} seed {job.seed} → {job.logdir}")
        print(f"{len(todo)} job(s) in one array on {args.slurm} ({len(done)} finished skipped); "
              f"logs in {folder}", file=sys.stderr)
        return 0
    print(f"{len(todo)} job(s), {args.local} at once ({len(done)} finished skipped); logs in {folder}", file=sys.stderr)
    return run_local(todo, args.local, folder, args.time, args.signal_delay, args.max_timeouts)


if __name__ == "__main__":
    sys.exit(_common.run_tool(main))
