"""tools/aggregate.py: final scores, the aggregates (IQM by hand and against scipy), the stratified
bootstrap against a written-out loop with the same draws, stratification as a property, and the
probability of improvement against a double loop."""

import math

import numpy as np
import pytest

from tools import aggregate

# Three tasks with 3, 4 and 5 runs (ragged, as with runs still missing), ties included.
RAGGED = [np.array([0.2, 0.5, 0.5]), np.array([0.9, 0.1, 0.4, 0.4]), np.array([0.3, 0.8, 0.6, 0.7, 1.2])]


# ------------------------------------------------------------------------------------ run scores
def test_final_score_is_the_evaluation_at_the_budget_or_the_mean_of_the_last_k():
    points = {0: 1.0, 10_000: 2.0, 20_000: 3.0, 30_000: 4.0}
    assert aggregate.final_score(points, 20_000) == 3.0  # the first evaluation at ≥ the budget
    assert aggregate.final_score(points, 15_000) == 3.0
    assert aggregate.final_score(points, 20_000, last=2) == 2.5  # evaluations after the budget never count
    assert aggregate.final_score(points, 30_000, last=10) == 2.5  # fewer than k: all of them
    assert aggregate.final_score(points, 30_001) is None  # unfinished
    assert aggregate.final_score({}, 0) is None
    with pytest.raises(ValueError):
        aggregate.final_score(points, 0, last=0)


def test_normalised_scores_and_metrics():
    assert aggregate.normalised("walker_walk", 640.0) == pytest.approx(0.64)
    assert aggregate.normalised("reacher_subtle", 1000.0) == 1.0
    assert aggregate.normalised("mw_reach", 0.7) == 0.7
    assert aggregate.score_key("mw_reach") == "eval/success"
    assert aggregate.score_key("cartpole_swingup_subtle") == "eval/return"


# ------------------------------------------------------------------------------------ aggregates
def test_iqm_by_hand():
    # pooled and sorted: 0.1 0.2 0.3 0.4 0.5 0.6 0.8 0.9; ⌊8/4⌋ = 2 dropped at each end
    assert aggregate.iqm([np.array([0.1, 0.9, 0.5, 0.3]), np.array([0.2, 0.8, 0.6, 0.4])]) == pytest.approx(0.45)
    # 12 pooled values of RAGGED: sorted 0.1 0.2 0.3 0.4 0.4 0.5 0.5 0.6 0.7 0.8 0.9 1.2, 3 dropped each end
    assert aggregate.iqm(RAGGED) == pytest.approx((0.4 + 0.4 + 0.5 + 0.5 + 0.6 + 0.7) / 6)
    # five runs: one dropped at each end (scipy: int(0.25 * 5) = 1)
    assert aggregate.iqm([np.array([5.0, 1.0, 3.0, 2.0, 100.0])]) == pytest.approx(10 / 3)
    assert aggregate.iqm([np.array([0.7])]) == 0.7


def test_iqm_equals_scipy_trim_mean():
    scipy_stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(3)
    for sizes in ([5] * 20, [3, 7, 1, 4], [2, 2]):
        scores = [rng.random(size) for size in sizes]
        assert aggregate.iqm(scores) == pytest.approx(scipy_stats.trim_mean(np.concatenate(scores), 0.25))


def test_mean_median_and_optimality_gap_by_hand():
    means = [0.4, 0.45, 0.72]  # per-task means of RAGGED
    assert aggregate.aggregate_mean(RAGGED)[0] == pytest.approx(sum(means) / 3)
    assert aggregate.aggregate_median(RAGGED)[0] == pytest.approx(0.45)
    pooled = np.concatenate(RAGGED)
    assert aggregate.aggregate_optimality_gap(RAGGED)[0] == pytest.approx(1 - np.minimum(pooled, 1).mean())
    assert aggregate.aggregate_optimality_gap([np.array([1.5, 2.0])])[0] == 0.0  # at or above γ = 1: no gap


def written_out_u(x, y):
    """Mann–Whitney U / (m n) by a double loop: a win counts 1, a tie ½."""
    total = 0.0
    for a in x:
        for b in y:
            total += 1.0 if a > b else 0.5 if a == b else 0.0
    return total / (len(x) * len(y))


