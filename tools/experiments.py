r"""The paper's experiments, one command each, at the paper's scale or a CPU miniature; and their report.

    python tools/experiments.py list                                   # every experiment, its claim, its runs
    python tools/experiments.py dmc --scale paper --dry                # the 400 runs of the DMC comparison
    python tools/experiments.py subtle --scale paper --slurm gpu --time 1440
    python tools/experiments.py augmentation --scale cpu --local 2     # the CPU miniature, two runs at a time
    python tools/experiments.py report subtle --scale paper            # aggregate: markdown table + figures

**Experiments** (docs/experiments.md puts each beside the paper's claim): ``dmc`` (20 DMC tasks
from pixels), ``subtle`` (5 DMC-Subtle tasks), ``metaworld`` (50 Meta-World MT1 tasks, success
rate) compare R2-Dreamer with the decoder baseline (DreamerV3), Dreamer-InfoNCE and DreamerPro
(paper §4); ``augmentation`` trains R2-Dreamer with and without ``--augment shift`` and DreamerPro
with and without its own shift (``--shift-pad 0``: both of its views unshifted), ``batch`` trains
R2-Dreamer at B = 16 and B = 8 (paper §5); ``saliency`` runs ``tools/saliency.py`` on the trained
``subtle`` runs of reacher_subtle (the paper's saliency figure, §5; at the cpu scale also of
cartpole_swingup_subtle, the miniature's second task); ``speed`` runs
``tools/bench.py`` for the wall-clock comparison (§4). ``distracting`` (the 20 tasks of the
Distracting Control Suite, an optional extra; ``DISTRACTING_FLAGS``) trains R2-Dreamer, the
decoder baseline and R2-Dreamer with ``--augment shift`` under colour and camera distraction: the
question the paper's limitations leave open; ``atari100k`` (the 26 Atari 100k games, an optional
extra) runs R2-Dreamer and the decoder baseline with discrete actions as the official code does. ``ARMS`` lists every agent arm and its
train.py flags; DreamerPro's augmentation (two randomly shifted views, ±3 px) is part of
``--rep-loss dreamerpro`` itself (baselines/dreamerpro.py), so its arm needs no ``--augment``.

**Runs** are ``train.py`` runs launched through ``tools/sweep.py``'s machinery (its job checks,
SLURM job array or local runs, finished runs skipped, checkpoint-and-requeue on time limits and
preemption; run the same command again after anything went wrong). Run folders:

    ROOT/SCALE/EXPERIMENT/ARM/TASK/seedS        e.g. runs/experiments/paper/dmc/r2/walker_walk/seed0

with ROOT ``runs/experiments`` (``--root``). A run that an experiment listed earlier in
``EXPERIMENTS`` also trains (the same train.py configuration: task, seed, frames, every setting) is
that experiment's run and folder, trained once and read by both reports: augmentation's and
batch's R2-Dreamer runs on DMC tasks are dmc's (``shared FOLDER`` on stderr says which).
Saliency pictures go to ``ROOT/SCALE/saliency/ARM/TASK/seedS.png``, the benchmark to
``ROOT/SCALE/speed/bench.json``, submitit's logs to ``ROOT/SCALE/EXPERIMENT/submitit``.

**Scales.** ``--scale paper`` is the paper's protocol (§4): every task of the experiment,
1,010,000 frames, seeds 0, 100, 200, 300, 400, 10 evaluation episodes every 10,000 frames, the
12M model (train.py's defaults) — for a GPU cluster. ``--scale cpu`` is a miniature for this
project's 2-core CPU: the tasks, frames and agents of the ``CPU`` table below, seeds 0, 100, 200,
and train.py's ``--recipe cpu`` (the small model and CPU-friendly numbers). The tool prints every
difference from the paper at each cpu-scale invocation: the table's, and the settings of
``--recipe cpu`` as train.py's own parser gives them (compared field by field with the paper's).

``--dry`` prints one command line per run (runnable from the current folder) and the skipped
finished runs on stderr, and starts nothing. ``--arms``, ``--tasks``, ``--seeds`` pick a part of
the grid (same run folders). Flags after ``--`` go to every run's train.py (or to
saliency.py/bench.py): printed as differences from the paper.

**Report** (``report EXPERIMENT --scale S``): reads the grid's run folders (runs in progress too)
and writes ``EXPERIMENT.md`` (tables), ``EXPERIMENT_curves.png`` (per-task curves, mean over seeds
and min–max band) and ``EXPERIMENT_intervals.png`` (aggregates with 95 % CIs) to
``ROOT/SCALE/EXPERIMENT/report`` (``--out``), and prints the markdown. The aggregates are
``tools/aggregate.py``'s (Agarwal et al. 2021: final normalised score per run, IQM, mean,
median, optimality gap with stratified-bootstrap intervals, probability of improvement), per
suite. A run whose folder holds ``evaluation.json`` (``tools/evaluate.py RUN --save``: its final
checkpoint on more greedy episodes) is scored by it at that frame; the report names those runs,
and the per-task table marks each score with its protocol ("20 fresh episodes" or "5 logged
episodes").
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

from tools import _common, aggregate, sweep  # noqa: E402
from tools._common import ToolError  # noqa: E402

# ==================================================================================================
# THE CPU SCALE, in one table: what the 2-core CPU affords in a sitting of a few hours per run (the
# budget's reasons and the measured costs: docs/experiments.md, "The cpu scale"). Each run is
#     python train.py CPU_TRAIN_FLAGS --steps FRAMES <the arm's flags>,   seeds CPU_SEEDS.
CPU_SEEDS = (0, 100, 200)
CPU = {
    # experiment      tasks                                       frames   arms
    "dmc":          (("walker_stand", "reacher_easy"),            20_000, ("r2", "dreamer")),
    "subtle":       (("reacher_subtle", "cartpole_swingup_subtle"), 50_000, ("r2", "dreamer")),  # docs/experiments.md
    "metaworld":    (("mw_reach", "mw_button-press-topdown"),     20_000, ("r2", "dreamer")),
    "augmentation": (("walker_stand",),                           20_000, ("r2", "dreamerpro", "dreamerpro-noaug")),
    "batch":        (("walker_stand",),                           20_000, ("b16", "b8")),
    "saliency":     (("reacher_subtle", "cartpole_swingup_subtle"), None, ("r2", "dreamer")),  # subtle's runs
    "speed":        (("walker_walk",),                            None,   ("r2", "dreamer", "dreamerpro")),
    "distracting":  (("dcs_walker_stand",),                       20_000, ("r2", "dreamer", "r2-shift")),
    "atari100k":    (("atari_boxing", "atari_breakout"),          40_000, ("r2",)),
}
# train.py's CPU recipe (the small model, CPU-friendly numbers), evaluated as the paper does every 10k
# frames but on 5 greedy episodes, not 10 (an evaluation costs about a third of a run's time here).
CPU_TRAIN_FLAGS = ("--recipe", "cpu", "--eval-every", "10000", "--eval-episodes", "5")
CPU_BENCH_FLAGS = ("--size", "small", "--batch-length", "32", "--reps", "3", "--threads", "2")
# ==================================================================================================

# The paper's protocol (§4): 1.01M frames (the last evaluation at 1M), 5 seeds, 10 greedy
# evaluation episodes every 10k frames; the 12M model and the rest are train.py's defaults.
PAPER_SEEDS = (0, 100, 200, 300, 400)
PAPER_FRAMES = 1_010_000
PAPER_TRAIN_FLAGS = ("--eval-every", "10000", "--eval-episodes", "10")
PAPER_BENCH_FLAGS = ()  # bench.py's defaults: the 12M model, B = 16, T = 64, fp32 and bf16
SALIENCY_FLAGS = {"paper": ("--device", "auto"), "cpu": ()}  # saliency.py's defaults otherwise
SCALES = ("paper", "cpu")

# Agent arms: label and train.py flags.
ARMS = {
    "r2": ("R2-Dreamer", ("--rep-loss", "r2")),
    "dreamer": ("DreamerV3 (decoder)", ("--rep-loss", "dreamer")),
    "infonce": ("Dreamer-InfoNCE", ("--rep-loss", "infonce")),
    "dreamerpro": ("DreamerPro", ("--rep-loss", "dreamerpro")),
    "r2-shift": ("R2-Dreamer + shift", ("--rep-loss", "r2", "--augment", "shift")),
    "dreamerpro-noaug": ("DreamerPro, no augmentation", ("--rep-loss", "dreamerpro", "--shift-pad", "0")),
    "b16": ("R2-Dreamer, B = 16", ("--rep-loss", "r2", "--batch-size", "16")),
    "b8": ("R2-Dreamer, B = 8", ("--rep-loss", "r2", "--batch-size", "8")),
}
AGENTS = ("r2", "dreamer", "infonce", "dreamerpro")
AGAINST_BASELINES = (("r2", "dreamer"), ("r2", "infonce"), ("r2", "dreamerpro"))
SUITE_NAMES = {"dmc": "DMC", "dmc_subtle": "DMC-Subtle", "metaworld": "Meta-World MT1",
               "distracting": "Distracting Control Suite"}
# The collapse monitor in the reports (train metrics, logged every --log-every frames): the effective rank
# exp(H(σ/Σσ)) of the posterior features f_t (every agent), of R2's projections P f_t and R2's mean diag(C),
# the number of DreamerPro's prototypes that the batch's Sinkhorn targets use.
MONITORS = {"train/wm/feature_rank": "effective rank of f_t",
            "train/wm/r2/effective_rank": "effective rank of P f_t",
            "train/wm/r2/diag_mean": "mean diag(C)",
            "train/wm/dreamerpro/prototypes_used": "prototypes used"}
MONITOR_LAST = 3  # a run's final monitor value: the mean of its last 3 logged values

# The distractions of the `distracting` experiment, at both scales (docs/benchmarks.md): colour and camera
# moving within each episode (the camera jitter of the paper's limitations), the suite's easy preset.
DISTRACTING_FLAGS = ("--distraction", "color,camera", "--distraction-difficulty", "easy", "--distraction-dynamic")


@dataclass(frozen=True)
class Experiment:
    """One of the paper's experiments at the paper's scale (the cpu scale: ``CPU``)."""

    name: str
    kind: str  # "train" (train.py runs), "saliency" (tools/saliency.py), "speed" (tools/bench.py)
    section: str  # of the paper
    claim: str
    tasks: str  # task and suite names, comma-separated (as tools/sweep.py's --tasks)
    arms: tuple
    pairs: tuple = ()  # (X, Y): the report's P(X > Y)
    flags: tuple = ()  # train.py flags of every run of the experiment (beside each arm's own)
    paper_frames: int = PAPER_FRAMES  # frames per run at the paper's scale
    paper_flags: tuple = PAPER_TRAIN_FLAGS  # train.py flags of the paper-scale runs (their evaluations)


EXPERIMENTS = {experiment.name: experiment for experiment in (
    Experiment("dmc", "train", "§4", "R2-Dreamer is competitive with DreamerV3, DreamerPro and Dreamer-InfoNCE "
               "in mean and median return over the 20 DMC tasks from pixels", "dmc", AGENTS, AGAINST_BASELINES),
    Experiment("subtle", "train", "§4", "on DMC-Subtle, whose task-critical objects are shrunk, R2-Dreamer "
               "clearly outperforms the decoder-based and augmentation-based agents (the headline claim)",
               "dmc_subtle", AGENTS, AGAINST_BASELINES),
    Experiment("metaworld", "train", "§4", "R2-Dreamer is competitive in mean and median success rate over the "
               "50 Meta-World MT1 tasks", "metaworld", AGENTS, AGAINST_BASELINES),
    Experiment("augmentation", "train", "§5", "DreamerPro collapses without data augmentation, R2-Dreamer does "
               "not need it; adding it to R2-Dreamer helps marginally on DMC and hurts on DMC-Subtle",
               "dmc,dmc_subtle", ("r2", "r2-shift", "dreamerpro", "dreamerpro-noaug"),
               (("r2-shift", "r2"), ("dreamerpro", "dreamerpro-noaug"), ("r2", "dreamerpro-noaug"))),
    Experiment("batch", "train", "§5", "halving R2-Dreamer's batch from B = 16 to B = 8 barely changes its "
               "performance", "dmc", ("b16", "b8"), (("b16", "b8"),)),
    Experiment("saliency", "saliency", "§5", "on Subtle Reacher R2-Dreamer's policy focuses on the tiny target; "
               "the baselines' attention is diffuse (occlusion saliency of the trained subtle runs)",
               "reacher_subtle", AGENTS),
    Experiment("speed", "speed", "§4", "R2-Dreamer trains 1.59x faster than the DreamerV3 reproduction "
               "(walker_walk, one GPU): no decoder, no augmentation", "walker_walk", ("r2", "dreamer", "dreamerpro")),
    Experiment("distracting", "train", "limitations", "left open by the paper: augmentation may still help under "
               "camera jitter or strong visual distraction; R2-Dreamer without augmentation against the decoder and "
               "against R2-Dreamer with --augment shift on the Distracting Control Suite (colour and camera moving "
               "within each episode, easy)", "distracting", ("r2", "dreamer", "r2-shift"),
               (("r2", "dreamer"), ("r2-shift", "r2")), DISTRACTING_FLAGS),
    Experiment("atari100k", "train", "official code", "not a claim of the paper: R2-Dreamer on the 26 games of "
               "Atari 100k with discrete actions, against the decoder baseline (the official code's atari100k config "
               "and run script: 410k frames, train ratio 128, 100 evaluation episodes, the 200M model; "
               "human-normalised scores)", "atari", ("r2", "dreamer"), (("r2", "dreamer"),),
               paper_frames=410_000, paper_flags=("--eval-every", "10000")),
)}


# ------------------------------------------------------------------------------------ the grid
@dataclass
class Grid:
    """The runs of an experiment at a scale: arms × tasks × seeds, ``frames`` per run."""

    experiment: Experiment
    scale: str
    tasks: list
    arms: list
    seeds: list
    frames: int | None
    picked: list = dataclasses.field(default_factory=list)  # "--arms a,b" etc. when a part was picked

    @property
    def name(self) -> str:
        return self.experiment.name


def expand(tasks: str) -> list:
    """Task names of a comma-separated list of task and suite names (``envs.TASKS``)."""
    envs = _common.import_envs_quietly()
    return [task for task, _ in sweep.expand_tasks(tasks, envs)]


def subset(text: str | None, full: list, what: str, convert=str) -> list:
    """The part of ``full`` named by ``--{what}`` (all of it when not given), in ``full``'s order."""
    if text is None:
        return list(full)
    try:
        chosen = [convert(item) for item in sweep.parse_list(text, what)]
    except ValueError:
        raise ToolError(f"--{what} expects comma-separated integers, got {text!r}") from None
    unknown = [str(item) for item in chosen if item not in full]
    if unknown:
        raise ToolError(f"--{what} {','.join(unknown)}: not in this experiment at this scale "
                        f"(it has {','.join(map(str, full))})")
    return [item for item in full if item in chosen]


