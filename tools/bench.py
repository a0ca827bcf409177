r"""Speed benchmark: the paper's wall-clock claim (R2-Dreamer 1.59× faster than the decoder, paper §4).

Times the full update step — forward, backward, AGC, LaProp step and the latent write-back —
on fake data of the real shapes (64×64×3 images, walker's 6-d actions, B = 16, T = 64, the
default 12M model) for R2-Dreamer and for the DreamerV3 decoder baseline, in fp32 and with
bf16 autocast, each with the fast forms in place (``fast.apply(agent)``, training's default) and in
the plain forms (the definitions; the decoder as the paper's DreamerV3 computes it, upsample
then conv5). The agents and forms alternate within each round so that machine drift hits all
alike. It also counts the FLOPs of one update (torch.utils.flop_counter), measures the
machine's matmul peak in the same run, and times environment collection (frames/s for 1 and N
processes) against the bare renderer. Results are printed and written as JSON.

    python tools/bench.py                  # everything, default sizes (minutes on a CPU)
    python tools/bench.py --size debug --reps 1 --batch-length 8 --no-env   # a quick smoke run
    python tools/bench.py --forms fast --no-env                             # fast forms only
    python tools/bench.py --size small --batch-length 32 --precisions fp32 --rep-losses r2 \
        --threads 1 --no-env --profile 25          # the CPU recipe's update, its 25 costliest aten ops
    python tools/bench.py --size small --batch-length 32 --precisions fp32 --rep-losses r2 \
        --forms fast --no-env --thread-counts 1,2  # 1 and 2 threads, alternating
    python tools/bench.py --run "--recipe cpu --task walker_stand --steps 3000"   # a whole run's time split
    python tools/bench.py --size small --batch-length 32 --threads 1 --env-tasks walker_stand \
        --env-counts 4 --overlap 6 --env-block 4   # envs stepping after the updates or beside them

Collection also times ``Agent.act`` of the ``--size`` agent for each env count.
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
from torch.utils._python_dispatch import TorchDispatchMode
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


def make_agent(cfg: train.Config, rep_loss: str, amp: bool, device, compile_steps: bool = False,
               fast_forms: bool = True, skip=()) -> Agent:
    """The ``--size`` agent of ``rep_loss`` with the fast forms (but ``skip``), or plain."""
    import baselines
    model = {name: getattr(cfg, name) for name in train.MODEL_FIELDS}
    model["representation"] = baselines.representation_term({"rep_loss": rep_loss, "shift_pad": cfg.shift_pad})
    obs_space = {"image": ((cfg.image_size, cfg.image_size, 3), np.uint8)}
    agent = fast.apply(Agent(obs_space, ACTION_DIM, model=model, amp=amp).to(device), fast_forms, skip)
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
    result = agent.update(sample)
    replay.write_latents(sample, result.stoch, result.deter)
    if result.stoch.is_cuda:
        torch.cuda.synchronize()
    return time.perf_counter() - start, time.process_time() - start_cpu


def count_flops(agent: Agent, replay: Replay, batch: int, length: int) -> dict:
    """FLOPs of one update, total and by operator (GFLOP)."""
    counter = FlopCounterMode(display=False)
    with counter:
        agent.update(replay.sample(batch, length))
    by_op = {str(op).split(".")[-1]: flops / 1e9 for op, flops in counter.get_flop_counts()["Global"].items()}
    return {"total": counter.get_total_flops() / 1e9, "by_op": dict(sorted(by_op.items(), key=lambda kv: -kv[1]))}


def matmul_peak(dtype: torch.dtype, device, size: int = 2048, reps: int = 20, budget_s: float = 5.0) -> float:
    """GFLOP/s of a large square matmul: the machine's practical peak for this dtype. At most
    ``reps`` timed products, and none started after ``budget_s`` seconds (at least two): on a
    CPU without bf16 units one bf16 product of this size takes about a minute."""
    a = torch.randn(size, size, device=device).to(dtype)
    b = torch.randn(size, size, device=device).to(dtype)
    for _ in range(2):
        a @ b
    times, start_all = [], time.perf_counter()
    while len(times) < reps and (len(times) < 2 or time.perf_counter() - start_all < budget_s):
        start = time.perf_counter()
        a @ b
        if a.is_cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return 2 * size ** 3 / min(times) / 1e9


class OpTimer(TorchDispatchMode):
    r"""CPU seconds of every aten call, summed by operator and by (operator, input shapes).

    The clock is the calling thread's CPU time, so time the thread spends descheduled (other
    jobs on a shared machine) is not counted. The median cost of two back-to-back readings of
    the clock (about 1 µs here) is measured first and taken off every call; what remains of the
    mode's own overhead (Python wrapping each result, ~10–20 µs a call) still inflates the many
    tiny calls (views), so read the table for its large entries. ``torch.profiler`` is not used: on the VM of docs/speed.md its bookkeeping
    moves the heap about, and the update's large buffers page-fault and look several times
    slower than they are.
    """

    def __init__(self):
        super().__init__()
        self.calls: dict = {}
        readings = []
        for _ in range(200):
            start = time.thread_time()
            readings.append(time.thread_time() - start)
        self.clock_cost = statistics.median(readings)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        start = time.thread_time()
        out = func(*args, **(kwargs or {}))
        seconds = max(0.0, time.thread_time() - start - self.clock_cost)
        key = (str(func.overloadpacket), tuple(tuple(a.shape) for a in args if isinstance(a, torch.Tensor)))
        count, total = self.calls.get(key, (0, 0.0))
        self.calls[key] = (count + 1, total + seconds)
        return out

    def table(self, top: int) -> dict:
        """The ``top`` operators and (operator, shapes) by CPU seconds, and the totals."""
        by_op: dict = {}
        for (op, _), (count, seconds) in self.calls.items():
            calls, total = by_op.get(op, (0, 0.0))
            by_op[op] = (calls + count, total + seconds)
        rank = lambda items: sorted(items, key=lambda kv: -kv[1][1])[:top]  # noqa: E731
        return {"total_s": sum(s for _, s in self.calls.values()), "calls": sum(c for c, _ in self.calls.values()),
                "clock_cost_s": self.clock_cost,
                "by_op": [[op, calls, seconds] for op, (calls, seconds) in rank(by_op.items())],
                "by_op_shape": [[op, str(list(shapes)), calls, seconds]
                                for (op, shapes), (calls, seconds) in rank(self.calls.items())]}


def profile_update(agent: Agent, replay: Replay, batch: int, length: int, top: int) -> dict:
    """One update under ``OpTimer``: its aten calls' CPU time by operator (``--profile``)."""
    timer = OpTimer()
    with timer:
        timed_update(agent, replay, batch, length)
    return timer.table(top)


