r"""Learning curves of training runs beside the published ones (paper §4), and a table of final scores.

    python tools/plot.py runs/dmc --out curves.png
    python tools/plot.py runs/dmc/walker_walk/seed0 runs/dmc/walker_walk/seed100 --reference dreamerv3
    python tools/plot.py runs/metaworld --metric train/loss/r2 --out r2_loss.png

Each RUN_DIR is a run folder (``config.json`` + ``metrics.jsonl``, what ``train.py --logdir``
writes) or a folder holding run folders at any depth; any mix of tasks, observation types, agents
and seeds. Runs are grouped by task and observation type (one panel each) and, within a panel, by
agent (``rep_loss``: ``r2`` is R2-Dreamer, ``dreamer`` the DreamerV3 decoder baseline,
``infonce`` and ``dreamerpro`` the other baselines); the runs of a group are its seeds. A warning names any other setting that differs inside a group.

**What is plotted**: the evaluation score against environment frames (action repeat included,
the ``step`` of metrics.jsonl): ``eval/return`` for DMC, ``eval/success`` (the share of greedy
episodes that succeeded, as a success rate) for Meta-World tasks (``mw_*``); ``--metric KEY``
plots any other key of metrics.jsonl (``train/loss/r2``, ``episode/return``, …) for every
panel. Several records of one seed at one frame (``episode/return`` of parallel envs) are
averaged first. The line is the mean over seeds, the band their min–max; ``--seeds`` adds each seed's own
curve as a thin line.

**Runs in progress**: seeds of different lengths are fine. At each frame the mean and the band
are taken over the seeds that have a point at that frame, so the end of a curve may rest on
fewer seeds than its start. Training metrics are logged at frames that may differ between
seeds: ``--bin FRAMES`` averages each seed's points within bins of that width first, so that
seeds line up.

**Reference band**: ``--reference`` (default ``all``) overlays the published per-seed learning
curves of DreamerV3 and DrQ-v2 (``docs/data/reference_curves.csv``, see ``docs/data/README.md``
for source, licence and binning) for the tasks that have them: pixel runs against the
``dmc_vision`` curves, ``--obs state`` runs against ``dmc_proprio`` (DreamerV3 only). Only the
default evaluation metric of DMC tasks has a reference. The published curves are
training-episode returns of each method's own setup against environment frames of the DMC
budget: a band to read a run against, not a curve to match point for point.

**Crafter** runs (``crafter_*``) also get their Crafter score (Hafner, 2021) printed: the
geometric mean over the 22 achievements of 1 + each achievement's success rate in percent, less 1
(``suites.crafter.crafter_score``), the success rates over all of a run's training episodes
(``episode/log_achievement_*``, the counts at each episode's end), as the Crafter paper reports it.

**The table** (stdout): per panel and agent, the final score — for each seed the mean of its
evaluations in the last 50,000 frames of the group's curve, i.e. at frames in (L − 50k, L]
where L is the group's last frame, then the mean over the seeds that have a point there (and
their min–max) — beside each reference method's final value by the same definition: the mean of
the per-seed points in the last 50k frames of the published curve (the seeds-weighted mean of
its bins there). For a run that has not reached the published budget, the reference's value in
the run's own window is given beside it.

The figure is written with matplotlib's Agg backend (no display needed); the run folders are
only read.
"""

from __future__ import annotations

import csv
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

from tools import _common  # noqa: E402
from tools._common import ToolError  # noqa: E402

REFERENCE_CSV = _common.REPO / "docs" / "data" / "reference_curves.csv"
REFERENCE_METHODS = ("dreamerv3", "drqv2")
REFERENCE_NAMES = {"dreamerv3": "DreamerV3 (published)", "drqv2": "DrQ-v2 (published)"}
AGENT_NAMES = {"r2": "R2-Dreamer", "dreamer": "DreamerV3 decoder", "infonce": "Dreamer-InfoNCE",
               "dreamerpro": "DreamerPro"}  # rep_loss → label (this code)
