r"""Aggregate scores over runs and tasks as the field reports them (Agarwal et al., NeurIPS 2021).

The definitions are those of "Deep RL at the Edge of the Statistical Precipice" (Agarwal et al.,
2021) and of its ``rliable`` package, written here in numpy: rliable 1.2.0 fails to import with
pandas 3, this project installs neither of them, and what a final-score table needs of rliable is
a few lines of numpy. This module imports numpy alone (matplotlib and ``tools/plot.py`` only
inside the figure functions), so it can be lifted as one file.

**Final score of a run** (``final_score``): the run's evaluations (``{frame: value}``) up to and
including the first one at a frame ≥ the budget, and of those the mean of the last ``last``
(default 1: the evaluation at the budget, the score at the end of training that rliable's
tables are given). A run without an evaluation at or past the budget has no final score: it is
unfinished and left out of the aggregates (the tables count it). train.py's last act is an
evaluation at a frame ≥ ``--steps`` (paper Algorithm 1), so with the budget = ``--steps`` the
final score is the last evaluation of a finished run.

**Normalised score** (``normalised``): DMC return / 1000 (the most an episode of 1000 frames
can earn), Meta-World (``mw_*``) success rate as it is (the share of the evaluation episodes
that succeeded, paper §4). Both lie in [0, 1].

**Aggregates** over an agent's scores ``x[t]`` (the final scores of the runs of task t; tasks may
have different numbers of runs), as rliable's ``metrics`` module defines them:

    mean            = mean_t  mean_r x[t][r]                    (mean of the per-task means)
    median          = median_t mean_r x[t][r]                   (median of the per-task means)
    IQM             = trim_mean(all x[t][r] pooled, 0.25)        (scipy.stats.trim_mean: sort the N
                      pooled scores, drop ⌊N/4⌋ at each end, average the rest)
    optimality gap  = γ − mean(min(x[t][r], γ)) pooled,  γ = 1

**Confidence intervals**: stratified bootstrap (rliable's ``StratifiedBootstrap``, percentile
method): each of ``reps`` replicates resamples the runs of every task with replacement, n_t
draws within task t (tasks are never mixed, so a task whose runs are identical adds no
variance), recomputes the aggregate, and the interval is the (α/2, 1 − α/2) percentiles of the
replicates (``np.percentile``, linear interpolation), 95 % by default. rliable's default is
50,000 replicates (``REPS``). The draws are fixed by ``seed``: a generator
``np.random.default_rng(seed)`` draws, task by task in order, one ``(reps, n_t)`` array of indices
``rng.integers(0, n_t, size=(reps, n_t))``; the replicates are then evaluated in chunks.

**Probability of improvement** (rliable's ``probability_of_improvement``): for agents X and Y on
the tasks both have runs of,

    P(X > Y) = mean_t  U_t / (m_t n_t),   U_t = #{(i, j): x_i > y_j} + ½ #{(i, j): x_i = y_j}

(U_t the Mann–Whitney U statistic of task t's m_t runs of X against its n_t runs of Y). Its
interval resamples the runs of X and of Y independently within each task (rliable's
``StratifiedIndependentBootstrap``), drawing per task the indices of X and then those of Y.

Shapes: a score set is a list of 1-D arrays, one per task; a bootstrap chunk is a list of 2-D
arrays (replicates, runs of the task).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

REPS = 50_000  # rliable's default number of bootstrap replicates
CONFIDENCE = 0.95
CHUNK = 2_000  # replicates evaluated at once (bounds the memory of the pooled (chunk, N) arrays)
DMC_MAX_RETURN = 1000.0  # an episode of 1000 frames earns at most 1 per frame


# ------------------------------------------------------------------------------------ run scores
def score_key(task: str) -> str:
    """The metrics.jsonl key a task is scored on: ``eval/success`` for Meta-World, ``eval/return``."""
    return "eval/success" if task.startswith("mw_") else "eval/return"


def normalised(task: str, value: float) -> float:
    """DMC return / 1000; a Meta-World success rate as it is; an Atari return human-normalised,
    (return − random) / (human − random) (``suites.atari.human_normalised``)."""
    if task.startswith("mw_"):
        return float(value)
    if task.startswith("atari_"):
        from suites import atari
        return atari.human_normalised(task, value)
    return float(value) / DMC_MAX_RETURN


def final_score(points: dict, budget: float, last: int = 1) -> float | None:
    """The mean of the last ``last`` evaluations up to and including the first at a frame ≥
    ``budget``; None when no evaluation reaches the budget (an unfinished run).

    Args:
        points: {frame: value} of one run's evaluations.
    """
    if last < 1:
        raise ValueError(f"last must be at least 1, got {last}")
    frames = sorted(points)
    reached = [index for index, frame in enumerate(frames) if frame >= budget]
    if not reached:
        return None
    kept = frames[:reached[0] + 1][-last:]
    return float(np.mean([points[frame] for frame in kept]))


# ------------------------------------------------------------------------------------ aggregates
def _rows(samples: list) -> list:
    """Score sets as 2-D arrays (replicates, runs): a list of 1-D arrays becomes one replicate."""
    return [np.asarray(sample, dtype=float).reshape(-1, np.shape(sample)[-1]) for sample in samples]


def _trimmed(pooled: np.ndarray) -> np.ndarray:
    """scipy.stats.trim_mean(·, 0.25) of every row of (R, N): drop ⌊N/4⌋ of each end, average the rest."""
    count = pooled.shape[1]
    cut = int(0.25 * count)
    return np.sort(pooled, axis=1)[:, cut:count - cut].mean(axis=1)


def task_means(samples: list) -> np.ndarray:
    """(R, tasks): the mean over the runs of each task, per replicate."""
    return np.stack([sample.mean(axis=1) for sample in _rows(samples)], axis=1)


def aggregate_mean(samples: list) -> np.ndarray:
    """Mean over tasks of the per-task mean scores, per replicate (R,)."""
    return task_means(samples).mean(axis=1)


def aggregate_median(samples: list) -> np.ndarray:
    """Median over tasks of the per-task mean scores, per replicate (R,)."""
    return np.median(task_means(samples), axis=1)


def aggregate_iqm(samples: list) -> np.ndarray:
    """Interquartile mean of all runs × tasks pooled, per replicate (R,)."""
    return _trimmed(np.concatenate(_rows(samples), axis=1))


def aggregate_optimality_gap(samples: list, gamma: float = 1.0) -> np.ndarray:
    """γ − mean(min(score, γ)) over all runs × tasks pooled, per replicate (R,)."""
    return gamma - np.minimum(np.concatenate(_rows(samples), axis=1), gamma).mean(axis=1)


METRICS = {"IQM": aggregate_iqm, "mean": aggregate_mean, "median": aggregate_median,
           "optimality gap": aggregate_optimality_gap}  # name → statistic; lower is better for the gap


def iqm(scores: list) -> float:
    """The IQM of one score set (a list of per-task 1-D arrays)."""
    return float(aggregate_iqm(scores)[0])


def _improvement(x_samples: list, y_samples: list) -> np.ndarray:
    """P(X > Y) per replicate (R,): the mean over tasks of U_t / (m_t n_t)."""
    per_task = []
    for x, y in zip(_rows(x_samples), _rows(y_samples)):
        greater = (x[:, :, None] > y[:, None, :]).mean(axis=(1, 2))
        ties = (x[:, :, None] == y[:, None, :]).mean(axis=(1, 2))
        per_task.append(greater + 0.5 * ties)
    return np.stack(per_task, axis=1).mean(axis=1)


def probability_of_improvement(x_scores: list, y_scores: list) -> float:
    """P(X > Y): per task the Mann–Whitney U of X's runs against Y's over m·n, averaged over tasks.

    Args:
        x_scores, y_scores: per-task 1-D arrays of the same tasks, in the same order.
    """
    if len(x_scores) != len(y_scores) or not x_scores:
        raise ValueError("the probability of improvement needs the same tasks (at least one) for both agents")
    return float(_improvement(x_scores, y_scores)[0])


# ------------------------------------------------------------------------------------ bootstrap
@dataclass
class Estimate:
    """A point estimate with its bootstrap interval [low, high]."""

    point: float
    low: float
    high: float

    def text(self, digits: int = 3) -> str:
        return f"{self.point:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"


def percentile_interval(replicates: np.ndarray, confidence: float = CONFIDENCE) -> tuple:
    """The (α/2, 1 − α/2) percentiles of the bootstrap replicates, α = 1 − confidence."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    alpha = 100 * (1 - confidence) / 2
    low, high = np.percentile(replicates, [alpha, 100 - alpha])
    return float(low), float(high)