def make_grid(name: str, scale: str, arms: str | None = None, tasks: str | None = None,
              seeds: str | None = None) -> Grid:
    experiment = EXPERIMENTS[name]
    if scale == "paper":
        full_tasks, full_arms, full_seeds = expand(experiment.tasks), list(experiment.arms), list(PAPER_SEEDS)
        frames = experiment.paper_frames if experiment.kind == "train" else None
    else:
        cpu_tasks, frames, cpu_arms = CPU[name]
        full_tasks, full_arms, full_seeds = list(cpu_tasks), list(cpu_arms), list(CPU_SEEDS)
    if experiment.kind == "saliency":  # the subtle runs' frames: saliency waits for them to finish
        frames = PAPER_FRAMES if scale == "paper" else CPU["subtle"][1]
    grid = Grid(experiment, scale, subset(tasks, full_tasks, "tasks"), subset(arms, full_arms, "arms"),
                subset(seeds, full_seeds, "seeds", int), frames)
    grid.picked = [f"--{what} {text}" for what, text in (("arms", arms), ("tasks", tasks), ("seeds", seeds)) if text]
    return grid


def experiment_folder(root: str, scale: str, name: str) -> str:
    return os.path.join(root, scale, name)


def run_folder(root: str, scale: str, name: str, arm: str, task: str, seed: int) -> str:
    """ROOT/SCALE/EXPERIMENT/ARM/TASK/seedS."""
    return os.path.join(experiment_folder(root, scale, name), arm, task, f"seed{seed}")