FINAL_WINDOW = 50_000  # frames: the final score averages the evaluations in the last 50k frames
# Settings that may differ between the seeds of one group without a warning (logistics only).
SEED_FIELDS = {"seed", "logdir", "device", "steps", "compile", "amp", "replay_on_device", "keep_freed_memory",
               "dry_run", "max_skips", "eval_every", "log_every", "replay_capacity"}


# ------------------------------------------------------------------------------------ data
@dataclass
class Run:
    path: Path
    config: dict
    records: list

    @property
    def task(self) -> str:
        return self.config["task"]

    @property
    def obs(self) -> str:
        return self.config.get("obs", "pixels")

    @property
    def agent(self) -> str:
        return self.config.get("rep_loss", "r2")


@dataclass
class Curve:
    """Points of one curve: frames (ascending) with mean, min and max over seeds, and the seed
    count at each frame."""

    frames: list
    mean: list
    low: list
    high: list
    count: list = field(default_factory=list)


def load_runs(paths) -> list[Run]:
    return [Run(path, _common.read_config(path), _common.read_metrics(path)) for path in _common.find_runs(paths)]


def default_metric(task: str) -> str:
    """``eval/success`` (success rate) for Meta-World tasks, ``eval/return`` for the others (§4)."""
    return "eval/success" if task.startswith("mw_") else "eval/return"