def _check(scores: list) -> list:
    arrays = [np.asarray(task, dtype=float) for task in scores]
    if not arrays or any(task.ndim != 1 or task.size == 0 for task in arrays):
        raise ValueError("a score set is a non-empty list of per-task 1-D arrays, each with at least one run")
    if not all(np.isfinite(task).all() for task in arrays):
        raise ValueError("scores must be finite")
    return arrays


def _replicates(groups: list, statistic, reps: int, seed: int) -> np.ndarray:
    """The statistic on ``reps`` stratified resamples. ``groups``: per task a tuple of 1-D arrays
    resampled independently (one array: one agent; two: X and Y). Indices are drawn group by
    group, array by array, each as ``rng.integers(0, n, size=(reps, n))``."""
    if reps < 1:
        raise ValueError(f"reps must be at least 1, got {reps}")
    rng = np.random.default_rng(seed)
    indices = [[rng.integers(0, len(array), size=(reps, len(array))) for array in group] for group in groups]
    out = np.empty(reps)
    for start in range(0, reps, CHUNK):
        stop = min(reps, start + CHUNK)
        resampled = [[array[index[start:stop]] for array, index in zip(group, drawn)]
                     for group, drawn in zip(groups, indices)]
        out[start:stop] = statistic(*zip(*resampled))
    return out