def bench_updates(cfg, args, device) -> dict:
    """Update times of every agent × form (× thread count, with ``--thread-counts``), for each
    precision: rows ``{rep}/{precision}/{form}`` (``…@{n}t`` for n threads)."""
    results = {}
    thread_counts = args.thread_counts or [0]  # 0: leave the thread count as it is
    for amp in args.precisions:
        runs = [(rep, form) for rep in args.rep_losses for form in args.forms]
        agents = {(rep, form): make_agent(cfg, rep, amp == "bf16", device, args.compile, form != "plain",
                                          args.fast_skip if form == "partial" else ()) for rep, form in runs}
        for (rep, form), agent in agents.items():
            if form == "compiled":  # the fast forms under infra.compile.compile_agent, beside the eager rows
                from infra.compile import compile_agent
                compile_agent(agent)
        replays = {run: fake_replay(agents[run], cfg, args.batch_length, device) for run in runs}
        timed = [(rep, form, n) for rep, form in runs for n in thread_counts]
        times, cpu_times = {run: [] for run in timed}, {run: [] for run in timed}
        peaks = {run: 0 for run in timed}  # CUDA: the most memory allocated during one of its updates
        for round_index in range(args.warmup + args.reps):  # alternate agents, forms and threads every round
            for rep, form, threads in timed:
                if threads:
                    torch.set_num_threads(threads)
                if device.type == "cuda":
                    torch.cuda.reset_peak_memory_stats(device)
                seconds, cpu_seconds = timed_update(agents[rep, form], replays[rep, form], args.batch_size,
                                                    args.batch_length)
                if device.type == "cuda":
                    peaks[rep, form, threads] = max(peaks[rep, form, threads], torch.cuda.max_memory_allocated(device))
                if round_index >= args.warmup:
                    times[rep, form, threads].append(seconds)
                    cpu_times[rep, form, threads].append(cpu_seconds)
        if args.thread_counts:
            torch.set_num_threads(thread_counts[0])
        flops_of = {}
        for rep, form, threads in sorted(timed, key=lambda run: run[1] == "compiled"):  # eager rows count first
            agent = agents[rep, form]
            if form == "compiled":  # the same arithmetic as the eager fast forms; not counted through the graphs
                flops, profile = None, None
            else:
                flops = flops_of[rep, form] = flops_of.get((rep, form)) or count_flops(
                    agent, replays[rep, form], args.batch_size, args.batch_length)
                profile = profile_update(agent, replays[rep, form], args.batch_size, args.batch_length,
                                         args.profile) if args.profile and threads == thread_counts[0] else None
            if flops is None:
                flops = flops_of.get((rep, "fast")) or count_flops(agents[rep, form], replays[rep, form], args.batch_size,
                                                                   args.batch_length)
            median = statistics.median(times[rep, form, threads])
            name = f"{rep}/{amp}/{form}" + ("+compile" if args.compile else "") + (f"@{threads}t" if args.thread_counts else "")
            results[name] = {
                "median_s": median, "min_s": min(times[rep, form, threads]), "times_s": times[rep, form, threads],
                "cpu_median_s": statistics.median(cpu_times[rep, form, threads]),
                "gflop": flops["total"], "gflop_by_op": flops["by_op"],
                "achieved_gflops": flops["total"] / median,
                "params": agent.parameter_counts()["total"],
            }
            if profile is not None:
                results[name]["profile"] = profile
            if device.type == "cuda":  # all agents and fake replays of this precision are resident
                results[name]["peak_memory_gib"] = peaks[rep, form, threads] / 2**30
        del agents, replays
    return results


