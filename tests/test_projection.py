"""infra/projection.py: a CPU run of the paper's recipe says once, from its first updates, how long
its updates will take and names --recipe cpu; other runs say nothing."""

import io

import torch

import train
from infra import projection
from infra.projection import UpdateClock, duration, wants_projection


def test_only_the_papers_recipe_at_a_paper_size_on_a_cpu_projects():
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert wants_projection(train.parse_args([]), cpu)  # python train.py --task walker_walk
    assert not wants_projection(train.parse_args([]), cuda)
    assert not wants_projection(train.parse_args(["--recipe", "cpu"]), cpu)
    assert not wants_projection(train.parse_args(["--recipe", "smoke"]), cpu)
    assert not wants_projection(train.parse_args(["--size", "debug"]), cpu)
    assert wants_projection(train.parse_args(["--size", "25M"]), cpu)


def test_the_note_comes_once_from_the_timed_updates(monkeypatch):
    clock_times = iter([100.0, 112.0])  # started after update 2, read after update 5: 3 updates in 12 s
    monkeypatch.setattr(projection.time, "perf_counter", lambda: next(clock_times))
    out = io.StringIO()
    clock = UpdateClock(252_500, "12M", file=out)
    for _ in range(20):
        clock.tick()
    lines = out.getvalue().strip().splitlines()
    assert lines == ["note: on this CPU an update of the 12M model takes 4.0 s, so this run's 252,500 updates need "
                     "about 12 days (the updates alone); the paper's recipe is a GPU's work, and --recipe cpu is "
                     "the small model that learns on a CPU (docs/results.md)"]
    assert 252_500 * 4.0 / 86400 == 11.689814814814815  # "about 12 days"


def test_durations_read_in_a_sensible_unit():
    assert [duration(s) for s in (600, 5399, 5400, 36_000, 172_799, 172_800, 1_296_000)] == \
        ["10 minutes", "90 minutes", "1.5 hours", "10.0 hours", "48.0 hours", "2 days", "15 days"]