def stratified_bootstrap(scores: list, statistic, reps: int = REPS, seed: int = 0) -> np.ndarray:
    """(reps,) replicates of ``statistic`` (one of ``METRICS``) with the runs of every task
    resampled with replacement within the task."""
    return _replicates([(task,) for task in _check(scores)], lambda samples: statistic(list(samples)), reps, seed)


def interval(scores: list, statistic, reps: int = REPS, seed: int = 0, confidence: float = CONFIDENCE) -> Estimate:
    """The statistic of the score set with its stratified-bootstrap percentile interval."""
    arrays = _check(scores)
    low, high = percentile_interval(stratified_bootstrap(arrays, statistic, reps, seed), confidence)
    return Estimate(float(statistic(arrays)[0]), low, high)


def improvement_interval(x_scores: list, y_scores: list, reps: int = REPS, seed: int = 0,
                         confidence: float = CONFIDENCE) -> Estimate:
    """P(X > Y) with its interval: X's and Y's runs resampled independently within each task."""
    xs, ys = _check(x_scores), _check(y_scores)
    point = probability_of_improvement(xs, ys)
    replicates = _replicates(list(zip(xs, ys)), lambda x, y: _improvement(list(x), list(y)), reps, seed)
    return Estimate(point, *percentile_interval(replicates, confidence))


# ------------------------------------------------------------------------------------ an experiment
def summarise(scores: dict, reps: int = REPS, seed: int = 0, confidence: float = CONFIDENCE) -> dict:
    """{agent: {metric: Estimate}} for ``scores`` = {agent: {task: [final scores]}} (agents
    without any scored run are left out). Every interval uses its own generator seeded ``seed``."""
    out = {}
    for agent, tasks in scores.items():
        arrays = [np.asarray(values, dtype=float) for values in tasks.values() if len(values)]
        if arrays:
            out[agent] = {name: interval(arrays, statistic, reps, seed, confidence) for name, statistic in METRICS.items()}
    return out


def improvements(scores: dict, pairs, reps: int = REPS, seed: int = 0, confidence: float = CONFIDENCE) -> dict:
    """{(x, y): (tasks, Estimate)}: P(X > Y) over the tasks both agents have scored runs of
    (pairs without a shared task are left out)."""
    out = {}
    for x, y in pairs:
        shared = [task for task in scores.get(x, {}) if len(scores[x][task]) and len(scores.get(y, {}).get(task, ()))]
        if shared:
            estimate = improvement_interval([np.asarray(scores[x][task], float) for task in shared],
                                            [np.asarray(scores[y][task], float) for task in shared],
                                            reps, seed, confidence)
            out[x, y] = (shared, estimate)
    return out