def train_flags(scale: str, arm: str, frames: int, extra=(), paper_flags=PAPER_TRAIN_FLAGS) -> list:
    """train.py's flags of one run (without --task, --seed, --logdir); ``paper_flags``: the
    experiment's paper-scale evaluation flags."""
    scale_flags = ["--steps", str(frames), *paper_flags] if scale == "paper" else \
        [*CPU_TRAIN_FLAGS, "--steps", str(frames)]
    return [*scale_flags, *ARMS[arm][1], *extra]


# ------------------------------------------------------------------------------------ jobs
@dataclass
class ToolJob:
    """A run of a tool (saliency.py, bench.py) as a submitit job: what ``sweep.run_local`` and
    ``sweep.submit_slurm`` need of a job (``task``, ``seed``, ``logdir``, ``command``)."""

    task: str
    seed: int
    logdir: str  # the output it writes (shown in the sweep's messages)
    tool: str
    args: list
    ready: bool = True  # False: its input (a trained run) is not there yet

    def shown(self) -> str:
        return shlex.join(["python", os.path.join("tools", self.tool), *self.args])

    def command(self) -> list:
        return [sys.executable, str(_common.REPO / "tools" / self.tool), *self.args]

    def finished(self) -> bool:
        return Path(self.logdir).is_file()


def own_jobs(grid: Grid, root: str, extra: list, check_folders: bool = True) -> list:
    """[(arm, sweep.Job)] in the grid's own folders: every run checked by train.py's parser and
    config checks through ``sweep.make_jobs`` (and its folder, with ``check_folders``)."""
    jobs = []
    for arm in grid.arms:
        flags = train_flags(grid.scale, arm, grid.frames, [*grid.experiment.flags, *extra], grid.experiment.paper_flags)
        arm_root = os.path.join(experiment_folder(root, grid.scale, grid.name), arm)
        for job in sweep.make_jobs(",".join(grid.tasks), ",".join(map(str, grid.seeds)), flags, arm_root, None,
                                   layout=("{task}", "seed{seed}"), check_folders=check_folders):
            jobs.append((arm, job))
    return jobs


def run_key(config: dict) -> str:
    """What makes two runs the same run: the whole train.py configuration but its folder."""
    return json.dumps({name: value for name, value in config.items() if name != "logdir"}, sort_keys=True)


def earlier_runs(grid: Grid, root: str, extra: list, check_folders: bool = True) -> dict:
    """{run_key: (experiment, folder)} of the runs on the grid's tasks that an experiment listed
    before the grid's in ``EXPERIMENTS`` trains at the same scale (the first one that does)."""
    owners = {}
    for name, experiment in EXPERIMENTS.items():
        if name == grid.name:
            break
        if experiment.kind != "train":
            continue
        other = make_grid(name, grid.scale)
        other.tasks = [task for task in other.tasks if task in grid.tasks]
        if other.tasks:
            for _, job in own_jobs(other, root, extra, check_folders):
                owners.setdefault(run_key(job.config), (name, job.logdir))
    return owners


def train_jobs(grid: Grid, root: str, extra: list, check_folders: bool = True) -> list:
    """[(arm, sweep.Job)] of the grid. A run that an earlier experiment also trains (the same
    configuration: task, seed, frames and every setting) is that experiment's run, in its folder:
    augmentation's and batch's R2-Dreamer runs on DMC tasks are dmc's, so each is trained once."""
    owners = earlier_runs(grid, root, extra, check_folders)
    jobs = []
    for arm, job in own_jobs(grid, root, extra, check_folders):
        owner = owners.get(run_key(job.config))
        if owner:
            logdir = owner[1]
            args = list(job.args)
            args[args.index("--logdir") + 1] = logdir
            job = dataclasses.replace(job, logdir=logdir, args=args, config={**job.config, "logdir": logdir})
        jobs.append((arm, job))
    return jobs


def saliency_jobs(grid: Grid, root: str, extra: list) -> list:
    jobs = []
    for arm in grid.arms:
        for task in grid.tasks:
            for seed in grid.seeds:
                source = run_folder(root, grid.scale, "subtle", arm, task, seed)
                out = os.path.join(experiment_folder(root, grid.scale, grid.name), arm, task, f"seed{seed}.png")
                ready = _common.is_finished(Path(source), grid.frames)
                numbers = os.path.splitext(out)[0] + ".json"  # the region shares beside the picture
                jobs.append((arm, ToolJob(f"{task} ({arm})", seed, out, "saliency.py",
                                          [source, "--out", out, "--json", numbers, *SALIENCY_FLAGS[grid.scale],
                                           *extra], ready)))
    return jobs