def seed_points(records, key: str, bin_frames: int = 0) -> dict:
    """{frame: value} of one run for ``key``: the records at one frame averaged (parallel envs
    end episodes at the same frame); with ``bin_frames`` > 0 the records in
    [k·bin, (k+1)·bin) are averaged and put at the bin's centre. Non-numeric and non-finite
    values are left out."""
    sums: dict = {}
    for record in records:
        value = record.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            continue
        frame = record["step"]
        if bin_frames > 0:
            frame = (frame // bin_frames) * bin_frames + bin_frames / 2
        total, count = sums.get(frame, (0.0, 0))
        sums[frame] = (total + value, count + 1)
    return {frame: total / count for frame, (total, count) in sorted(sums.items())}


def aggregate(seeds: list) -> Curve:
    """Mean and min–max over seeds at every frame any seed has, each frame over the seeds that
    have a point there (runs in progress: seeds of different lengths)."""
    frames = sorted({frame for points in seeds for frame in points})
    curve = Curve([], [], [], [], [])
    for frame in frames:
        values = [points[frame] for points in seeds if frame in points]
        curve.frames.append(frame)
        curve.mean.append(sum(values) / len(values))
        curve.low.append(min(values))
        curve.high.append(max(values))
        curve.count.append(len(values))
    return curve


@dataclass
class Final:
    """Final score of a group: ``mean`` over ``seeds`` seeds (of ``total``) of their mean in the
    window (``last`` − 50k, ``last``]; ``low``/``high`` the min and max of those seed means."""

    mean: float
    low: float
    high: float
    seeds: int
    total: int
    last: float


def final_score(seeds: list, window: int = FINAL_WINDOW) -> Final | None:
    """Per seed the mean of its points at frames in (L − window, L], L the last frame of any
    seed; then the mean (and min, max) over the seeds with a point in the window."""
    if not any(seeds):
        return None
    last = max(frame for points in seeds for frame in points)
    per_seed = []
    for points in seeds:
        inside = [value for frame, value in points.items() if last - window < frame <= last]
        if inside:
            per_seed.append(sum(inside) / len(inside))
    return Final(sum(per_seed) / len(per_seed), min(per_seed), max(per_seed), len(per_seed), len(seeds), last)


def read_reference(path: Path = REFERENCE_CSV) -> dict:
    """{(suite, method, task): Curve} from the reference CSV (columns suite, method, task, frames,
    mean, min, max, seeds; one row per 10k-frame bin)."""
    try:
        with open(path, newline="") as handle:
            rows = list(csv.DictReader(handle))
    except OSError as exc:
        raise ToolError(f"reference curves not readable: {path} ({exc}); use --reference none") from None
    curves: dict = {}
    try:
        for row in rows:
            curve = curves.setdefault((row["suite"], row["method"], row["task"]), Curve([], [], [], [], []))
            curve.frames.append(float(row["frames"]))
            curve.mean.append(float(row["mean"]))
            curve.low.append(float(row["min"]))
            curve.high.append(float(row["max"]))
            curve.count.append(int(row["seeds"]))
    except (KeyError, ValueError, TypeError) as exc:
        raise ToolError(f"{path}: not a reference-curve table ({exc})") from None
    for curve in curves.values():
        order = sorted(range(len(curve.frames)), key=curve.frames.__getitem__)
        for name in ("frames", "mean", "low", "high", "count"):
            values = getattr(curve, name)
            setattr(curve, name, [values[index] for index in order])
    return curves


def reference_suite(obs: str) -> str:
    """Pixel runs compare with the published dmc_vision curves, ``--obs state`` with dmc_proprio."""
    return "dmc_proprio" if obs == "state" else "dmc_vision"


def reference_window_mean(curve: Curve, last: float, window: int = FINAL_WINDOW) -> float | None:
    """Mean of a reference curve's per-seed points at frames in (last − window, last]: each bin's
    mean weighted by its seed count (a bin holds the per-seed averages of its 10k frames)."""
    inside = [(mean, count) for frame, mean, count in zip(curve.frames, curve.mean, curve.count)
              if last - window < frame <= last]
    if not inside:
        return None
    return sum(mean * count for mean, count in inside) / sum(count for _, count in inside)


def reference_final(curve: Curve, window: int = FINAL_WINDOW) -> float:
    """The published final value: ``reference_window_mean`` over the curve's last 50k frames."""
    return reference_window_mean(curve, curve.frames[-1], window)


# ------------------------------------------------------------------------------------ groups
@dataclass
class Group:
    task: str
    obs: str
    agent: str
    metric: str
    runs: list
    seeds: list  # per run: {frame: value}


def group_runs(runs: list, metric: str | None, bin_frames: int) -> tuple:
    """({(task, obs): {agent: Group}}, [runs left out]): panels in sorted order, R2-Dreamer first
    within a panel; a run without a point of the metric (yet) is left out."""
    panels: dict = {}
    left_out = []
    for run in runs:
        key = metric or default_metric(run.task)
        points = seed_points(run.records, key, bin_frames)
        if not points:
            left_out.append((run, key))
            continue
        agents = panels.setdefault((run.task, run.obs), {})
        group = agents.setdefault(run.agent, Group(run.task, run.obs, run.agent, key, [], []))
        group.runs.append(run)
        group.seeds.append(points)
    for agents in panels.values():
        for group in agents.values():
            check_group(group)
    ordered = {panel: dict(sorted(panels[panel].items(), key=lambda item: agent_order(item[0])))
               for panel in sorted(panels)}
    return ordered, left_out


def agent_order(agent: str):
    """R2-Dreamer first, then the other agents by name (colours and table rows follow it)."""
    return (agent != "r2", agent)


def check_group(group: Group) -> None:
    """Warn when the seeds of a group differ in a setting other than seed/logistics, or repeat a seed."""
    configs = [run.config for run in group.runs]
    # settings every run records (a run from before a setting existed does not record it)
    names = sorted(set.intersection(*(set(config) for config in configs)) - SEED_FIELDS)
    differ = [name for name in names if len({repr(config.get(name)) for config in configs}) > 1]
    label = f"{group.task} ({group.obs}, {group.agent})"
    if differ:
        _common.warn(f"the runs of {label} differ in " + ", ".join(
            f"{name} ({', '.join(sorted({str(config.get(name)) for config in configs}))})" for name in differ)
            + ": plotted as seeds of one agent all the same")
    seeds = [config.get("seed") for config in configs]
    repeated = sorted({seed for seed in seeds if seeds.count(seed) > 1}, key=str)
    if repeated:
        _common.warn(f"{label}: seed {', '.join(map(str, repeated))} appears in more than one run folder")


# ------------------------------------------------------------------------------------ output
def agent_label(agent: str) -> str:
    return f"{AGENT_NAMES.get(agent, agent)} (this code)"


def frames_text(frames: float) -> str:
    """1000000 → '1M', 250000 → '250k', 600 → '600'."""
    if abs(frames) >= 1e6:
        return f"{frames / 1e6:g}M"
    if abs(frames) >= 1e3:
        return f"{frames / 1e3:g}k"
    return f"{frames:g}"


def metric_label(metric: str) -> str:
    return {"eval/return": "return", "eval/success": "success rate"}.get(metric, metric)


def panel_title(task: str, obs: str) -> str:
    return f"{task} (state)" if obs == "state" else task


def make_figure(panels: dict, references: dict, methods: tuple, columns: int = 4, xlim: str = "all",
                labels: dict | None = None, seeds: bool = False):
    """The matplotlib figure (Agg backend): one panel per (task, obs); per agent the mean over
    seeds and the min–max band (with ``seeds``, also each seed's own curve as a thin line); the
    reference bands of ``methods`` where the panel's task has them and the panel shows
    eval/return. ``labels``: legend names of agents ({agent: name}; the others get ``agent_label``)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    agents = sorted({agent for groups in panels.values() for agent in groups}, key=agent_order)
    colors = {agent: f"C{index}" for index, agent in enumerate(agents)}
    reference_colors = {"dreamerv3": "0.45", "drqv2": "#b5892d"}
    count = len(panels)
    columns = max(1, min(columns, count))
    rows = math.ceil(count / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.6 * columns, 2.8 * rows + 0.5), squeeze=False,
                             layout="constrained")
    handles: dict = {}
    for axis, ((task, obs), groups) in zip(axes.flat, panels.items()):
        curves = {agent: aggregate(group.seeds) for agent, group in groups.items()}
        run_end = max(curve.frames[-1] for curve in curves.values())
        metrics = {group.metric for group in groups.values()}
        for method in methods if metrics == {"eval/return"} else ():  # the published curves are returns
            curve = references.get((reference_suite(obs), method, task))
            if curve is None:
                continue
            if xlim == "runs":  # the reference up to the first bin past the runs' last frame
                keep = next((index + 1 for index, frame in enumerate(curve.frames) if frame >= run_end),
                            len(curve.frames))
                curve = Curve(*(values[:keep] for values in (curve.frames, curve.mean, curve.low, curve.high,
                                                             curve.count)))
            color = reference_colors.get(method, "0.6")
            axis.fill_between(curve.frames, curve.low, curve.high, color=color, alpha=0.15, linewidth=0)
            line, = axis.plot(curve.frames, curve.mean, color=color, linewidth=1.0, linestyle="--")
            handles.setdefault(REFERENCE_NAMES.get(method, method), line)
        for agent, curve in curves.items():
            color = colors[agent]
            axis.fill_between(curve.frames, curve.low, curve.high, color=color, alpha=0.25, linewidth=0)
            line, = axis.plot(curve.frames, curve.mean, color=color, linewidth=1.6,
                              marker="o" if len(curve.frames) <= 30 else None, markersize=3)
            for points in groups[agent].seeds if seeds else ():
                axis.plot(list(points), list(points.values()), color=color, linewidth=0.7, alpha=0.6)
            handles.setdefault((labels or {}).get(agent) or agent_label(agent), line)
        axis.set_title(panel_title(task, obs), fontsize=10)
        axis.set_xlabel("frames", fontsize=9)
        axis.set_ylabel(", ".join(sorted(metric_label(metric) for metric in metrics)), fontsize=9)
        if metrics == {"eval/success"}:
            axis.set_ylim(-0.03, 1.03)
        if xlim == "runs" and run_end > 0:
            axis.set_xlim(-0.02 * run_end, run_end * 1.02)
        axis.xaxis.set_major_formatter(FuncFormatter(lambda value, _: frames_text(value)))
        axis.tick_params(labelsize=8)
        axis.grid(alpha=0.3, linewidth=0.5)
    for axis in list(axes.flat)[count:]:
        axis.set_visible(False)
    if handles:
        ours = [label for label in handles if label.endswith("(this code)")]
        order = ours + [label for label in handles if label not in ours]
        fig.legend([handles[label] for label in order], order, loc="outside lower center",
                   ncol=max(1, min(len(handles), int(3.6 * columns / 2.7))), fontsize=9, frameon=False)
    return fig


def plot(panels: dict, references: dict, methods: tuple, out: Path, columns: int = 4, dpi: int = 100,
         xlim: str = "all", seeds: bool = False) -> None:
    """Write ``make_figure``'s figure to ``out``."""
    import matplotlib.pyplot as plt
    fig = make_figure(panels, references, methods, columns, xlim, seeds=seeds)
    try:
        fig.savefig(out, dpi=dpi)
    except (OSError, ValueError) as exc:
        raise ToolError(f"cannot write {out}: {exc}") from None
    finally:
        plt.close(fig)


def number_text(value: float | None) -> str:
    if value is None:
        return "—"
    return f"{value:.3g}" if abs(value) < 10 else f"{value:.1f}"


def table(panels: dict, references: dict, methods: tuple, window: int = FINAL_WINDOW) -> str:
    """The final-score table (see the module docstring for the definition)."""
    header = ["task", "obs", "agent", "metric", "seeds", "frames", "final (ours) [min, max]",
              *[f"{method} final" for method in methods]]
    rows = [header]
    for (task, obs), groups in panels.items():
        for agent, group in groups.items():
            final = final_score(group.seeds, window)
            cells = [task, obs, agent, group.metric, f"{final.seeds}/{final.total}", f"{final.last:,.0f}",
                     f"{number_text(final.mean)} [{number_text(final.low)}, {number_text(final.high)}]"]
            for method in methods:
                curve = references.get((reference_suite(obs), method, task))
                if curve is None or group.metric != "eval/return":
                    cells.append("—")
                    continue
                text = number_text(reference_final(curve, window))
                if final.last < curve.frames[-1] - window:  # the run is short of the published budget
                    text += f" ({number_text(reference_window_mean(curve, final.last, window))} at {frames_text(final.last)})"
                cells.append(text)
            rows.append(cells)
    widths = [max(len(row[column]) for row in rows) for column in range(len(header))]
    lines = ["  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip() for row in rows]
    notes = [f"final: per seed the mean of its points in the last {window:,} frames of the group's curve, then the "
             "mean over the seeds with a point there\n(seeds: those / all); reference: the same on the published "
             "per-seed curves"]
    if any(final_score(group.seeds, window).seeds < len(group.seeds)
           for groups in panels.values() for group in groups.values()):
        notes.append("some seeds have no point in their group's last window (runs in progress)")
    return "\n".join(lines + notes)


# ------------------------------------------------------------------------------------ main
def crafter_lines(runs: list) -> list:
    """One line per Crafter run: its Crafter score over all its training episodes (the 22
    achievements' success rates from ``episode/log_achievement_*``)."""
    from suites import crafter
    lines = []
    for run in runs:
        if not run.task.startswith("crafter_"):
            continue
        episodes = [{key[len("episode/"):]: value for key, value in record.items()
                     if key.startswith("episode/log_achievement_")} for record in run.records]
        episodes = [episode for episode in episodes if episode]
        if not episodes:
            lines.append(f"Crafter score of {run.path}: no training episode with achievements yet")
            continue
        keys = [key for key in crafter.LOG_KEYS if all(key in episode for episode in episodes)]
        score = crafter.crafter_score(crafter.success_rates(episodes, keys))
        lines.append(f"Crafter score of {run.path}: {score:.2f} % over {len(episodes)} training episodes "
                     f"({len(keys)} achievements)")
    return lines


def parse_args(argv=None):
    parser = _common.ArgumentParser(
        prog="python tools/plot.py",
        description="Plot eval curves of run folders (mean over seeds, min–max band) beside the published "
                    "reference curves, and print a table of final scores.",
        epilog="RUN_DIR may be a run folder or a folder holding run folders (e.g. runs/dmc). "
               "Runs still in progress work: each frame's mean and band use the seeds that have a point there.")
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run folders, or folders that hold them")
    parser.add_argument("--out", default="curves.png", help="figure file (.png, .pdf, .svg; default curves.png)")
    parser.add_argument("--reference", default="all", choices=("none", *REFERENCE_METHODS, "all"),
                        help="published curves to overlay and tabulate (default all)")
    parser.add_argument("--metric", default=None,
                        help="metrics.jsonl key to plot for every panel (default: eval/return, "
                             "eval/success for Meta-World)")
    parser.add_argument("--bin", type=int, default=0, metavar="FRAMES",
                        help="average each seed's points in bins of this many frames first (for training "
                             "metrics logged at frames that differ between seeds; default 0: exact frames)")
    parser.add_argument("--xlim", default="all", choices=("all", "runs"),
                        help="x range: all (runs and the whole reference curve) or runs (up to the runs' last frame)")
    parser.add_argument("--seeds", action="store_true",
                        help="also draw each seed's own curve (a thin line of its agent's colour)")
    parser.add_argument("--columns", type=int, default=4, help="panels per row (default 4)")
    parser.add_argument("--dpi", type=int, default=100, help="figure resolution (default 100)")
    args = parser.parse_args(argv)
    if args.bin < 0:
        raise ToolError(f"--bin must be 0 or a positive number of frames, got {args.bin}")
    if args.columns < 1 or args.dpi < 1:
        raise ToolError("--columns and --dpi must be positive")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    out = Path(args.out)
    if out.suffix.lower().lstrip(".") not in ("png", "pdf", "svg", "jpg", "jpeg"):
        raise ToolError(f"--out {args.out}: give a .png, .pdf, .svg or .jpg file name")
    if out.is_dir():
        raise ToolError(f"--out {args.out} is a folder: give a file name")
    runs = load_runs(args.runs)
    for run in runs:
        if run.path.resolve() in out.resolve().parents:
            raise ToolError(f"--out {args.out} lies inside the run folder {run.path}: tools do not write into runs")
    panels, left_out = group_runs(runs, args.metric, args.bin)
    if not panels:
        key = args.metric or "eval/return (eval/success for Meta-World)"
        present = sorted({name for run in runs for record in run.records for name in record} - {"step"})
        raise ToolError(f"none of the {len(runs)} run(s) has a record of {key} yet"
                        + (f" (keys present: {', '.join(present)})" if present else ""))
    for run, key in left_out:
        _common.warn(f"{run.path}: no {key!r} in metrics.jsonl yet, left out")
    methods = () if args.reference == "none" else REFERENCE_METHODS if args.reference == "all" else (args.reference,)
    references = read_reference() if methods else {}
    plot(panels, references, methods, out, columns=args.columns, dpi=args.dpi, xlim=args.xlim, seeds=args.seeds)
    print(table(panels, references, methods))
    for line in crafter_lines(runs):
        print(line)
    print(f"wrote {out} ({len(panels)} panel(s), {len(runs)} run(s))", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(_common.run_tool(main))
