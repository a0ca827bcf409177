"""tools/bench.py: a smoke test at the debug size (a benchmark is not a timed test), and its
bad-input errors."""

import json

import pytest
import torch

from suites.vector_env import VectorEnv
from test_fast_scope import changed, class_attributes
from tools import bench


@pytest.mark.slow  # eight timed updates incl. bf16 (slow on CPUs without bf16 units) and the matmul peak
def test_bench_smoke_prints_and_writes_every_field(tmp_path, capsys):
    out = tmp_path / "bench.json"
    threads, classes = torch.get_num_threads(), class_attributes()
    result = bench.main(["--size", "debug", "--reps", "1", "--warmup", "1", "--batch-size", "4",
                         "--batch-length", "8", "--env-tasks", "synthetic_dot", "--env-counts", "1",
                         "--env-steps", "20", "--threads", "1", "--json", str(out)])
    assert torch.get_num_threads() == 1 == result["info"]["cpus"]
    torch.set_num_threads(threads)
    printed = capsys.readouterr().out
    names = [f"{rep}/{amp}/{form}" for rep in ("r2", "dreamer") for amp in ("fp32", "bf16") for form in ("fast", "plain")]
    assert sorted(result["updates"]) == sorted(names)
    for name in names:
        row = result["updates"][name]
        assert row["median_s"] > 0 and row["min_s"] <= row["median_s"] and row["cpu_median_s"] > 0
        assert row["gflop"] > 0 and row["achieved_gflops"] > 0
        assert name in printed
    updates = result["updates"]
    # The decoder baseline does more work than R2 at the same size, and its plain form (upsample
    # then conv5) more than its sub-pixel form; R2's forms do the same multiply-adds.
    assert updates["dreamer/fp32/fast"]["gflop"] > updates["r2/fp32/fast"]["gflop"]
    assert updates["dreamer/fp32/plain"]["gflop"] > updates["dreamer/fp32/fast"]["gflop"]
    assert abs(updates["r2/fp32/plain"]["gflop"] - updates["r2/fp32/fast"]["gflop"]) < 1e-6 * updates["r2/fp32/fast"]["gflop"]
    for key in ("fp32, fast", "fp32, plain", "bf16, fast", "bf16, plain"):
        assert f"faster than the decoder baseline ({key})" in printed
    assert "speedup_fast_over_plain/dreamer/fp32" in result
    assert changed(classes, class_attributes()) == []  # the fast forms were the bench's agents' alone
    assert result["matmul_peak_gflops"]["fp32"] > 0
    assert result["collection"]["synthetic_dot/envs1_frames_per_s"] > 0
    assert result["collection"]["synthetic_dot/envs1_vs_bare"] > 0
    assert set(result["info"]["matmul_peak_before_after"]) == {"fp32", "bf16"}
    assert json.loads(out.read_text())["updates"].keys() == result["updates"].keys()


@pytest.mark.parametrize("argv, message", [
    (["--env-tasks", "walker_wlak"], "walker_wlak"),
    (["--device", "cuda"], "no GPU is visible"),
    (["--forms", "fast,quick"], "--forms"),
    (["--threads", "-1"], "--threads"),
    (["--thread-counts", "1,0"], "--thread-counts"),
    (["--fast-skip", "RSSM.cor"], "--fast-skip"),
    (["--shift-pad", "-1"], "--shift-pad"),
])
def test_bench_bad_input_is_one_error_line_before_any_work(argv, message, capsys, monkeypatch):
    if "cuda" in argv and torch.cuda.is_available():
        pytest.skip("the premise is a machine without a GPU")
    monkeypatch.setattr(bench, "matmul_peak", lambda *a, **k: pytest.fail("started measuring"))
    with pytest.raises(SystemExit) as exit_info:
        bench.main(["--size", "debug", *argv])
    assert exit_info.value.code == 2
    error_lines = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
    assert len(error_lines) == 1 and message in error_lines[0]