def region_rows(jobs: list) -> tuple[list, list]:
    """(header, rows) of where each picture's saliency mass sits: per agent and seed, each map's
    mass share and mass share / area share of every region (tools/saliency.py's ``--json``,
    averaged over its kept frames), then the mean of each agent's seeds. Pictures without the
    numbers (made before ``--json``, or of a task without a segmentation) are left out."""
    per_arm, rows, names = {}, [], None
    for arm, job in jobs:
        path = Path(os.path.splitext(job.logdir)[0] + ".json")
        if not (job.finished() and path.is_file()):
            continue
        regions = json.loads(path.read_text()).get("regions")
        if not regions:
            continue
        names = names or regions["names"]
        cells = [regions["mean"][kind][name] for kind in ("actor", "critic") for name in names]
        per_arm.setdefault(arm, []).append(cells)
        rows.append([ARMS[arm][0], str(job.seed), *(share_text(cell) for cell in cells)])
    for arm, seeds in per_arm.items():
        mean = [{key: _mean([cells[i][key] for cells in seeds]) for key in ("mass", "ratio")} for i in range(len(seeds[0]))]
        rows.append([ARMS[arm][0], f"mean of {len(seeds)}", *(share_text(cell) for cell in mean)])
    header = ["agent", "seed", *(f"{kind} {name}" for kind in ("actor", "critic") for name in names or ())]
    return header, rows


def _mean(values: list):
    values = [value for value in values if value is not None]
    return sum(values) / len(values) if values else None


def share_text(cell: dict) -> str:
    """"mass share (× ratio)" to two significant digits: 0.31 (×15), 0.0011 (×3.3) for a region
    as thin as a subtle task's pole (fixed decimals would print 0.00); — where a region was empty."""
    if cell.get("mass") is None or cell.get("ratio") is None:
        return "—"
    return f"{cell['mass']:.2g} (×{cell['ratio']:.2g})"


def speed_jobs(grid: Grid, root: str, extra: list) -> list:
    out = os.path.join(experiment_folder(root, grid.scale, grid.name), "bench.json")
    rep_losses = ",".join(ARMS[arm][1][1] for arm in grid.arms)
    flags = list(PAPER_BENCH_FLAGS if grid.scale == "paper" else CPU_BENCH_FLAGS)
    return [("bench", ToolJob(f"bench {rep_losses}", 0, out, "bench.py",
                              ["--rep-losses", rep_losses, "--env-tasks", ",".join(grid.tasks), *flags,
                               "--json", out, *extra]))]


# ------------------------------------------------------------------------------------ differences
def recipe_differences(grid: Grid, train, configs: dict | None = None) -> list:
    """Lines naming every train.py setting in which the cpu-scale runs differ from the paper's,
    field by field against the paper's flags: the settings of the cpu flags from train.py's own
    parser, or, with ``configs`` ({arm: a run's config.json}), the settings those runs recorded
    (a field a run's config.json lacks or leaves null is not compared, nor one the paper's run
    leaves to the run to resolve, "auto": a report names only what its runs used)."""
    lines, notes = [], []
    seen = {}
    for arm in grid.arms:
        e = grid.experiment
        paper = train.parse_args(["--task", grid.tasks[0], *train_flags("paper", arm, e.paper_frames, (), e.paper_flags)])
        cpu = train.parse_args(["--task", grid.tasks[0], *train_flags("cpu", arm, grid.frames)])
        compared = {f.name for f in dataclasses.fields(cpu)}
        if configs is not None and arm in configs:
            stored = {name: configs[arm][name] for name in compared if configs[arm].get(name) is not None}
            cpu, compared = dataclasses.replace(cpu, **stored), set(stored) - {"logdir", "seed"}
            compared -= {name for name in compared if getattr(paper, name) is None}  # "auto": resolved by the run
        unused = ("steps", "recipe") + (() if cpu.rep_loss == "dreamerpro" else  # DreamerPro's own settings
                                        tuple(f.name for f in dataclasses.fields(cpu) if f.name.startswith("pro_")))
        changed = tuple((item.name, getattr(paper, item.name), getattr(cpu, item.name))
                        for item in dataclasses.fields(paper)
                        if item.name in compared and item.name not in unused
                        and getattr(paper, item.name) != getattr(cpu, item.name))
        seen.setdefault(changed, []).append(arm)
        if cpu.rep_loss == "dreamerpro" and cpu.pro_freeze >= run_updates(train, cpu) and not notes:
            official = " (the official setting)" if cpu.pro_freeze == paper.pro_freeze else ""
            notes.append(f"DreamerPro's prototypes stay frozen for the whole run: --pro-freeze {cpu.pro_freeze:,} "
                         f"updates{official} against the run's {run_updates(train, cpu):,} (the paper's runs: "
                         f"frozen for the first {paper.pro_freeze:,} of {run_updates(train, paper):,})")
    for changed, arms in seen.items():
        who = "" if len(seen) == 1 else f" ({', '.join(arms)})"
        text = ", ".join(f"{name} {value!s} (paper {old!s})" for name, old, value in changed) or "none"
        source = "the runs' settings (their config.json)" if configs else f"train.py settings of {shlex.join(CPU_TRAIN_FLAGS)}"
        lines.append(f"{source}{who}: {text}")
    return lines + notes


def run_updates(train, cfg) -> int:
    """The updates of a whole run of ``cfg``: one per train.frames_per_update_of(cfg) frames."""
    return int(cfg.steps / train.frames_per_update_of(cfg))


def differences(grid: Grid, extra: list, configs: dict | None = None) -> list:
    """Every way these runs differ from the paper's (printed on stderr before the runs; a report
    passes ``configs``, {arm: config.json of one of its runs}, to name the settings they used)."""
    experiment, lines = grid.experiment, []
    if grid.scale == "cpu":
        paper_tasks, paper_arms = expand(experiment.tasks), list(experiment.arms)
        cpu_tasks, _, cpu_arms = CPU[grid.name]
        if list(cpu_tasks) != paper_tasks:
            kept, added = [t for t in cpu_tasks if t in paper_tasks], [t for t in cpu_tasks if t not in paper_tasks]
            lines.append(f"tasks: {', '.join(cpu_tasks)} ({len(kept)} of the paper's {len(paper_tasks)}"
                         + (f"; {', '.join(added)} not among them" if added else "") + ")")
        if list(cpu_arms) != paper_arms:
            lines.append(f"agents: {', '.join(cpu_arms)} (the paper's: {', '.join(paper_arms)})")
        if experiment.kind != "speed":
            lines.append(f"seeds: {','.join(map(str, CPU_SEEDS))} (the paper's: {','.join(map(str, PAPER_SEEDS))})")
        if experiment.kind == "train":
            lines.append(f"frames: {grid.frames:,} per run (the paper's: {experiment.paper_frames:,})")
            lines += recipe_differences(grid, sweep.import_train(), configs)
        elif experiment.kind == "saliency":
            lines.append("reads the cpu-scale subtle runs: every difference of `subtle --scale cpu` applies")
        else:
            lines.append(f"bench.py {shlex.join(CPU_BENCH_FLAGS)} on this machine's CPU (the paper: the 12M model, "
                         "B = 16, T = 64, whole runs timed on one RTX 3080 Ti GPU)")
    if grid.picked:
        lines.append("a part of the grid: " + " ".join(grid.picked))
    if extra:
        lines.append(f"extra flags for every run: {shlex.join(extra)}")
    return lines


# ------------------------------------------------------------------------------------ commands
def print_lines(title: str, lines: list) -> None:
    print(title, file=sys.stderr)
    for line in lines:
        print(f"  {line}", file=sys.stderr)