def test_probability_of_improvement_equals_a_double_loop():
    rng = np.random.default_rng(0)
    x = [rng.integers(0, 4, size) / 4 for size in (5, 3, 6)]  # coarse values: many ties
    y = [rng.integers(0, 4, size) / 4 for size in (4, 5, 2)]
    expected = np.mean([written_out_u(a, b) for a, b in zip(x, y)])
    assert aggregate.probability_of_improvement(x, y) == pytest.approx(expected)
    assert aggregate.probability_of_improvement([np.array([1.0, 2.0])], [np.array([1.0, 2.0])]) == 0.5
    assert aggregate.probability_of_improvement([np.array([3.0])], [np.array([1.0, 2.0])]) == 1.0
    with pytest.raises(ValueError):
        aggregate.probability_of_improvement(x, y[:2])


# ------------------------------------------------------------------------------------ bootstrap
def written_out_bootstrap(scores, statistic, reps, seed, confidence=0.95):
    """The stratified bootstrap with plain loops: the documented draws (task by task, one
    (reps, n) array of indices each), then every replicate resampled and scored one by one."""
    rng = np.random.default_rng(seed)
    draws = [rng.integers(0, len(task), size=(reps, len(task))) for task in scores]
    replicates = []
    for rep in range(reps):
        resampled = [[float(task[i]) for i in draw[rep]] for task, draw in zip(scores, draws)]
        replicates.append(statistic(resampled))
    alpha = 100 * (1 - confidence) / 2
    return tuple(np.percentile(replicates, [alpha, 100 - alpha]))


def loop_iqm(tasks):
    pooled = sorted(value for task in tasks for value in task)
    cut = len(pooled) // 4
    kept = pooled[cut:len(pooled) - cut]
    return sum(kept) / len(kept)


def loop_mean(tasks):
    return sum(sum(task) / len(task) for task in tasks) / len(tasks)


def loop_median(tasks):
    means = sorted(sum(task) / len(task) for task in tasks)
    middle = len(means) // 2
    return means[middle] if len(means) % 2 else (means[middle - 1] + means[middle]) / 2


@pytest.mark.parametrize("statistic, loop", [(aggregate.aggregate_iqm, loop_iqm), (aggregate.aggregate_mean, loop_mean),
                                             (aggregate.aggregate_median, loop_median)])
def test_stratified_bootstrap_equals_the_written_out_loop(statistic, loop):
    estimate = aggregate.interval(RAGGED, statistic, reps=2000, seed=7)
    low, high = written_out_bootstrap(RAGGED, loop, reps=2000, seed=7)
    assert (estimate.low, estimate.high) == pytest.approx((low, high), abs=1e-12)
    assert estimate.point == pytest.approx(loop(RAGGED))
    assert estimate.low <= estimate.point <= estimate.high and estimate.low < estimate.high


def test_the_same_seed_gives_the_same_interval_and_chunks_change_nothing(monkeypatch):
    first = aggregate.interval(RAGGED, aggregate.aggregate_iqm, reps=2000, seed=11)
    again = aggregate.interval(RAGGED, aggregate.aggregate_iqm, reps=2000, seed=11)
    assert (first.low, first.high) == (again.low, again.high)
    replicates = [aggregate.stratified_bootstrap(RAGGED, aggregate.aggregate_iqm, 2000, seed) for seed in (11, 11, 12)]
    assert np.array_equal(replicates[0], replicates[1]) and not np.array_equal(replicates[0], replicates[2])
    monkeypatch.setattr(aggregate, "CHUNK", 7)  # replicates evaluated 7 at a time: the same draws, same result
    chunked = aggregate.interval(RAGGED, aggregate.aggregate_iqm, reps=2000, seed=11)
    assert (chunked.low, chunked.high) == (first.low, first.high)


def test_resampling_stays_within_each_task():
    # Every task's runs are identical: resampling within a task changes nothing, so every
    # interval collapses onto its point. (Resampling the pooled runs across tasks would not.)
    constant = [np.full(4, 0.2), np.full(3, 0.9), np.full(5, 0.5)]
    for name, statistic in aggregate.METRICS.items():
        estimate = aggregate.interval(constant, statistic, reps=500, seed=0)
        assert estimate.low == pytest.approx(estimate.point) and estimate.high == pytest.approx(estimate.point), name
    rng = np.random.default_rng(0)
    pooled = np.concatenate(constant)
    across = [pooled[rng.integers(0, pooled.size, pooled.size)].mean() for _ in range(500)]
    assert np.std(across) > 0.05  # what stratification prevents

    # A task with identical runs adds no variance: next to a varied task its replicates of the
    # mean are the varied task's own bootstrap means, halved, plus a constant.
    varied = np.array([0.1, 0.4, 0.8, 0.3, 0.6])
    with_constant = aggregate.stratified_bootstrap([np.full(3, 0.5), varied], aggregate.aggregate_mean, 4000, seed=1)
    alone = aggregate.stratified_bootstrap([varied], aggregate.aggregate_mean, 4000, seed=2)
    assert np.std(with_constant) == pytest.approx(np.std(alone) / 2, rel=0.06)
    assert np.mean(with_constant) == pytest.approx(0.25 + varied.mean() / 2, abs=0.01)