def test_bench_thread_counts_profile_and_fast_skip_name_the_rows_and_table_the_ops(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(bench, "matmul_peak", lambda *args, **kwargs: 1.0)  # the smoke test above measures it
    threads, classes = torch.get_num_threads(), class_attributes()
    result = bench.main(["--size", "debug", "--reps", "1", "--warmup", "0", "--batch-size", "4", "--batch-length", "8",
                         "--precisions", "fp32", "--rep-losses", "r2", "--forms", "fast", "--thread-counts", "1",
                         "--profile", "4", "--fast-skip", "RSSM.core,Linear.forward", "--no-env",
                         "--json", str(tmp_path / "bench.json")])
    torch.set_num_threads(threads)
    assert list(result["updates"]) == ["r2/fp32/fast@1t", "r2/fp32/partial@1t"]
    assert result["speedup_fast_over_partial/r2/fp32@1t/cpu_median_s"] > 0
    assert changed(classes, class_attributes()) == []  # the process's classes as before
    profile = result["updates"]["r2/fp32/fast@1t"]["profile"]
    assert len(profile["by_op"]) == 4 and len(profile["by_op_shape"]) == 4
    seconds = [row[2] for row in profile["by_op"]]
    assert seconds == sorted(seconds, reverse=True) and 0 < sum(seconds) <= profile["total_s"]
    assert profile["calls"] > 1000 and 0 <= profile["clock_cost_s"] < 1e-3
    ops = {row[0] for row in profile["by_op"]}
    assert ops & {"aten.convolution", "aten.convolution_backward", "aten.addmm", "aten.mul"}
    assert "aten ops of one r2/fp32/fast@1t update" in capsys.readouterr().out


def test_bench_collection_times_acting_for_each_env_count(tmp_path, monkeypatch):
    monkeypatch.setattr(bench, "matmul_peak", lambda *args, **kwargs: 1.0)
    result = bench.main(["--size", "debug", "--no-updates", "--env-tasks", "synthetic_dot,synthetic_dot_discrete",
                         "--env-counts", "1,2",
                         "--env-steps", "4", "--env-block", "2", "--json", str(tmp_path / "bench.json")])
    collection = result["collection"]
    assert collection["act/envs1_ms"] > 0 and collection["act/envs2_ms"] > 0
    assert collection["synthetic_dot/envs2_frames_per_s"] > 0
    assert collection["synthetic_dot_discrete/envs2_frames_per_s"] > 0  # one-hot random actions


def test_bench_run_splits_a_whole_run(tmp_path, capsys):
    threads, classes = torch.get_num_threads(), class_attributes()
    logdir = tmp_path / "run"
    result = bench.main(["--run", f"--recipe smoke --task synthetic_dot --steps 100 --eval-every 100 --threads 1 "
                                  f"--logdir {logdir}", "--json", str(tmp_path / "bench.json")])
    assert torch.get_num_threads() == threads and changed(classes, class_attributes()) == []  # the process as it was
    run = result["run"]
    assert run["frames"] == 100 and run["threads"] == 1 and (logdir / "config.json").exists() and run["error"] is None
    assert run["update"]["calls"] > 0 and run["act"]["calls"] > 0 and run["env_step"]["calls"] > 0
    assert run["evaluate"]["calls"] == 2 and run["eval_act"]["calls"] > 0  # at frames 0 and 100
    parts = sum(run[name]["s"] for name in ("update", "act", "env_step", "evaluate", "other"))
    assert parts == pytest.approx(run["total_s"], rel=1e-6)
    assert run["eval_act"]["s"] + run["eval_env_step"]["s"] <= run["evaluate"]["s"]
    assert "s per 1,000 frames" in capsys.readouterr().out
    assert bench.Agent.update.__name__ == "update"  # the timers are gone after the run


def test_bench_overlap_times_the_envs_stepping_beside_the_updates_against_after_them(tmp_path, monkeypatch):
    events = []
    for name in ("step", "step_async", "step_wait"):
        method = getattr(VectorEnv, name)
        monkeypatch.setattr(VectorEnv, name,
                            lambda self, *a, _m=method, _n=name: events.append(_n) or _m(self, *a))
    update = bench.timed_update
    monkeypatch.setattr(bench, "timed_update", lambda *a: events.append("update") or update(*a))
    result = bench.main(["--size", "debug", "--batch-size", "4", "--batch-length", "8", "--env-tasks", "synthetic_dot",
                         "--env-counts", "2", "--overlap", "2", "--env-block", "2", "--json", str(tmp_path / "b.json")])
    row = result["overlap"]
    assert row["steps_per_update"] == 4  # the cpu recipe's 16 frames an update over 2 envs × 2 frames a step
    assert row["after_s_per_update"] > 0 and row["beside_s_per_update"] > 0
    assert events.count("update") == 1 + 2 * 2 * 2  # warm-up, then 2 rounds × 2 forms × 2 updates
    beside = [e for e in events if e != "step"]  # step_async ... update ... step_wait; step() itself waits
    assert "step_async,update,step_wait" in ",".join(beside)
    assert events.count("step_async") - events.count("step") == 2 * 8  # 8 steps a round beside the updates


@pytest.mark.parametrize("pad", [0, 3])
def test_bench_shift_pad_reaches_dreamerpro(pad):
    """--shift-pad sets DreamerPro's largest view shift (0: DreamerPro without augmentation)."""
    import train
    cfg = train.Config(**train.SIZES["debug"], shift_pad=pad)
    agent = bench.make_agent(cfg, "dreamerpro", False, torch.device("cpu"))
    assert agent.world_model.dreamerpro.shift == pad


def test_bench_agents_carry_their_own_forms():
    """Each row's agent has its form: fast, plain, or partial (fast but the --fast-skip names)."""
    import fast
    import train
    cfg = train.Config(**train.SIZES["debug"])
    forms = {name: fast.applied(bench.make_agent(cfg, "r2", False, torch.device("cpu"), **kwargs))
             for name, kwargs in {"fast": {}, "plain": {"fast_forms": False},
                                  "partial": {"skip": ("RSSM.core", "Linear.forward")}}.items()}
    assert forms["plain"] == [] and "RSSM.core" in forms["fast"] and "Linear.forward" in forms["fast"]
    assert forms["partial"] == [name for name in forms["fast"] if name not in ("RSSM.core", "Linear.forward")]