def launch(args, extra: list) -> int:
    grid = make_grid(args.experiment, args.scale, args.arms, args.tasks, args.seeds)
    kind = grid.experiment.kind
    pairs = {"train": train_jobs, "saliency": saliency_jobs, "speed": speed_jobs}[kind](grid, args.root, extra)
    notes = differences(grid, extra)
    if grid.scale == "cpu":
        print_lines(f"{grid.name} at the cpu scale: what differs from the paper (docs/experiments.md)", notes)
    else:
        protocol = (f"§4's protocol: {PAPER_FRAMES:,} frames" if grid.experiment.paper_frames == PAPER_FRAMES
                    else f"{grid.experiment.paper_frames:,} frames")
        print_lines(f"{grid.name} at the paper's scale ({protocol}, seeds {','.join(map(str, PAPER_SEEDS))}, "
                    f"train.py {shlex.join(grid.experiment.paper_flags)})", notes or ["as the paper"])
    jobs = [job for _, job in pairs]
    own = Path(experiment_folder(args.root, grid.scale, grid.name))
    for arm, job in pairs:
        if kind == "train" and own not in Path(job.logdir).parents:
            print(f"shared {job.logdir}: the same run as {grid.name}'s {arm} on {job.task}, seed {job.seed}",
                  file=sys.stderr)
    if kind == "train":
        todo, done = sweep.split_finished(jobs)
    else:
        todo, done = [job for job in jobs if not job.finished()], [job for job in jobs if job.finished()]
    for job in done:
        print(f"skip {job.logdir}: finished", file=sys.stderr)
    waiting = [job for job in todo if not getattr(job, "ready", True)]
    if args.dry_run:
        for job in todo:
            print(job.shown())
        if waiting:
            print(f"{len(waiting)} of them wait for their subtle run to finish "
                  f"(python tools/experiments.py subtle --scale {grid.scale})", file=sys.stderr)
        print(f"{len(todo)} run(s) to start, {len(done)} finished skipped; dry run: nothing started", file=sys.stderr)
        return 0
    if waiting:
        for job in waiting:
            print(f"wait {job.logdir}: its subtle run is not finished", file=sys.stderr)
        todo = [job for job in todo if job.ready]
        if not todo:
            raise ToolError(f"none of the subtle runs is finished yet: run `python tools/experiments.py subtle "
                            f"--scale {grid.scale}` first")
    if not todo:
        print(f"nothing to do: all {len(jobs)} run(s) are finished", file=sys.stderr)
        return 0
    for job in todo:
        if isinstance(job, ToolJob):
            Path(job.logdir).parent.mkdir(parents=True, exist_ok=True)
    folder = Path(experiment_folder(args.root, grid.scale, grid.name)) / "submitit"
    if args.slurm:
        handles = sweep.submit_slurm(todo, args, folder)
        for job, handle in zip(todo, handles):
            print(f"submitted {handle.job_id}: {job.task} seed {job.seed} → {job.logdir}")
        print(f"{len(todo)} job(s) in one array on {args.slurm} ({len(done)} finished skipped); logs in {folder}",
              file=sys.stderr)
        return 0
    print(f"{len(todo)} job(s), {args.local} at once ({len(done)} finished skipped); logs in {folder}", file=sys.stderr)
    return sweep.run_local(todo, args.local, folder, args.time, args.signal_delay, args.max_timeouts)


def list_experiments(_args=None) -> int:
    rows = []
    for experiment in EXPERIMENTS.values():
        counts = []
        for scale in SCALES:
            grid = make_grid(experiment.name, scale)
            if experiment.kind == "speed":
                counts.append(f"1 benchmark of {len(grid.arms)} agents")
                continue
            runs = len(grid.arms) * len(grid.tasks) * len(grid.seeds)
            what = "runs" if experiment.kind == "train" else "pictures"
            frames = f", {grid.frames:,} frames" if experiment.kind == "train" else ""
            counts.append(f"{len(grid.arms)} arms × {len(grid.tasks)} tasks × {len(grid.seeds)} seeds = {runs} {what}"
                          + frames)
        rows.append([experiment.name, f"{experiment.claim} (paper {experiment.section})", ", ".join(experiment.arms),
                     *counts])
    print(aggregate.markdown_table(["experiment", "claim", "arms (paper)", "--scale paper", "--scale cpu"], rows))
    print("\narms: " + "; ".join(f"{arm} = {label} ({shlex.join(flags)})" for arm, (label, flags) in ARMS.items()))
    return 0


# ------------------------------------------------------------------------------------ report
@dataclass
class RunResult:
    arm: str
    task: str
    seed: int
    path: Path
    points: dict  # {frame: raw score} of its evaluations
    final: float | None  # raw final score (None: unfinished)
    monitors: dict = dataclasses.field(default_factory=dict)  # {MONITORS key: {frame: value}}
    reevaluated: int | None = None  # episodes of its evaluation.json, when that replaced a logged evaluation
    logged_episodes: int | None = None  # episodes of each logged evaluation (its config's eval_episodes)

    def protocol(self) -> str:
        """What its final score is the mean of: "20 fresh episodes" (its final checkpoint evaluated
        again, evaluation.json) or "5 logged episodes" (the run's own evaluation at the budget)."""
        if self.reevaluated is not None:
            return f"{self.reevaluated} fresh episodes"
        return f"{self.logged_episodes} logged episodes" if self.logged_episodes else "logged evaluation"


def arm_settings(arm: str) -> dict:
    """{Config field: value as text} that the arm's flags set (``--rep-loss r2`` → rep_loss: r2)."""
    flags = ARMS[arm][1]
    return {flag[2:].replace("-", "_"): value for flag, value in zip(flags[::2], flags[1::2])}


def read_results(grid: Grid, root: str, last: int) -> tuple:
    """([RunResult] of the grid's run folders that exist, count of the grid's runs)."""
    from tools import plot
    results, jobs = [], train_jobs(grid, root, [], check_folders=False)  # a foreign run: warned and left out
    for arm, job in jobs:
        task, seed, path = job.task, job.seed, Path(job.logdir)
        if not _common.is_run(path):
            continue
        config = _common.read_config(path)
        wrong = {name: value for name, value in {"task": task, **arm_settings(arm)}.items()
                 if name in config and str(config[name]) != value}
        if wrong:
            _common.warn(f"{path}: trained with " + ", ".join(f"{name}={config[name]}" for name in wrong)
                         + f", not the arm {arm}'s " + ", ".join(f"{n}={v}" for n, v in wrong.items())
                         + ": left out")
            continue
        records = _common.read_metrics(path)
        points = plot.seed_points(records, aggregate.score_key(task))
        episodes = reevaluate(points, _common.read_evaluation(path), task)
        monitors = {key: plot.seed_points(records, key) for key in MONITORS}
        logged = config.get("eval_episodes")
        results.append(RunResult(arm, task, seed, path, points, aggregate.final_score(points, grid.frames, last),
                                 {key: values for key, values in monitors.items() if values}, episodes,
                                 int(logged) if isinstance(logged, (int, float)) and logged > 0 else None))
    return results, len(jobs)


def reevaluate(points: dict, evaluation: dict | None, task: str) -> int | None:
    """Put a run's re-evaluation (its evaluation.json, ``tools/evaluate.py --save``) in place of
    the logged evaluation at the same frame, in ``points`` ({frame: score}); returns its number of
    episodes, or None when there is none or the run has no logged evaluation at that frame (the
    checkpoint has moved on since: the file is stale and ignored)."""
    if evaluation is None or evaluation["frames"] not in points:
        return None
    score = evaluation["success"] if aggregate.score_key(task) == "eval/success" else evaluation["return"]
    if score is None:
        return None
    points[evaluation["frames"]] = float(score)
    return int(evaluation["episodes"])