def markdown_table(header: list, rows: list) -> str:
    """A markdown table (cells as given, ``|`` escaped)."""
    def line(cells):
        return "| " + " | ".join(str(cell).replace("|", "\\|") for cell in cells) + " |"
    return "\n".join([line(header), line(["---"] * len(header)), *(line(row) for row in rows)])


# ------------------------------------------------------------------------------------ figures
def intervals_figure(summaries: dict, labels: dict | None = None):
    """Aggregate metrics with their intervals, rliable's interval-estimate plot: one row per
    suite (``summaries`` = {suite: summarise(...)}), one panel per metric, one bar per agent."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = labels or {}
    agents = list(dict.fromkeys(agent for summary in summaries.values() for agent in summary))
    colours = {agent: f"C{index}" for index, agent in enumerate(agents)}
    rows = max(1, len(summaries))
    fig, axes = plt.subplots(rows, len(METRICS), figsize=(3.2 * len(METRICS), 0.5 + 0.45 * len(agents) * rows + 0.6),
                             squeeze=False, layout="constrained")
    for row, (suite, summary) in zip(axes, summaries.items()):
        names = [agent for agent in agents if agent in summary]
        for axis, metric in zip(row, METRICS):
            for position, agent in enumerate(names):
                estimate = summary[agent][metric]
                axis.barh(position, estimate.high - estimate.low, left=estimate.low, height=0.6,
                          color=colours[agent], alpha=0.55)
                axis.plot([estimate.point] * 2, [position - 0.3, position + 0.3], color="k", linewidth=1.5)
            axis.set_yticks(range(len(names)))
            if axis is row[0]:
                axis.set_yticklabels([labels.get(agent, agent) for agent in names])
            else:
                axis.tick_params(labelleft=False)
            axis.set_title(f"{suite}: {metric}" if len(summaries) > 1 else metric, fontsize=9)
            axis.tick_params(labelsize=8)
            axis.grid(axis="x", alpha=0.3, linewidth=0.5)
            axis.use_sticky_edges = False  # a bar's edge would pin the axis: an interval flush with the frame
            axis.margins(x=0.05)
            axis.invert_yaxis()
    fig.supxlabel("normalised score (DMC return / 1000, Meta-World success rate); bars: 95 % CI", fontsize=8)
    return fig


def curves_figure(panels: dict, labels: dict | None = None, columns: int = 4):
    """Per-task learning curves, mean over seeds with their min–max band, drawn by
    ``tools/plot.py``'s ``make_figure``. ``panels``: {task: {agent: [{frame: value} per seed]}}."""
    from tools import plot
    groups = {(task, "pixels"): {agent: plot.Group(task, "pixels", agent, score_key(task), [], seeds)
                                 for agent, seeds in agents.items() if any(seeds)}
              for task, agents in panels.items()}
    groups = {panel: agents for panel, agents in groups.items() if agents}
    return plot.make_figure(groups, {}, (), columns=columns, xlim="runs", labels=labels)


def monitor_figure(panels: dict, labels: dict | None = None, columns: int = 4):
    """Training-metric curves (the collapse monitor), mean over seeds with their min–max band.
    ``panels``: {(title, metric key): {agent: [{frame: value} per seed]}}; the title heads the panel."""
    from tools import plot
    groups = {(title, "pixels"): {agent: plot.Group(title, "pixels", agent, key, [], seeds)
                                  for agent, seeds in agents.items() if any(seeds)}
              for (title, key), agents in panels.items()}
    groups = {panel: agents for panel, agents in groups.items() if agents}
    return plot.make_figure(groups, {}, (), columns=columns, xlim="runs", labels=labels)


def save(fig, path) -> None:
    import matplotlib.pyplot as plt
    try:
        fig.savefig(path, dpi=100)
    finally:
        plt.close(fig)


def format_number(value: float | None, digits: int = 3) -> str:
    return "—" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}g}"
