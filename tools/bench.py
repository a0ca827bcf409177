r"""Speed benchmark: the paper's wall-clock claim (R2-Dreamer 1.59× faster than the decoder, paper §4).

Times the full update step — forward, backward, AGC, LaProp step and the latent write-back —
on fake data of the real shapes (64×64×3 images, walker's 6-d actions, B = 16, T = 64, the
default 12M model) for R2-Dreamer and for the DreamerV3 decoder baseline, in fp32 and with
bf16 autocast, each with the fast forms in place (``fast.enable()``, training's default) and in
the plain forms (the definitions; the decoder as the paper's DreamerV3 computes it, upsample
then conv5). The agents and forms alternate within each round so that machine drift hits all
alike. It also counts the FLOPs of one update (torch.utils.flop_counter), measures the
machine's matmul peak in the same run, and times environment collection (frames/s for 1 and N
processes) against the bare renderer. Results are printed and written as JSON.

    python tools/bench.py                  # everything, default sizes (minutes on a CPU)
    python tools/bench.py --size debug --reps 1 --batch-length 8 --no-env   # a quick smoke run
    python tools/bench.py --forms fast --no-env                             # fast forms only
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

import fast  # noqa: E402
import train  # noqa: E402
from agent import Agent  # noqa: E402
from infra.cli import ConfigError  # noqa: E402
from infra.memory import keep_freed_memory  # noqa: E402
from infra.run import resolve_device  # noqa: E402
from replay import Replay, replay_spec  # noqa: E402

ACTION_DIM = 6  # walker


def fake_replay(agent: Agent, cfg: train.Config, batch_length: int, device) -> Replay:
    """A replay filled with random data of the real shapes (enough steps for several slices)."""
    obs_space = {"image": ((cfg.image_size, cfg.image_size, 3), np.uint8)}
    spec = replay_spec(obs_space, ACTION_DIM, cfg.stoch, cfg.classes, cfg.deter)
    steps, envs = 4 * (batch_length + 1), 4
    replay = Replay(steps * envs, envs, spec, device=device, seed=0)
    gen = torch.Generator().manual_seed(0)
    for t in range(steps):
        replay.add({
            "image": torch.randint(0, 256, (envs, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8, generator=gen),
            "action": torch.rand(envs, ACTION_DIM, generator=gen) * 2 - 1,
            "reward": torch.rand(envs, generator=gen),
            "is_first": torch.full((envs,), t == 0), "is_last": torch.zeros(envs, dtype=torch.bool),
            "is_terminal": torch.zeros(envs, dtype=torch.bool),
            "stoch": torch.zeros(envs, cfg.stoch, cfg.classes), "deter": torch.zeros(envs, cfg.deter),
        })
    return replay


def make_agent(cfg: train.Config, rep_loss: str, amp: bool, device, compile_steps: bool = False) -> Agent:
    model = {name: getattr(cfg, name) for name in train.MODEL_FIELDS} | {"rep_loss": rep_loss}
    obs_space = {"image": ((cfg.image_size, cfg.image_size, 3), np.uint8)}
    agent = Agent(obs_space, ACTION_DIM, model=model, amp=amp).to(device)
    if compile_steps:
        from infra.compile import compile_agent  # as train.py does for --compile
        compile_agent(agent)
    return agent


def timed_update(agent: Agent, replay: Replay, batch: int, length: int) -> tuple[float, float]:
    """Wall-clock and process CPU seconds of one update with its latent write-back. (On a CPU
    shared with other jobs the CPU time drifts less than the wall clock; with one thread it is
    the update's own work.)"""
    sample = replay.sample(batch, length)
    start, start_cpu = time.perf_counter(), time.process_time()
    _, stoch, deter = agent.update(sample)
    replay.write_latents(sample, stoch, deter)
    if stoch.is_cuda:
        torch.cuda.synchronize()
    return time.perf_counter() - start, time.process_time() - start_cpu


def count_flops(agent: Agent, replay: Replay, batch: int, length: int) -> dict:
    """FLOPs of one update, total and by operator (GFLOP)."""
    counter = FlopCounterMode(display=False)
    with counter:
        agent.update(replay.sample(batch, length))
    by_op = {str(op).split(".")[-1]: flops / 1e9 for op, flops in counter.get_flop_counts()["Global"].items()}
    return {"total": counter.get_total_flops() / 1e9, "by_op": dict(sorted(by_op.items(), key=lambda kv: -kv[1]))}


def matmul_peak(dtype: torch.dtype, device, size: int = 2048, reps: int = 20) -> float:
    """GFLOP/s of a large square matmul: the machine's practical peak for this dtype."""
    a = torch.randn(size, size, device=device).to(dtype)
    b = torch.randn(size, size, device=device).to(dtype)
    for _ in range(5):
        a @ b
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        a @ b
        if a.is_cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return 2 * size ** 3 / min(times) / 1e9


def bench_updates(cfg, args, device) -> dict:
    """Update times of every agent × form, for each precision: rows ``{rep}/{precision}/{form}``."""
    results = {}
    for amp in args.precisions:
        runs = [(rep, form) for rep in args.rep_losses for form in args.forms]
        agents = {run: make_agent(cfg, run[0], amp == "bf16", device, args.compile) for run in runs}
        replays = {run: fake_replay(agents[run], cfg, args.batch_length, device) for run in runs}
        times, cpu_times = {run: [] for run in runs}, {run: [] for run in runs}
        peaks = {run: 0 for run in runs}  # CUDA: the most memory allocated during one of its updates
        for round_index in range(args.warmup + args.reps):  # alternate agents and forms every round
            for (rep, form), agent in agents.items():
                if device.type == "cuda":
                    torch.cuda.reset_peak_memory_stats(device)
                with fast.enabled(form == "fast"):
                    seconds, cpu_seconds = timed_update(agent, replays[rep, form], args.batch_size, args.batch_length)
                if device.type == "cuda":
                    peaks[rep, form] = max(peaks[rep, form], torch.cuda.max_memory_allocated(device))
                if round_index >= args.warmup:
                    times[rep, form].append(seconds)
                    cpu_times[rep, form].append(cpu_seconds)
        for (rep, form), agent in agents.items():
            with fast.enabled(form == "fast"):
                flops = count_flops(agent, replays[rep, form], args.batch_size, args.batch_length)
            median = statistics.median(times[rep, form])
            results[f"{rep}/{amp}/{form}" + ("+compile" if args.compile else "")] = {
                "median_s": median, "min_s": min(times[rep, form]), "times_s": times[rep, form],
                "cpu_median_s": statistics.median(cpu_times[rep, form]),
                "gflop": flops["total"], "gflop_by_op": flops["by_op"],
                "achieved_gflops": flops["total"] / median,
                "params": agent.parameter_counts()["total"],
            }
            if device.type == "cuda":  # all agents and fake replays of this precision are resident
                results[f"{rep}/{amp}/{form}" + ("+compile" if args.compile else "")]["peak_memory_gib"] = \
                    peaks[rep, form] / 2**30
        del agents, replays
    return results


def bench_collection(args) -> dict:
    """Steps/s of VectorEnv with random actions for each env count, against the bare renderer.

    The bare renderer is one env's ``_render`` timed alone (no physics, no wrappers), on states
    reached by stepping that env with random actions between the timed renders. The
    measurements alternate in blocks of ``--env-block`` steps (0.1 s or so each), because a
    shared machine's speed drifts by more than the overheads being measured; the medians over
    the blocks are reported. (Rounds of hundreds of steps gave walker's one env 0.82–0.89 of
    the bare renderer where 5-step blocks gave 0.93–1.00 on the same machine.)
    ``envsN_vs_bare`` is N envs' steps/s over the bare renderer's renders/s: for one env, 1.0
    means collection costs nothing beyond rendering. (With Mesa's llvmpipe one render already
    spreads over every core, so N envs on a small CPU are not N times faster.)
    """
    import envs
    out = {}
    kwargs = dict(obs="pixels", action_repeat=2, fast_render=args.fast_render)
    rng = np.random.default_rng(0)
    for task in args.env_tasks:
        single = envs.make_env(task, 0, **kwargs)
        single.reset()
        vecs = {num: envs.VectorEnv(task, 0, num, **kwargs) for num in args.env_counts}
        for vec in vecs.values():
            vec.reset()
        rates = {"bare": [], **{num: [] for num in vecs}}
        block = max(1, min(args.env_block, args.env_steps))
        for _ in range(max(1, args.env_steps // block)):
            elapsed = 0.0
            for _ in range(block):
                # Untimed step first: the render cost depends on the scene (a fallen walker
                # fills the frame differently from the start pose), so the bare renderer draws
                # the same kind of states that stepping visits.
                if single.step(rng.uniform(-1, 1, single.action_dim).astype(np.float32))["is_last"]:
                    single.reset()
                start = time.perf_counter()
                single._render()  # every env renders through _render
                elapsed += time.perf_counter() - start
            rates["bare"].append(block / elapsed)
            for num, vec in vecs.items():
                start = time.perf_counter()
                for _ in range(block):
                    vec.step(rng.uniform(-1, 1, (num, vec.action_dim)).astype(np.float32))
                rates[num].append(block * num / (time.perf_counter() - start))
        single.close()
        for vec in vecs.values():
            vec.close()
        bare = statistics.median(rates["bare"])
        out[f"{task}/bare_render_fps"] = bare
        for num in vecs:
            steps = statistics.median(rates[num])
            # One render per agent step; frames count the action repeat, as training does.
            out[f"{task}/envs{num}_steps_per_s"] = steps
            out[f"{task}/envs{num}_frames_per_s"] = kwargs["action_repeat"] * steps
            out[f"{task}/envs{num}_vs_bare"] = steps / bare
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", default="12M", choices=tuple(train.SIZES))
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--batch-length", type=int, default=64)
    parser.add_argument("--reps", type=int, default=5, help="timed updates per agent and precision")
    parser.add_argument("--warmup", type=int, default=3,
                        help="untimed updates first (the allocator settles over the first few)")
    parser.add_argument("--precisions", default="fp32,bf16", type=lambda s: s.split(","))
    parser.add_argument("--rep-losses", default="r2,dreamer", type=lambda s: s.split(","))
    parser.add_argument("--forms", default="fast,plain", type=lambda s: s.split(","),
                        help="fast: fast.enable() (training's default); plain: the definitions (--no-fast)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch intra-op threads (0: torch's default); 1 on a CPU shared with other jobs")
    parser.add_argument("--no-env", action="store_true", help="skip the collection benchmark")
    parser.add_argument("--no-updates", action="store_true", help="skip the update benchmark (collection only)")
    parser.add_argument("--env-tasks", default="walker_walk", type=lambda s: s.split(","))
    parser.add_argument("--env-counts", default="1,2", type=lambda s: [int(x) for x in s.split(",")])
    parser.add_argument("--env-steps", type=int, default=200, help="timed agent steps per env count")
    parser.add_argument("--env-block", type=int, default=5,
                        help="agent steps per alternating block of the collection timing")
    parser.add_argument("--fast-render", action="store_true")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the per-step modules (infra.compile); warm-up includes compilation")
    parser.add_argument("--no-keep-freed-memory", dest="keep_freed_memory", action="store_false",
                        help="leave glibc's default (freed buffers returned to the kernel), to see what "
                             "infra.memory.keep_freed_memory changes")
    parser.add_argument("--json", default="bench.json", help="where to write the results")
    args = parser.parse_args(argv)
    if set(args.forms) - {"fast", "plain"}:
        parser.error(f"--forms takes fast and/or plain, got {','.join(args.forms)}")
    if args.threads < 0:
        parser.error(f"--threads must be 0 (torch's default) or more, got {args.threads}")
    if not args.no_env:  # a typo in a task name should fail now, not after minutes of updates
        import envs
        for task in args.env_tasks:
            try:
                envs.check_task(task)
            except ValueError as exc:
                parser.error(str(exc))
    try:
        device = resolve_device(args.device)
    except ConfigError as exc:
        parser.error(str(exc))
    kept = device.type == "cpu" and args.keep_freed_memory and keep_freed_memory()  # as train.py does
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = train.Config(**train.SIZES[args.size])
    info = {"machine": platform.processor() or platform.machine(), "cpus": torch.get_num_threads(),
            "torch": torch.__version__, "device": str(device), "size": args.size,
            "batch": [args.batch_size, args.batch_length], "allocator": "glibc, freed memory kept" if kept else "default"}
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    # The peak is measured before and after the updates and the higher figure kept: on a shared
    # machine one measurement can land in a slow spell and flatter the update's fraction of it.
    peaks = {"fp32": matmul_peak(torch.float32, device), "bf16": matmul_peak(torch.bfloat16, device)}
    updates = {} if args.no_updates else bench_updates(cfg, args, device)
    peaks_after = {"fp32": matmul_peak(torch.float32, device), "bf16": matmul_peak(torch.bfloat16, device)}
    info["matmul_peak_before_after"] = {name: [peaks[name], peaks_after[name]] for name in peaks}
    peaks = {name: max(peaks[name], peaks_after[name]) for name in peaks}
    result = {"info": info, "matmul_peak_gflops": peaks, "updates": updates}
    if not args.no_env:
        result["collection"] = bench_collection(args)
    print(f"machine: {info}")
    print(f"matmul peak: fp32 {peaks['fp32']:.0f} GFLOP/s, bf16 {peaks['bf16']:.0f} GFLOP/s")
    for name, row in updates.items():
        peak = peaks[name.split("/")[1]]
        print(f"update {name:>20}: median {row['median_s']:.3f} s, min {row['min_s']:.3f} s, "
              f"CPU {row['cpu_median_s']:.3f} s, {row['gflop']:.0f} GFLOP, {row['achieved_gflops']:.0f} GFLOP/s "
              f"({100 * row['achieved_gflops'] / peak:.0f}% of peak)")
    suffix = "+compile" if args.compile else ""
    for amp in args.precisions:
        for form in args.forms:
            r2, dreamer = updates.get(f"r2/{amp}/{form}{suffix}"), updates.get(f"dreamer/{amp}/{form}{suffix}")
            if r2 and dreamer:
                ratio = dreamer["median_s"] / r2["median_s"]
                result[f"speedup_r2_over_dreamer/{amp}/{form}{suffix}"] = ratio
                print(f"R2-Dreamer is {ratio:.2f}x faster than the decoder baseline ({amp}, {form}{suffix})")
        for rep in args.rep_losses:
            rows = updates.get(f"{rep}/{amp}/fast{suffix}"), updates.get(f"{rep}/{amp}/plain{suffix}")
            if all(rows):
                ratio = rows[1]["median_s"] / rows[0]["median_s"]
                result[f"speedup_fast_over_plain/{rep}/{amp}{suffix}"] = ratio
                print(f"the fast forms make the {rep} update {ratio:.2f}x faster ({amp}{suffix})")
    for name, value in result.get("collection", {}).items():
        print(f"collection {name}: {value:.2f}" if name.endswith("_vs_bare") else f"collection {name}: {value:.1f}")
    with open(args.json, "w") as handle:
        json.dump(result, handle, indent=2)
    print(f"wrote {args.json}")
    return result


if __name__ == "__main__":
    main()