def suites_of(tasks: list) -> dict:
    """{suite: [tasks]} in ``envs.TASKS`` order (tasks outside the lists under their own name)."""
    envs = _common.import_envs_quietly()
    suite = {task: name for name, names in envs.TASKS.items() for task in names}
    out = {}
    for task in tasks:
        out.setdefault(suite.get(task, task), []).append(task)
    return out


def score_text(values: list, task: str) -> str:
    if not values:
        return "—"
    digits = "{:.2f}" if task.startswith("mw_") else "{:.0f}"
    mean = sum(values) / len(values)
    return f"{digits.format(mean)} [{digits.format(min(values))}, {digits.format(max(values))}]"


def report_train(grid: Grid, args, out_dir: Path) -> str:
    results, expected = read_results(grid, args.root, args.last)
    folder = experiment_folder(args.root, grid.scale, grid.name)
    if not results:
        raise ToolError(f"no runs of {grid.name} at the {grid.scale} scale under {folder} yet: start them with "
                        f"`python tools/experiments.py {grid.name} --scale {grid.scale} --local N` (or --slurm)")
    labels = {arm: ARMS[arm][0] for arm in grid.arms}
    pairs = [(x, y) for x, y in grid.experiment.pairs if x in grid.arms and y in grid.arms]
    e = grid.experiment
    lines = [f"# {e.name} at the {grid.scale} scale", "",
             f"The paper's claim ({'§' + e.section.lstrip('§') if e.section.startswith('§') else 'its ' + e.section}): "
             f"{e.claim}.", "",
             f"Runs: {folder}/ARM/TASK/seedS{shared_text(results, folder)}; {len(grid.arms)} arms × "
             f"{len(grid.tasks)} tasks × {len(grid.seeds)} seeds = {expected} runs, {len(results)} started, "
             f"{sum(result.final is not None for result in results)} finished "
             f"(an evaluation at ≥ {grid.frames:,} frames). Final score of a run: the mean of its last {args.last} "
             f"evaluation(s) up to the first at ≥ {grid.frames:,} frames, normalised (DMC return / 1000, "
             f"Meta-World success rate){reevaluated_text(results)}; unfinished runs are left out of the "
             f"aggregates. Intervals: 95 % stratified bootstrap ({args.reps:,} replicates, seed {args.seed}); "
             f"tools/aggregate.py.", ""]
    if grid.scale == "cpu":
        configs = {}
        for result in results:  # the first run of each arm: the arm's runs share their settings
            configs.setdefault(result.arm, _common.read_config(result.path))
        lines += ["Differences from the paper: " + "; ".join(differences(grid, [], configs)) + ".", ""]
    counts = {}  # (arm, task): finished runs
    for result in results:
        if result.final is not None:
            counts[result.arm, result.task] = counts.get((result.arm, result.task), 0) + 1
    single = sorted({f"{arm} on {task}" for (arm, task), count in counts.items() if count == 1})
    if single:
        lines += [f"**One finished run only** ({', '.join(single)}): the bootstrap resamples that one run, so "
                  "its intervals have zero width and its P(X > Y) is 0 or 1 by construction; they say nothing "
                  "about the spread over seeds until more runs finish.", ""]
    summaries = {}
    for suite, tasks in suites_of(grid.tasks).items():
        name = SUITE_NAMES.get(suite, suite)
        scores = {arm: {task: [aggregate.normalised(task, r.final) for r in results
                               if r.arm == arm and r.task == task and r.final is not None] for task in tasks}
                  for arm in grid.arms}
        summary = aggregate.summarise(scores, args.reps, args.seed, args.confidence)
        summaries[name] = summary
        lines += [f"## {name}", "", "Aggregate normalised final score, 95 % CI (optimality gap: lower is better):", ""]
        rows = []
        for arm in grid.arms:
            finished = sum(len(values) for values in scores[arm].values())
            counted = f"{finished}/{len(tasks) * len(grid.seeds)}"
            tasks_with = sum(bool(values) for values in scores[arm].values())
            cells = [summary[arm][metric].text() if arm in summary else "—" for metric in aggregate.METRICS]
            rows.append([labels[arm], counted, f"{tasks_with}/{len(tasks)}", *cells])
        lines += [aggregate.markdown_table(["agent", "runs", "tasks", *aggregate.METRICS], rows), ""]
        lines += uneven_tasks_lines(scores, labels)
        better = aggregate.improvements(scores, pairs, args.reps, args.seed, args.confidence)
        if pairs:
            lines += ["Probability of improvement P(X > Y), 95 % CI:", ""]
            rows = [[labels[x], labels[y], f"{len(better[x, y][0])}/{len(tasks)}", better[x, y][1].text()]
                    if (x, y) in better else [labels[x], labels[y], f"0/{len(tasks)}", "—"] for x, y in pairs]
            lines += [aggregate.markdown_table(["X", "Y", "tasks", "P(X > Y)"], rows), ""]
        metric = "success rate" if suite == "metaworld" else "return"
        lines += [f"Final {metric} per task: mean [min, max] over the finished seeds (finished/seeds; what each "
                  "final score is the mean of: \"N logged episodes\", the run's own evaluation at the budget, or "
                  "\"N fresh episodes\", its final checkpoint evaluated again by tools/evaluate.py --save):", ""]
        rows = []
        for task in tasks:
            cells = []
            for arm in grid.arms:
                finished = [r for r in results if r.arm == arm and r.task == task and r.final is not None]
                values = [r.final for r in finished]
                marks = f"; {protocol_text(finished)}" if finished else ""
                cells.append(f"{score_text(values, task)} ({len(values)}/{len(grid.seeds)}{marks})")
            rows.append([task, *cells])
        lines += [aggregate.markdown_table(["task", *(labels[arm] for arm in grid.arms)], rows), ""]
    lines += monitor_lines(grid, results, labels)
    out_dir.mkdir(parents=True, exist_ok=True)
    panels = {task: {arm: [r.points for r in results if r.arm == arm and r.task == task and r.points]
                     for arm in grid.arms} for task in grid.tasks}
    if any(any(seeds) for agents in panels.values() for seeds in agents.values()):
        curves = out_dir / f"{grid.name}_curves.png"
        aggregate.save(aggregate.curves_figure(panels, labels, args.columns), curves)
        lines += [f"![per-task curves: mean over seeds and min–max band]({curves.name})", ""]
    if any(summaries.values()):
        intervals = out_dir / f"{grid.name}_intervals.png"
        aggregate.save(aggregate.intervals_figure({k: v for k, v in summaries.items() if v}, labels), intervals)
        lines += [f"![aggregate scores with 95 % CIs]({intervals.name})", ""]
    monitor_panels = {(f"{task}: {MONITORS[key]}", key): {arm: [r.monitors[key] for r in results
                                                               if r.arm == arm and r.task == task and key in r.monitors]
                                                         for arm in grid.arms}
                      for task in grid.tasks for key in MONITORS}
    monitor_panels = {panel: agents for panel, agents in monitor_panels.items() if any(agents.values())}
    if monitor_panels:
        monitor = out_dir / f"{grid.name}_monitor.png"
        aggregate.save(aggregate.monitor_figure(monitor_panels, labels, args.columns), monitor)
        lines += [f"![the collapse monitor over training: mean over seeds and min–max band]({monitor.name})", ""]
    return "\n".join(lines)