def test_improvement_interval_equals_the_written_out_loop():
    x = [np.array([0.5, 0.7, 0.9]), np.array([0.2, 0.2, 0.6, 0.4])]
    y = [np.array([0.4, 0.8]), np.array([0.2, 0.3, 0.1])]
    reps, seed = 1500, 5
    rng = np.random.default_rng(seed)
    draws = []
    for a, b in zip(x, y):  # per task: X's indices, then Y's
        draws.append((rng.integers(0, len(a), size=(reps, len(a))), rng.integers(0, len(b), size=(reps, len(b)))))
    replicates = []
    for rep in range(reps):
        per_task = [written_out_u(a[ia[rep]], b[ib[rep]]) for (a, b), (ia, ib) in zip(zip(x, y), draws)]
        replicates.append(sum(per_task) / len(per_task))
    estimate = aggregate.improvement_interval(x, y, reps=reps, seed=seed)
    assert (estimate.low, estimate.high) == pytest.approx(tuple(np.percentile(replicates, [2.5, 97.5])), abs=1e-12)
    assert estimate.point == pytest.approx(np.mean([written_out_u(a, b) for a, b in zip(x, y)]))


def test_percentile_interval_and_bad_input():
    assert aggregate.percentile_interval(np.arange(101.0), 0.9) == pytest.approx((5.0, 95.0))
    with pytest.raises(ValueError):
        aggregate.percentile_interval(np.arange(3.0), 1.0)
    with pytest.raises(ValueError):
        aggregate.interval([], aggregate.aggregate_mean)
    with pytest.raises(ValueError):
        aggregate.interval([np.array([])], aggregate.aggregate_mean)
    with pytest.raises(ValueError):
        aggregate.interval([np.array([0.1, math.nan])], aggregate.aggregate_mean)
    with pytest.raises(ValueError):
        aggregate.interval(RAGGED, aggregate.aggregate_mean, reps=0)


# ------------------------------------------------------------------------------------ an experiment
def test_summarise_and_improvements_of_agents():
    scores = {"r2": {"a": [0.8, 0.9], "b": [0.6]}, "dreamer": {"a": [0.1, 0.2], "b": []}, "none": {"a": []}}
    summary = aggregate.summarise(scores, reps=300, seed=0)
    assert set(summary) == {"r2", "dreamer"}  # an agent without a scored run is left out
    assert summary["r2"]["mean"].point == pytest.approx((0.85 + 0.6) / 2)
    assert summary["dreamer"]["IQM"].point == pytest.approx(0.15)
    better = aggregate.improvements(scores, [("r2", "dreamer"), ("r2", "none")], reps=300, seed=0)
    assert list(better) == [("r2", "dreamer")]  # no shared task with "none"
    tasks, estimate = better["r2", "dreamer"]
    assert tasks == ["a"] and estimate.text() == "1.000 [1.000, 1.000]"


def test_markdown_table():
    assert aggregate.markdown_table(["a", "b"], [[1, "x|y"]]) == "| a | b |\n| --- | --- |\n| 1 | x\\|y |"


def test_atari_returns_are_human_normalised():
    """(return − random) / (human − random) with Mnih et al. (2015)'s scores: 0 at random, 1 at human."""
    from suites import atari
    assert set(atari.REFERENCE_SCORES) == set(atari.GAMES)
    assert aggregate.normalised("atari_pong", 14.6) == pytest.approx(1.0)
    assert aggregate.normalised("atari_breakout", 1.7) == pytest.approx(0.0)
    assert aggregate.normalised("atari_boxing", 6.1) == pytest.approx((6.1 - 0.1) / (12.1 - 0.1))
    assert aggregate.normalised("walker_walk", 500) == 0.5 and aggregate.normalised("mw_reach", 0.3) == 0.3
