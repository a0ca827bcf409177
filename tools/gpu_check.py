r"""Everything a GPU run must show, in one go: ``tools/gpu_check.sh`` (or ``python tools/gpu_check.py``).

1. the device: name, driver, memory; the replay on the GPU gives the batches the replay in host
   memory gives (tests/test_replay.py, its CUDA case);
2. ``tools/bench.py`` at 12M: R2-Dreamer and the decoder baseline, fp32 and bf16, eager and
   compiled, with the compile time reported separately and the peak GPU memory;
3. a short ``train.py --task walker_walk`` run with the defaults (compile, bf16, replay on the
   GPU) a few thousand frames past the first updates: collection, updates, evaluation,
   checkpoint, and a resume of the same folder;
4. the projection of a paper run's wall-clock (1.01M frames) from the measured rates.

Beside step 2 (``update_without_host``): the host synchronisations of an unlogged update on
CUDA (``torch.cuda.set_sync_debug_mode``), and the update captured whole as a CUDA graph timed
beside the eager and compiled ones (skipped on a CPU).

It writes ``report.json`` and ``summary.txt`` into ``--out`` (default ``gpu_check/``). ``--quick``
runs the same steps at the debug size on the CPU in a few minutes (tests/test_gpu_check.py).
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

PAPER_FRAMES = 1_010_000


def device_info(device: str) -> dict:
    """The accelerator (or the CPU in quick mode): name, driver, memory."""
    import torch
    info = {"python": platform.python_version(), "torch": torch.__version__, "cpus": torch.get_num_threads(),
            "machine": platform.processor() or platform.machine(), "device": device}
    if device.startswith("cuda"):
        props = torch.cuda.get_device_properties(0)
        info.update(gpu=props.name, gpu_memory_gib=round(props.total_memory / 2**30, 1), cuda=torch.version.cuda)
        if shutil.which("nvidia-smi"):
            query = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                                   capture_output=True, text=True)
            info["driver"] = query.stdout.strip()
    return info


def run(command: list[str], log: Path, timeout: float) -> tuple[int, float]:
    """Run ``command`` from the repository root, output to ``log``; returns (exit code, seconds)."""
    start = time.perf_counter()
    with open(log, "w") as handle:
        try:
            code = subprocess.run(command, cwd=ROOT, stdout=handle, stderr=subprocess.STDOUT, timeout=timeout).returncode
        except subprocess.TimeoutExpired:
            code = 124
    return code, time.perf_counter() - start


def compile_time(size: str, device: str, batch: tuple[int, int]) -> dict:
    """Seconds of the first compiled update (compilation included) and of the next one."""
    import numpy as np
    import torch

    import train
    from infra.compile import compile_agent
    from replay import Replay, replay_spec
    cfg = train.Config(**train.SIZES[size], size=size, amp=device.startswith("cuda"), compile=False)
    obs_space = {"image": ((64, 64, 3), np.uint8)}
    agent = train.build_agent(cfg, obs_space, 6, torch.device(device))  # the fast forms of cfg.fast, in place
    compile_agent(agent)
    spec = replay_spec(obs_space, 6, cfg.stoch, cfg.classes, cfg.deter)
    replay = Replay(4 * (batch[1] + 1), 1, spec, device=device)
    for _ in range(4 * (batch[1] + 1)):
        replay.add({name: torch.zeros((1, *shape), dtype=dtype) for name, (shape, dtype) in spec.items()}
                   | {"image": torch.randint(0, 255, (1, 64, 64, 3), dtype=torch.uint8)})
    times = []
    for _ in range(2):
        start = time.perf_counter()
        agent.update(replay.sample(*batch))
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return {"first_update_s": times[0], "second_update_s": times[1], "compile_s": times[0] - times[1]}


def update_without_host(size: str, device: str, batch: tuple[int, int], updates: int = 5) -> dict:
    """The update's host synchronisations and what capturing it as one CUDA graph gives.

    ``host_syncs``: the synchronisations ``torch.cuda.set_sync_debug_mode("warn")`` reports over
    ``updates`` unlogged updates and their latent write-backs (the loop's update lines; 0 is the
    aim), with where they happen. Then seconds per update, ``updates`` back to back and one
    synchronisation at the end (as the loop queues them): eager, compiled
    (``infra.compile.compile_agent``), and the eager update captured whole as a
    ``torch.cuda.CUDAGraph`` on static input buffers and replayed (its error, if the capture
    fails). On a CPU: skipped.
    """
    import warnings

    import numpy as np
    import torch

    import train
    from infra.compile import compile_agent
    from replay import Replay, replay_spec
    if not device.startswith("cuda"):
        return {"skipped": "no CUDA: host synchronisations and the CUDA-graph capture need a GPU"}
    cfg = train.Config(**train.SIZES[size], size=size, amp=True, compile=False)
    obs_space = {"image": ((64, 64, 3), np.uint8)}
    spec = replay_spec(obs_space, 6, cfg.stoch, cfg.classes, cfg.deter)
    replay = Replay(4 * (batch[1] + 1), 1, spec, device=device)
    for _ in range(4 * (batch[1] + 1)):
        replay.add({name: torch.zeros((1, *shape), dtype=dtype) for name, (shape, dtype) in spec.items()}
                   | {"image": torch.randint(0, 255, (1, 64, 64, 3), dtype=torch.uint8)})

    def loop_step(agent, sample):
        result = agent.update(sample)
        replay.write_latents(sample, result.stoch, result.deter)
        return result

    def per_update(step) -> float:
        torch.cuda.synchronize()
        start = time.perf_counter()
        for _ in range(updates):
            step()
        torch.cuda.synchronize()
        return (time.perf_counter() - start) / updates

    out = {}
    agent = train.build_agent(cfg, obs_space, 6, torch.device(device))
    for _ in range(3):
        loop_step(agent, replay.sample(*batch))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            for _ in range(updates):
                loop_step(agent, replay.sample(*batch))
        finally:
            torch.cuda.set_sync_debug_mode(0)
    syncs = [w for w in caught if "synchroniz" in str(w.message).lower()]
    out["host_syncs"] = {"updates": updates, "count": len(syncs),
                         "where": sorted({f"{Path(w.filename).name}:{w.lineno}" for w in syncs})[:10]}
    out["eager_s"] = per_update(lambda: loop_step(agent, replay.sample(*batch)))
    static = replay.sample(*batch)  # the graph's input buffers; each replay copies a new sample in
    try:
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(3):
                agent.update(static)
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            captured = agent.update(static)

        def graph_step():
            for name, value in replay.sample(*batch).items():
                static[name].copy_(value)
            graph.replay()
            replay.write_latents(static, captured.stoch, captured.deter)
        out["graph_s"] = per_update(graph_step)
        out["graph_finite"] = bool(captured.finite)
    except Exception as exc:  # the capture is an experiment: report why it failed
        out["graph_error"] = f"{type(exc).__name__}: {(str(exc).strip().splitlines() or [''])[0][:300]}"
    compiled = train.build_agent(cfg, obs_space, 6, torch.device(device))
    compile_agent(compiled)
    for _ in range(3):  # compiles
        loop_step(compiled, replay.sample(*batch))
    out["compiled_s"] = per_update(lambda: loop_step(compiled, replay.sample(*batch)))
    if "graph_s" in out:
        out["graph_speedup_over_eager"] = out["eager_s"] / out["graph_s"]
    return out


def projection(update_s: float, agent_steps_per_s: float, frames: int = PAPER_FRAMES, train_ratio: int = 512,
               batch: tuple[int, int] = (16, 64), repeat: int = 2, eval_every: int = 10_000,
               eval_episodes: int = 10, episode_steps: int = 500, eval_rate: float | None = None) -> dict:
    r"""Wall-clock of a run from measured rates (hours).

        updates = frames / (B·T·repeat / ratio);  collection = frames / repeat / (agent steps/s)
        evaluation = (frames / eval_every + 1) · episodes · episode steps / (eval agent steps/s)
    """
    updates = frames / (batch[0] * batch[1] * repeat / train_ratio)
    collect = frames / repeat / agent_steps_per_s
    evaluation = (frames // eval_every + 1) * eval_episodes * episode_steps / (eval_rate or agent_steps_per_s)
    hours = {"updates_h": updates * update_s / 3600, "collection_h": collect / 3600, "evaluation_h": evaluation / 3600}
    return {"updates": int(updates), **hours, "total_h": sum(hours.values())}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Measure a GPU machine: bench, a short run with resume, "
                                                 "and the projected wall-clock of a paper run.")
    parser.add_argument("--quick", action="store_true", help="the same steps at the debug size on the CPU")
    parser.add_argument("--out", default="gpu_check", help="folder for report.json, summary.txt and the logs")
    args = parser.parse_args(argv)
    import torch
    device = "cpu" if args.quick else "cuda"
    if not args.quick and not torch.cuda.is_available():
        print("error: no GPU is visible: run on a GPU machine, or use --quick for the CPU check", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    size, batch = ("debug", (4, 16)) if args.quick else ("12M", (16, 64))
    report = {"device": device_info(device), "quick": args.quick, "steps": {}}
    python = sys.executable

    # 1b. Replay on the device gives the batches of the replay in host memory (the CUDA case needs the GPU).
    code, seconds = run([python, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", "tests/test_replay.py",
                         "-k", "host_memory"], out / "replay_parity.log", 600)
    report["steps"]["replay_parity"] = {"exit_code": code, "seconds": seconds}

    # 2. The update benchmark: eager and compiled, fp32 and bf16, R2 and the decoder.
    bench = [python, "tools/bench.py", "--size", size, "--device", device, "--batch-size", str(batch[0]),
             "--batch-length", str(batch[1]), "--reps", "2" if args.quick else "5", "--warmup", "1" if args.quick else "3",
             "--precisions", "fp32" if args.quick else "fp32,bf16", "--rep-losses", "r2,dreamer", "--forms", "fast"]
    for name, extra in (("bench_eager", ["--env-tasks", "walker_walk", "--env-counts", "2" if args.quick else "16",
                                          "--env-steps", "20" if args.quick else "200"]),
                        ("bench_compiled", ["--no-env", "--compile"])):
        code, seconds = run([*bench, *extra, "--json", str(out / f"{name}.json")], out / f"{name}.log", 3000)
        report["steps"][name] = {"exit_code": code, "seconds": seconds}
        if code == 0:
            report[name] = json.loads((out / f"{name}.json").read_text())
    report["compile"] = compile_time(size, device, batch)
    # 2b. The update's host synchronisations, and the whole update captured as one CUDA graph.
    try:
        report["update_sync"] = update_without_host(size, device, batch)
    except Exception as exc:  # a measurement, not a gate: the report says what failed
        report["update_sync"] = {"error": f"{type(exc).__name__}: {exc}"[:300]}

    # 3. A short run with the defaults, then a resume of the same folder.
    run_dir = out / "walker_walk"
    shutil.rmtree(run_dir, ignore_errors=True)
    envs_, steps = (2, 400) if args.quick else (16, 6000)
    common = [python, "train.py", "--task", "walker_walk", "--size", size, "--envs", str(envs_), "--logdir", str(run_dir),
              "--eval-episodes", str(envs_ if args.quick else 10), "--video-every", "1",
              "--log-every", str(steps // 4)]  # training records (the update count) within the short run
    if args.quick:
        common += ["--batch-size", str(batch[0]), "--batch-length", str(batch[1]), "--train-ratio", "32",
                   "--device", "cpu", "--replay-capacity", "4000"]
    for name, frames in (("train", steps), ("resume", steps + steps // 4)):
        code, seconds = run([*common, "--steps", str(frames), "--eval-every", str(steps // 2)], out / f"{name}.log", 3000)
        text = (out / f"{name}.log").read_text(errors="replace")
        report["steps"][name] = {"exit_code": code, "seconds": seconds, "resumed": "resuming at frame" in text}
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()] \
        if (run_dir / "metrics.jsonl").exists() else []
    evals = [r for r in records if "eval/return" in r]
    report["train"] = {"evaluations": [(r["step"], r["eval/return"]) for r in evals],
                       "updates": max((r.get("opt/updates", 0) for r in records), default=0),
                       "checkpoint": (run_dir / "checkpoint.pt").exists(),
                       "videos": sorted(p.name for p in (run_dir / "videos").glob("*")) if (run_dir / "videos").exists() else []}

    # 4. The projection of a paper run, from the compiled bf16 (GPU) or eager fp32 (quick) update.
    precision, suffix = ("fp32", "") if args.quick else ("bf16", "+compile")
    source = report.get("bench_compiled" if suffix else "bench_eager", {})
    update = source.get("updates", {}).get(f"r2/{precision}/fast{suffix}")
    collection = report.get("bench_eager", {}).get("collection", {})
    rate = next((value for name, value in collection.items() if name.endswith("_steps_per_s")), None)
    if update and rate:
        report["projection"] = projection(update["median_s"], rate)
    ok = all(step["exit_code"] == 0 for step in report["steps"].values()) and report["steps"]["resume"]["resumed"]
    report["ok"] = ok
    (out / "report.json").write_text(json.dumps(report, indent=2, default=str))
    (out / "summary.txt").write_text(summary(report))
    print(summary(report))
    return 0 if ok else 1


def summary(report: dict) -> str:
    """A short text summary of ``report``."""
    info = report["device"]
    lines = [f"device: {info.get('gpu', info['machine'])} ({info['device']}), driver {info.get('driver', '-')}, "
             f"memory {info.get('gpu_memory_gib', '-')} GiB, torch {info['torch']}"]
    for name in ("bench_eager", "bench_compiled"):
        for row, values in report.get(name, {}).get("updates", {}).items():
            peak = values.get("peak_memory_gib")
            lines.append(f"update {row}: median {values['median_s']:.3f} s" + (f", peak {peak:.1f} GiB" if peak else ""))
        for key, value in report.get(name, {}).items():
            if key.startswith("speedup_r2_over_dreamer"):
                lines.append(f"R2-Dreamer vs decoder ({key.split('/', 1)[1]}): {value:.2f}x")
    compiled = report.get("compile", {})
    if compiled:
        lines.append(f"compilation: {compiled['compile_s']:.1f} s (first compiled update {compiled['first_update_s']:.1f} s)")
    sync = report.get("update_sync", {})
    if "host_syncs" in sync:
        lines.append(f"update host syncs: {sync['host_syncs']['count']} over {sync['host_syncs']['updates']} unlogged "
                     f"updates {sync['host_syncs']['where'] or ''}")
        graph = (f"CUDA graph {sync['graph_s']:.3f} s ({sync['graph_speedup_over_eager']:.2f}x eager)"
                 if "graph_s" in sync else f"CUDA graph failed: {sync.get('graph_error')}")
        lines.append(f"update back to back: eager {sync['eager_s']:.3f} s, compiled {sync['compiled_s']:.3f} s, {graph}")
    elif sync:
        lines.append(f"update host syncs and CUDA graph: {sync.get('skipped') or sync.get('error')}")
    for name, step in report["steps"].items():
        lines.append(f"{name}: exit {step['exit_code']} in {step['seconds']:.0f} s"
                     + (f", resumed {step['resumed']}" if "resumed" in step else ""))
    train = report.get("train", {})
    if train:
        lines.append(f"short run: evaluations {train['evaluations']}, {train['updates']} updates, "
                     f"checkpoint {train['checkpoint']}, videos {len(train['videos'])}")
    if "projection" in report:
        p = report["projection"]
        lines.append(f"a 1.01M-frame run: {p['total_h']:.1f} h ({p['updates']:,} updates {p['updates_h']:.1f} h, "
                     f"collection {p['collection_h']:.1f} h, evaluation {p['evaluation_h']:.1f} h)")
    lines.append("OK" if report.get("ok") else "FAILED: see the logs beside report.json")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