def uneven_tasks_lines(scores: dict, labels: dict) -> list:
    """A warning under the aggregate table when the arms with finished runs have them on
    different tasks (their aggregates then average over different tasks); [] otherwise."""
    scored = {arm: [task for task, values in tasks.items() if values] for arm, tasks in scores.items()}
    scored = {arm: tasks for arm, tasks in scored.items() if tasks}
    if len({tuple(tasks) for tasks in scored.values()}) <= 1:
        return []
    each = "; ".join(f"{labels[arm]}: {', '.join(tasks)}" for arm, tasks in scored.items())
    return [f"The arms' finished runs are on different tasks ({each}), so these aggregates average "
            "over different tasks and are not comparable between arms yet; compare the arms task by "
            "task below, or by P(X > Y), which counts only the tasks both have.", ""]


def reevaluated_text(results: list) -> str:
    """"; K of the N runs (ARM TASK seed S, ...) scored at their final checkpoint by E fresh greedy
    episodes ..." for the runs whose evaluation.json is in use, or "" when there are none."""
    runs = [r for r in results if r.reevaluated is not None]
    if not runs:
        return ""
    counts = sorted({r.reevaluated for r in runs})
    names = ", ".join(f"{r.arm} {r.task} seed {r.seed}" for r in runs)
    return (f"; {len(runs)} of the {len(results)} runs ({names}) scored at their final checkpoint by "
            f"{'/'.join(map(str, counts))} fresh greedy episodes instead of the logged evaluation "
            f"(tools/evaluate.py --save, the runs' evaluation.json)")


def protocol_text(results: list) -> str:
    """The scoring protocol of these runs: "5 logged episodes" when they share one, else each with
    its count in first-seen order ("2 on 5 logged episodes, 1 on 20 fresh episodes")."""
    counts = {}
    for result in results:
        counts[result.protocol()] = counts.get(result.protocol(), 0) + 1
    if len(counts) == 1:
        return next(iter(counts))
    return ", ".join(f"{count} on {protocol}" for protocol, count in counts.items())


def shared_text(results: list, folder: str) -> str:
    """", ARM's runs in FOLDER/TASK/seedS (the same runs as there)" for each arm whose runs lie in
    an earlier experiment's folder (shared runs), else ""."""
    shared = {}
    for result in results:
        if Path(folder) not in result.path.parents:
            shared.setdefault(result.arm, result.path.parent.parent)
    return "".join(f", {arm}'s runs in {path}/TASK/seedS (the same runs as there)" for arm, path in shared.items())


def final_monitor(points: dict) -> float:
    """A run's final value of a monitor: the mean of its last MONITOR_LAST logged values."""
    last = list(points.values())[-MONITOR_LAST:]
    return sum(last) / len(last)


def monitor_lines(grid: Grid, results: list, labels: dict) -> list:
    """The collapse monitor's table: per task and MONITORS key, each arm's final value (mean of a
    run's last MONITOR_LAST logged values), mean [min, max] over its runs (started runs too)."""
    rows = []
    for task in grid.tasks:
        for key, name in MONITORS.items():
            cells = []
            for arm in grid.arms:
                values = [final_monitor(r.monitors[key]) for r in results
                          if r.arm == arm and r.task == task and key in r.monitors]
                cells.append(f"{sum(values) / len(values):.3g} [{min(values):.3g}, {max(values):.3g}] ({len(values)})"
                             if values else "—")
            if any(cell != "—" for cell in cells):
                rows.append([task, name, *cells])
    if not rows:
        return []
    return ["## Collapse monitor", "",
            f"Training metrics at the end of each run (mean of its last {MONITOR_LAST} logged values; mean [min, max] "
            "over the runs, (runs)): effective ranks exp(H(σ/Σσ)) of the posterior features f_t (every agent) and of "
            "R2's projections P f_t, R2's mean diag(C) (→ 1 as P f_t predicts the embedding) and the prototypes "
            "DreamerPro's Sinkhorn targets use; a rank falling towards 1 is a collapse.", "",
            aggregate.markdown_table(["task", "monitor", *(labels[arm] for arm in grid.arms)], rows), ""]


def report_saliency(grid: Grid, args, out_dir: Path) -> str:
    jobs = saliency_jobs(grid, args.root, [])
    made = [job for _, job in jobs if job.finished()]
    if not made:
        raise ToolError(f"no saliency pictures of the {grid.scale} scale yet: run `python tools/experiments.py "
                        f"saliency --scale {grid.scale} --local 1` once the subtle runs are finished")
    out_dir.mkdir(parents=True, exist_ok=True)
    lines = [f"# saliency at the {grid.scale} scale", "", f"The paper's claim (§5): {grid.experiment.claim}.", "",
             f"{len(made)} of {len(jobs)} pictures (tools/saliency.py on the subtle runs of "
             f"{', '.join(grid.tasks)}).", ""]
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    first = {}  # (task, arm): the first finished picture, for the side-by-side figure
    for task in grid.tasks:
        of_task = [(arm, job) for arm, job in jobs if Path(job.logdir).parent.name == task]  # ARM/TASK/seedS.png
        rows = [[ARMS[arm][0], job.seed, f"![{arm} seed {job.seed}]({os.path.relpath(job.logdir, out_dir)})"
                 if job.finished() else "not made yet"] for arm, job in of_task]
        lines += [f"## {task}", "", aggregate.markdown_table(["agent", "seed", "saliency"], rows), ""]
        header, shares = region_rows(of_task)
        if shares:
            lines += ["Where the saliency mass sits, measured from the maps: per map, the share of its mass on each "
                      "region and, in brackets, that share over the region's share of the image (×1: no more than "
                      "a uniform map; the mean of the kept frames, tools/saliency.py's region shares).", "",
                      aggregate.markdown_table(header, shares), ""]
        every_seed = task_figure(of_task, out_dir / f"saliency_{task}.png")
        if every_seed:
            lines += [f"![every picture of {task}: a row per agent, a column per seed]({every_seed.name})", ""]
        for arm, job in of_task:
            if job.finished():
                first.setdefault((task, arm), job)
    fig, axes = plt.subplots(1, len(first), figsize=(4 * len(first), 5), squeeze=False, layout="constrained")
    for axis, ((task, arm), job) in zip(axes[0], first.items()):
        axis.imshow(plt.imread(job.logdir))
        axis.set_title(f"{ARMS[arm][0]}, {task}, seed {job.seed}", fontsize=9)
        axis.axis("off")
    figure = out_dir / "saliency.png"
    aggregate.save(fig, figure)
    lines += [f"![saliency of each agent side by side]({figure.name})", ""]
    return "\n".join(lines)