def random_actions(rng, num: int, action_dim: int, discrete: bool) -> np.ndarray:
    """(num, action_dim) float32 random actions: uniform in [−1, 1], or one-hot for a discrete env."""
    if discrete:
        return np.eye(action_dim, dtype=np.float32)[rng.integers(action_dim, size=num)]
    return rng.uniform(-1, 1, (num, action_dim)).astype(np.float32)


def bench_collection(args, cfg=None) -> dict:
    """Steps/s of VectorEnv with random actions for each env count, against the bare renderer,
    and (given ``cfg``) ``Agent.act`` of the ``--size`` agent on that many envs' observations.

    The bare renderer is one env's ``_render`` timed alone (no physics, no wrappers), on states
    reached by stepping that env with random actions between the timed renders. The
    measurements alternate in blocks of ``--env-block`` steps (0.1 s or so each), because a
    shared machine's speed drifts by more than the overheads being measured; the medians over
    the blocks are reported. (Rounds of hundreds of steps gave walker's one env 0.82–0.89 of
    the bare renderer where 5-step blocks gave 0.93–1.00 on the same machine.)
    ``envsN_vs_bare`` is N envs' steps/s over the bare renderer's renders/s: for one env, 1.0
    means collection costs nothing beyond rendering. (With Mesa's llvmpipe one render already
    spreads over every core, so N envs on a small CPU are not N times faster.)
    ``act/envsN_ms`` is one ``Agent.act`` (encoder, filtering step, policy sample) for N envs,
    timed in the same blocks: a training iteration costs it plus one N-env step.
    """
    import envs
    out = {}
    kwargs = dict(obs="pixels", action_repeat=2, fast_render=args.fast_render)
    rng = np.random.default_rng(0)
    agent, acts = None, {num: [] for num in args.env_counts}
    if cfg is not None:  # the agent the updates time, as training acts with it (fp32, fast forms)
        agent = make_agent(cfg, "r2", False, torch.device("cpu"), fast_forms="fast" in args.forms)
        states = {num: agent.initial_state(num) for num in args.env_counts}
        observations = {num: {"image": torch.randint(0, 256, (num, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8),
                              "is_first": torch.zeros(num, dtype=torch.bool)} for num in args.env_counts}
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
                if single.step(random_actions(rng, 1, single.action_dim, single.discrete)[0])["is_last"]:
                    single.reset()
                start = time.perf_counter()
                single._render()  # every env renders through _render
                elapsed += time.perf_counter() - start
            rates["bare"].append(block / elapsed)
            for num, vec in vecs.items():
                start = time.perf_counter()
                for _ in range(block):
                    vec.step(random_actions(rng, num, vec.action_dim, vec.discrete))
                rates[num].append(block * num / (time.perf_counter() - start))
                if agent is not None:
                    start = time.perf_counter()
                    for _ in range(block):
                        _, states[num] = agent.act(observations[num], states[num])
                    acts[num].append((time.perf_counter() - start) / block)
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
    for num, seconds in acts.items():
        if seconds:
            out[f"act/envs{num}_ms"] = 1e3 * statistics.median(seconds)
    return out


def bench_overlap(args, cfg, device) -> dict:
    r"""Seconds of one training iteration of the ``cpu`` recipe (an N-env step of
    ``--env-tasks[0]``, N = the last of ``--env-counts``, and an update every
    frames-per-update frames, 16 frames there: every second step of 4 envs × 2 frames) with the
    envs stepping after the updates ("after", ``VectorEnv.step``, as ``train.py`` does) and beside
    them ("beside", ``step_async`` before the updates and ``step_wait`` after them). The two
    alternate in each of ``--overlap`` rounds of ``--env-block`` updates; medians over rounds.
    The updates are the ``--size`` R2-Dreamer agent's on fake data (``--batch-size``,
    ``--batch-length``)."""
    import envs
    recipe = train.Config(**train.RECIPES["cpu"])
    num, task = args.env_counts[-1], args.env_tasks[0]
    steps_per_update = train.frames_per_update_of(recipe) / (num * recipe.action_repeat)
    agent = make_agent(cfg, "r2", False, device, fast_forms="fast" in args.forms)
    replay = fake_replay(agent, cfg, args.batch_length, device)
    vec = envs.VectorEnv(task, 0, num, obs="pixels", action_repeat=recipe.action_repeat,
                         fast_render=args.fast_render)
    rng = np.random.default_rng(0)
    times = {"after": [], "beside": []}
    try:
        vec.reset()
        timed_update(agent, replay, args.batch_size, args.batch_length)  # warm-up
        for round_ in range(args.overlap):
            for form in ("after", "beside") if round_ % 2 == 0 else ("beside", "after"):
                start, owed = time.perf_counter(), 0.0
                for _ in range(max(1, round(args.env_block * steps_per_update))):
                    actions = random_actions(rng, num, vec.action_dim, vec.discrete)
                    if form == "beside":
                        vec.step_async(actions)
                    owed += 1 / steps_per_update
                    while owed >= 1:
                        timed_update(agent, replay, args.batch_size, args.batch_length)
                        owed -= 1
                    if form == "beside":
                        vec.step_wait()
                    else:
                        vec.step(actions)
                times[form].append(time.perf_counter() - start)
    finally:
        vec.close()
    out = {"task": task, "envs": num, "steps_per_update": steps_per_update}
    for form, seconds in times.items():
        out[f"{form}_s_per_update"] = statistics.median(seconds) / args.env_block
    out["speedup_beside_over_after"] = out["after_s_per_update"] / out["beside_s_per_update"]
    return out


def bench_run(flags: str) -> dict:
    r"""A whole ``train.py`` run with ``flags``, its wall-clock and CPU seconds split into the
    updates, acting and env steps of collection, and evaluation (its acting and env steps apart).

    The pieces are timed by wrapping the built agent's ``update``, ``Agent.act``, ``VectorEnv.step_wait`` and
    ``train.evaluate`` for the run; "other" is the rest of the loop (replay, logging,
    checkpoints, env start-up). CPU seconds are the main process's: the env workers render in
    their own processes, so an env step's CPU column is only its waiting main process's share.
    Without ``--logdir`` in ``flags`` the run goes to a temporary folder.
    """
    import dataclasses
    import shlex
    import tempfile

    from suites.vector_env import VectorEnv
    cfg = train.parse_args(shlex.split(flags))
    if not cfg.logdir:
        cfg = dataclasses.replace(cfg, logdir=os.path.join(tempfile.mkdtemp(prefix="bench-run-"), "run"))
    split = {name: [0, 0.0, 0.0] for name in ("update", "act", "env_step", "evaluate", "eval_act", "eval_env_step")}
    evaluating = [False]

    def timed(function, label, eval_label=None):
        def wrapper(*args, **kwargs):
            key = eval_label if eval_label and evaluating[0] else label
            start, start_cpu = time.perf_counter(), time.process_time()
            evaluating[0] = evaluating[0] or label == "evaluate"
            try:
                return function(*args, **kwargs)
            finally:
                evaluating[0] = evaluating[0] and label != "evaluate"
                row = split[key]
                row[0] += 1
                row[1] += time.perf_counter() - start
                row[2] += time.process_time() - start_cpu
        return wrapper

    def timing_updates(build_agent):
        def build(*args, **kwargs):
            agent = build_agent(*args, **kwargs)
            agent.update = timed(agent.update, "update")  # the form in place: plain, fast or compiled
            return agent
        return build

    patches = [(Agent, "act", "act", "eval_act"), (VectorEnv, "step_wait", "env_step", "eval_env_step"),
               (train, "evaluate", "evaluate", None)]
    saved = [(owner, name, getattr(owner, name)) for owner, name, _, _ in patches] + [
        (train, "build_agent", train.build_agent)]
    for owner, name, label, eval_label in patches:
        setattr(owner, name, timed(getattr(owner, name), label, eval_label))
    train.build_agent = timing_updates(train.build_agent)  # the fast update is the agent's own attribute
    threads = torch.get_num_threads()
    start, start_cpu = time.perf_counter(), time.process_time()
    error = None
    try:
        train.main(cfg)  # its agent gets the fast forms of cfg.fast (train.build_agent)
        run_threads = torch.get_num_threads()
    except Exception as exc:  # noqa: BLE001  the timings so far are still the run's; the error is reported
        error, run_threads = f"{type(exc).__name__}: {exc}", torch.get_num_threads()
    finally:
        for owner, name, function in saved:
            setattr(owner, name, function)
        torch.set_num_threads(threads)  # and its thread count (--threads)
    total, total_cpu = time.perf_counter() - start, time.process_time() - start_cpu
    out = {"flags": flags, "logdir": cfg.logdir, "frames": cfg.steps, "threads": run_threads,
           "total_s": total, "total_cpu_s": total_cpu, "error": error}
    for name, (calls, seconds, cpu) in split.items():
        out[name] = {"calls": calls, "s": seconds, "cpu_s": cpu, "s_per_1000_frames": 1000 * seconds / cfg.steps}
    timed_parts = ("update", "act", "env_step", "evaluate")
    rest = total - sum(split[name][1] for name in timed_parts)
    out["other"] = {"s": rest, "cpu_s": total_cpu - sum(split[name][2] for name in timed_parts),
                    "s_per_1000_frames": 1000 * rest / cfg.steps}
    out["s_per_1000_frames"] = 1000 * total / cfg.steps
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", default="12M", choices=tuple(train.SIZES), help="model size preset (default 12M)")
    parser.add_argument("--batch-size", type=int, default=16, help="B, sequences per update (default 16)")
    parser.add_argument("--batch-length", type=int, default=64, help="T, steps per sequence (default 64)")
    parser.add_argument("--reps", type=int, default=5, help="timed updates per agent and precision")
    parser.add_argument("--warmup", type=int, default=3,
                        help="untimed updates first (the allocator settles over the first few)")
    parser.add_argument("--precisions", default="fp32,bf16", type=lambda s: s.split(","),
                        help="comma-separated: fp32 and/or bf16 (autocast) (default fp32,bf16)")
    parser.add_argument("--shift-pad", type=int, default=3,
                        help="the largest shift of DreamerPro's two views (train.py's --shift-pad; 0: DreamerPro "
                             "without augmentation) (default 3)")
    parser.add_argument("--rep-losses", default="r2,dreamer", type=lambda s: s.split(","),
                        help="comma-separated agents: r2, dreamer, infonce, dreamerpro (default r2,dreamer)")
    parser.add_argument("--forms", default="fast,plain", type=lambda s: s.split(","),
                        help="fast: fast.apply(agent) (training's default); plain: the definitions (--no-fast); "
                             "compiled: the fast forms with infra.compile.compile_agent, timed beside the eager "
                             "rows (--compile compiles every row; the warm-up compiles)")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (default auto)")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch intra-op threads (0: torch's default); 1 on a CPU shared with other jobs")
    parser.add_argument("--no-env", action="store_true", help="skip the collection benchmark")
    parser.add_argument("--no-updates", action="store_true", help="skip the update benchmark (collection only)")
    parser.add_argument("--env-tasks", default="walker_walk", type=lambda s: s.split(","),
                        help="comma-separated tasks of the collection benchmark (default walker_walk)")
    parser.add_argument("--env-counts", default="1,2", type=lambda s: [int(x) for x in s.split(",")],
                        help="comma-separated numbers of env processes to time (default 1,2)")
    parser.add_argument("--env-steps", type=int, default=200, help="timed agent steps per env count")
    parser.add_argument("--env-block", type=int, default=5,
                        help="agent steps per alternating block of the collection timing")
    parser.add_argument("--fast-render", action="store_true",
                        help="collection without shadows, multisampling and reflections (changes the images)")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the per-step modules (infra.compile); warm-up includes compilation")
    parser.add_argument("--no-keep-freed-memory", dest="keep_freed_memory", action="store_false",
                        help="leave glibc's default (freed buffers returned to the kernel), to see what "
                             "infra.memory.keep_freed_memory changes")
    parser.add_argument("--fast-skip", default=(), type=lambda s: tuple(s.split(",")), metavar="NAMES",
                        help="also time the form 'partial': the fast forms with these left plain (fast.names(), "
                             "e.g. Linear.forward,RSSM.core), the code before those rewrites")
    parser.add_argument("--thread-counts", default=None, type=lambda s: [int(x) for x in s.split(",")],
                        help="time every update at each of these torch thread counts, alternating within "
                             "each round (rows …@{n}t); e.g. 1,2")
    parser.add_argument("--profile", type=int, default=0, metavar="N",
                        help="one more update per row under an aten-op timer (thread CPU time): the N most "
                             "expensive operators and (operator, shapes), printed and in the JSON")
    parser.add_argument("--run", default=None, metavar="FLAGS",
                        help="instead: a whole train.py run with these flags (one string), its time split into "
                             "updates, collection and evaluation")
    parser.add_argument("--overlap", type=int, default=0, metavar="ROUNDS",
                        help="instead: the cpu recipe's training iteration with the envs stepping after the updates "
                             "(train.py's) against beside them, alternating for ROUNDS rounds of --env-block updates")
    parser.add_argument("--json", default="bench.json", help="where to write the results")
    args = parser.parse_args(argv)
    if args.thread_counts is not None and min(args.thread_counts) < 1:
        parser.error(f"--thread-counts takes counts of 1 or more, got {','.join(map(str, args.thread_counts))}")
    if args.run is not None:  # a whole run: train.py sets up the process itself
        try:
            result = {"run": bench_run(args.run)}
        except ConfigError as exc:
            parser.error(str(exc))
        run = result["run"]
        if run["error"]:
            print(f"warning: the run stopped with {run['error']}", file=sys.stderr)
        print(f"run ({run['frames']} frames, {run['threads']} threads): {run['total_s']:.0f} s wall, "
              f"{run['total_cpu_s']:.0f} s CPU (main process), {run['s_per_1000_frames']:.0f} s per 1,000 frames")
        for name in ("update", "act", "env_step", "evaluate", "eval_act", "eval_env_step", "other"):
            row = run[name]
            calls = f"{row['calls']:6d} calls, " if "calls" in row else " " * 14
            print(f"  {name:>14}: {calls}{row['s']:8.1f} s wall, {row['cpu_s']:8.1f} s CPU, "
                  f"{row['s_per_1000_frames']:6.1f} s per 1,000 frames")
        with open(args.json, "w") as handle:
            json.dump(result, handle, indent=2)
        print(f"wrote {args.json}")
        return result
    if set(args.forms) - {"fast", "plain", "compiled"} or ("compiled" in args.forms and "fast" not in args.forms):
        parser.error(f"--forms takes fast, plain and/or compiled (compiled beside fast; --fast-skip adds partial), "
                     f"got {','.join(args.forms)}")
    if args.threads < 0:
        parser.error(f"--threads must be 0 (torch's default) or more, got {args.threads}")
    if args.fast_skip:
        if set(args.fast_skip) - set(fast.names()):
            parser.error(f"--fast-skip takes names of {', '.join(fast.names())}; got {','.join(args.fast_skip)}")
        args.forms = args.forms + ["partial"]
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
    if args.shift_pad < 0:
        parser.error(f"--shift-pad must be 0 or more, got {args.shift_pad}")
    cfg = train.Config(**train.SIZES[args.size], shift_pad=args.shift_pad)
    info = {"machine": platform.processor() or platform.machine(), "cpus": torch.get_num_threads(),
            "torch": torch.__version__, "device": str(device), "size": args.size, "shift_pad": args.shift_pad,
            "batch": [args.batch_size, args.batch_length], "allocator": "glibc, freed memory kept" if kept else "default"}
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    if args.overlap:
        if args.no_env:
            parser.error("--overlap steps real envs: leave out --no-env")
        result = {"info": info, "overlap": bench_overlap(args, cfg, device)}
        row = result["overlap"]
        print(f"machine: {info}")
        print(f"a training iteration per update ({row['envs']} {row['task']} envs, an update every "
              f"{row['steps_per_update']:g} steps): envs after the updates {row['after_s_per_update']:.3f} s, "
              f"beside them {row['beside_s_per_update']:.3f} s ({row['speedup_beside_over_after']:.2f}x)")
        with open(args.json, "w") as handle:
            json.dump(result, handle, indent=2)
        print(f"wrote {args.json}")
        return result
    # The peak is measured before and after the updates and the higher figure kept: on a shared
    # machine one measurement can land in a slow spell and flatter the update's fraction of it.
    dtypes = {name: dtype for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16))
              if name == "fp32" or name in args.precisions}  # the precisions timed (fp32 always)
    peaks = {name: matmul_peak(dtype, device) for name, dtype in dtypes.items()}
    updates = {} if args.no_updates else bench_updates(cfg, args, device)
    peaks_after = {name: matmul_peak(dtype, device) for name, dtype in dtypes.items()}
    info["matmul_peak_before_after"] = {name: [peaks[name], peaks_after[name]] for name in peaks}
    peaks = {name: max(peaks[name], peaks_after[name]) for name in peaks}
    result = {"info": info, "matmul_peak_gflops": peaks, "updates": updates}
    if not args.no_env:
        result["collection"] = bench_collection(args, cfg)
    print(f"machine: {info}")
    print("matmul peak: " + ", ".join(f"{name} {value:.0f} GFLOP/s" for name, value in peaks.items()))
    for name, row in updates.items():
        peak = peaks[name.split("/")[1]]
        print(f"update {name:>20}: median {row['median_s']:.3f} s, min {row['min_s']:.3f} s, "
              f"CPU {row['cpu_median_s']:.3f} s, {row['gflop']:.0f} GFLOP, {row['achieved_gflops']:.0f} GFLOP/s "
              f"({100 * row['achieved_gflops'] / peak:.0f}% of peak)")
        if "profile" in row:
            profile = row["profile"]
            print(f"  aten ops of one {name} update: {profile['calls']} calls, {profile['total_s']:.3f} s CPU")
            for op, calls, seconds in profile["by_op"]:
                print(f"    {op:<40} {calls:6d} calls {1e3 * seconds:9.1f} ms")
            for op, shapes, calls, seconds in profile["by_op_shape"]:
                print(f"    {op:<40} {calls:6d} calls {1e3 * seconds:9.1f} ms  {shapes[:90]}")
    suffixes = [("+compile" if args.compile else "") + (f"@{n}t" if args.thread_counts else "")
                for n in (args.thread_counts or [0])]
    for amp, suffix in ((amp, suffix) for amp in args.precisions for suffix in suffixes):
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
            rows = updates.get(f"{rep}/{amp}/compiled{suffix}"), updates.get(f"{rep}/{amp}/fast{suffix}")
            if all(rows):
                result[f"speedup_compiled_over_fast/{rep}/{amp}{suffix}"] = rows[1]["cpu_median_s"] / rows[0]["cpu_median_s"]
                print(f"compile_agent makes the {rep} update {rows[1]['median_s'] / rows[0]['median_s']:.2f}x faster "
                      f"(wall), {rows[1]['cpu_median_s'] / rows[0]['cpu_median_s']:.2f}x (CPU) ({amp}{suffix})")
            rows = updates.get(f"{rep}/{amp}/fast{suffix}"), updates.get(f"{rep}/{amp}/partial{suffix}")
            if all(rows):
                for clock in ("median_s", "cpu_median_s"):
                    result[f"speedup_fast_over_partial/{rep}/{amp}{suffix}/{clock}"] = rows[1][clock] / rows[0][clock]
                print(f"{', '.join(args.fast_skip)} make the {rep} update {rows[1]['median_s'] / rows[0]['median_s']:.2f}x "
                      f"faster (wall), {rows[1]['cpu_median_s'] / rows[0]['cpu_median_s']:.2f}x (CPU) ({amp}{suffix})")
    if args.thread_counts and len(args.thread_counts) > 1:
        first = args.thread_counts[0]
        for name, row in updates.items():
            base, threads = name.rsplit("@", 1)
            if threads != f"{first}t":
                continue
            for n in args.thread_counts[1:]:
                other = updates[f"{base}@{n}t"]
                ratio = row["median_s"] / other["median_s"]
                result[f"speedup_threads/{base}/{n}_over_{first}"] = ratio
                print(f"{n} threads make the {base} update {ratio:.2f}x faster than {first} (wall clock; "
                      f"CPU {other['cpu_median_s']:.3f} s against {row['cpu_median_s']:.3f} s)")
    for name, value in result.get("collection", {}).items():
        print(f"collection {name}: {value:.2f}" if name.endswith("_vs_bare") else f"collection {name}: {value:.1f}")
    with open(args.json, "w") as handle:
        json.dump(result, handle, indent=2)
    print(f"wrote {args.json}")
    return result


if __name__ == "__main__":
    main()