def task_figure(of_task: list, path: Path) -> Path | None:
    """Every finished picture of one task in one figure, a row per agent and a column per seed
    (a seed not drawn yet says so); None when the task has no picture yet."""
    import matplotlib.pyplot as plt  # the Agg backend: report_saliency chose it

    arms = list(dict.fromkeys(arm for arm, job in of_task if job.finished()))
    if not arms:
        return None
    seeds = sorted({job.seed for _, job in of_task})
    fig, axes = plt.subplots(len(arms), len(seeds), figsize=(3.2 * len(seeds), 4.7 * len(arms)), squeeze=False,
                             layout="constrained")
    for row, arm in zip(axes, arms):
        for axis, seed in zip(row, seeds):
            axis.axis("off")
            job = next((job for name, job in of_task if name == arm and job.seed == seed), None)
            if job is not None and job.finished():
                axis.imshow(plt.imread(job.logdir))
                axis.set_title(f"{ARMS[arm][0]}, seed {seed}", fontsize=9)
            else:
                axis.set_title(f"{ARMS[arm][0]}, seed {seed}: not made yet", fontsize=9)
    aggregate.save(fig, path)
    return path


def report_speed(grid: Grid, args, out_dir: Path) -> str:
    job = speed_jobs(grid, args.root, [])[0][1]
    try:
        result = json.loads(Path(job.logdir).read_text())
        updates = result["updates"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ToolError(f"no benchmark of the {grid.scale} scale at {job.logdir} ({exc}): run `python "
                        f"tools/experiments.py speed --scale {grid.scale} --local 1` first") from None
    rows = []
    for name, row in updates.items():
        rep, precision, form = (name.split("/") + ["", ""])[:3]
        r2 = updates.get("/".join(["r2", precision, form]))
        ratio = row["median_s"] / r2["median_s"] if r2 else None
        hours = row["median_s"] * PAPER_FRAMES / 4 / 3600
        rows.append([rep, precision, form, f"{row['median_s']:.3f}", aggregate.format_number(ratio),
                     f"{hours:.1f}" if grid.scale == "paper" else "—"])
    info = result.get("info", {})
    lines = [f"# speed at the {grid.scale} scale", "", f"The paper's claim (§4): {grid.experiment.claim}.", "",
             f"tools/bench.py on {info.get('gpu') or info.get('machine', '?')} ({info.get('device', '?')}), "
             f"model {info.get('size', '?')}, B × T = {' × '.join(map(str, info.get('batch', [])))}. Update "
             "time is the median of the timed updates; relative to R2-Dreamer's in the same precision and form; "
             "hours: the paper's 252,500 updates (1.01M frames at one update per 4 frames) at that time, "
             "updates alone (no environment steps).", "",
             aggregate.markdown_table(["agent", "precision", "form", "update (s)", "× R2-Dreamer", "hours of updates"],
                                      rows), ""]
    out_dir.mkdir(parents=True, exist_ok=True)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axis = plt.subplots(figsize=(6, 0.4 * len(rows) + 1.2), layout="constrained")
    axis.barh([f"{r[0]} {r[1]} {r[2]}" for r in rows], [float(r[3]) for r in rows], color="C0")
    axis.invert_yaxis()
    axis.set_xlabel("seconds per update (median)")
    figure = out_dir / "speed.png"
    aggregate.save(fig, figure)
    lines += [f"![update time of each agent]({figure.name})", ""]
    return "\n".join(lines)


def report(args) -> int:
    grid = make_grid(args.experiment, args.scale, args.arms, args.tasks, args.seeds)
    out_dir = Path(args.out or os.path.join(experiment_folder(args.root, args.scale, args.experiment), "report"))
    if out_dir.exists() and not out_dir.is_dir():
        raise ToolError(f"--out {out_dir} is a file: give a folder")
    text = {"train": report_train, "saliency": report_saliency, "speed": report_speed}[grid.experiment.kind](
        grid, args, out_dir)
    page = out_dir / f"{grid.name}.md"
    page.write_text(text + "\n")
    print(text)
    print(f"wrote {page} and its figures", file=sys.stderr)
    return 0


# ------------------------------------------------------------------------------------ main
def build_parser():
    parser = _common.ArgumentParser(
        prog="python tools/experiments.py",
        description="The paper's experiments as grids of train.py runs (through tools/sweep.py), at the paper's "
                    "scale or a CPU miniature, and their aggregate report (Agarwal et al. 2021).",
        epilog="Commands: list | EXPERIMENT --scale S [--dry | --local N | --slurm P] [-- flags] | "
               "report EXPERIMENT --scale S. Experiments: " + ", ".join(EXPERIMENTS) + ". docs/experiments.md.")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    commands.add_parser("list", help="every experiment: its claim, arms and runs at both scales",
                        description="Every experiment: its claim, arms and runs at both scales.")

    def scope(sub):
        sub.add_argument("--scale", required=True, choices=SCALES,
                         help="paper: the paper's protocol (GPU cluster); cpu: the miniature of the CPU table")
        sub.add_argument("--root", default="runs/experiments",
                         help="folder of the experiments' run folders (default runs/experiments)")
        sub.add_argument("--arms", default=None, help="only these arms (comma-separated; default all)")
        sub.add_argument("--tasks", default=None, help="only these tasks (comma-separated; default all)")
        sub.add_argument("--seeds", default=None, help="only these seeds (comma-separated; default all)")

    for experiment in EXPERIMENTS.values():
        sub = commands.add_parser(experiment.name, help=f"{experiment.claim} (paper {experiment.section})",
                                  description=f"Run the {experiment.name} experiment: {experiment.claim} "
                                              f"(paper {experiment.section}). Flags after -- go to every run.")
        scope(sub)
        sub.add_argument("--dry", "--dry-run", dest="dry_run", action="store_true",
                         help="print the runs (one command line each); start nothing")
        sweep.add_runner_options(sub)
    sub = commands.add_parser("report", help="aggregate an experiment's runs: markdown table and figures",
                              description="Aggregate an experiment's runs (tools/aggregate.py): a markdown table "
                                          "and figures in --out, the markdown on stdout.")
    sub.add_argument("experiment", choices=tuple(EXPERIMENTS), help="the experiment")
    scope(sub)
    sub.add_argument("--out", default=None, help="folder of the report (default ROOT/SCALE/EXPERIMENT/report)")
    sub.add_argument("--reps", type=int, default=aggregate.REPS,
                     help=f"bootstrap replicates (default {aggregate.REPS:,}, rliable's)")
    sub.add_argument("--seed", type=int, default=0, help="seed of the bootstrap draws (default 0)")
    sub.add_argument("--confidence", type=float, default=aggregate.CONFIDENCE, help="interval coverage (default 0.95)")
    sub.add_argument("--last", type=int, default=1,
                     help="final score: mean of the last K evaluations up to the budget (default 1)")
    sub.add_argument("--columns", type=int, default=4, help="panels per row of the curves (default 4)")
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    extra = []
    if "--" in argv:
        split = argv.index("--")
        argv, extra = argv[:split], argv[split + 1:]
    args = build_parser().parse_args(argv)
    if args.command == "list":
        return list_experiments(args)
    if args.command == "report":
        if extra:
            raise ToolError("report takes no flags after --")
        if args.reps < 1 or args.last < 1 or args.columns < 1:
            raise ToolError("--reps, --last and --columns must be positive")
        if not 0 < args.confidence < 1:
            raise ToolError(f"--confidence must lie between 0 and 1, got {args.confidence:g}")
        return report(args)
    args.experiment = args.command
    sweep.check_runner_options(args, args.dry_run)
    if EXPERIMENTS[args.experiment].kind == "train":
        sweep.check_train_flags(extra)
    return launch(args, extra)


if __name__ == "__main__":
    sys.exit(_common.run_tool(main))
