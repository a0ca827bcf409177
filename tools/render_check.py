r"""What a render setting changes: the agent's images and the time a render takes.

    python tools/render_check.py                                    # walker_stand, 1024² against 2048²
    python tools/render_check.py --tasks walker_stand,cartpole_swingup,finger_spin --shadow-sizes 1024,512
    python tools/render_check.py --fast-render --json render.json   # also shadows, multisampling, reflections off

For each task one env renders as the task asks (dm_control: a 2048² shadow map, 4× multisampling,
reflections) and one env per variant (``--shadow-sizes``: ``suites.rendering.set_shadow_size``;
``--fast-render``: ``suites.rendering.apply_fast_render``) renders the same states: the base env
steps with random actions and each variant's physics is set to its state before rendering. Per
variant it reports, over ``--states`` states at ``--size``² pixels,

- ``share_over_2``: the share of pixel values (H × W × 3) that differ from the base image by more
  than 2 of 255 levels, and ``mean_abs`` / ``max_abs``, the mean and largest difference in levels;
- ``ms_per_render`` and ``cpu_ms_per_render``: wall-clock and process CPU time of one render
  (Mesa's llvmpipe renders on several threads of this process), the base and the variants
  alternating at every state so that a drifting machine slows all alike; ``speedup`` is the
  base's wall-clock time over the variant's.

A setting whose ``share_over_2`` is not negligible changes what the agent sees: the paper's
images are the base's. docs/speed.md has the measured figures.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

import envs  # noqa: E402


def timed_render(env) -> tuple:
    """(image, wall seconds, CPU seconds) of one render of ``env``'s current state."""
    start, start_cpu = time.perf_counter(), time.process_time()
    image = env._render()
    return image, time.perf_counter() - start, time.process_time() - start_cpu


def check_task(task: str, variants: dict, states: int, size: int, seed: int) -> dict:
    """The image differences and render times of ``variants`` ({name: make_env kwargs}) on ``task``."""
    rng = np.random.default_rng(seed)
    base = envs.make_env(task, seed, size=(size, size))
    others = {name: envs.make_env(task, seed, size=(size, size), **kwargs) for name, kwargs in variants.items()}
    times = {name: ([], []) for name in ("base", *others)}
    diffs = {name: [] for name in others}
    try:
        base.reset()
        for env in others.values():
            env.reset()
        for _ in range(states):
            if base.step(rng.uniform(-1, 1, base.action_dim))["is_last"]:
                base.reset()
            state = base.physics.get_state()
            for env in others.values():
                with env.physics.reset_context():  # recomputes the geometry of the state
                    env.physics.set_state(state)
            image, wall, cpu = timed_render(base)
            times["base"][0].append(wall)
            times["base"][1].append(cpu)
            for name, env in others.items():
                other, wall, cpu = timed_render(env)
                times[name][0].append(wall)
                times[name][1].append(cpu)
                diffs[name].append(np.abs(image.astype(np.int16) - other.astype(np.int16)))
    finally:
        base.close()
        for env in others.values():
            env.close()
    out = {"base": {"ms_per_render": 1e3 * statistics.median(times["base"][0]),
                    "cpu_ms_per_render": 1e3 * statistics.median(times["base"][1])}}
    for name in others:
        diff = np.stack(diffs[name])
        wall = 1e3 * statistics.median(times[name][0])
        out[name] = {"share_over_2": float((diff > 2).mean()), "mean_abs": float(diff.mean()),
                     "max_abs": int(diff.max()), "ms_per_render": wall,
                     "cpu_ms_per_render": 1e3 * statistics.median(times[name][1]),
                     "speedup": out["base"]["ms_per_render"] / wall}
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default="walker_stand", type=lambda s: s.split(","),
                        help="comma-separated MuJoCo tasks (default walker_stand)")
    parser.add_argument("--shadow-sizes", default="1024", type=lambda s: [int(x) for x in s.split(",")],
                        help="comma-separated shadow-map sizes to compare with the task's own (default 1024)")
    parser.add_argument("--fast-render", action="store_true",
                        help="also compare train.py's --fast-render (no shadows, multisampling, reflections)")
    parser.add_argument("--states", type=int, default=200, help="states rendered per task (default 200)")
    parser.add_argument("--size", type=int, default=64, help="image side in pixels (default 64, the agent's)")
    parser.add_argument("--seed", type=int, default=0, help="env seed and random actions' seed (default 0)")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args(argv)
    if min(args.shadow_sizes) < 1 or args.states < 1 or args.size < 1:
        parser.error("--shadow-sizes, --states and --size take positive numbers")
    for task in args.tasks:
        try:
            if envs.check_task(task) not in ("dmc", "dmc_subtle"):
                parser.error(f"{task!r} is not a DMC task; render_check compares DMC renders")
        except ValueError as exc:
            parser.error(str(exc))
    variants = {f"shadow{n}": {"shadow_size": n} for n in args.shadow_sizes}
    if args.fast_render:
        variants["fast_render"] = {"fast_render": True}
    results = {}
    for task in args.tasks:
        results[task] = check_task(task, variants, args.states, args.size, args.seed)
        base = results[task]["base"]
        print(f"{task}: the task's own render {base['ms_per_render']:.1f} ms "
              f"({base['cpu_ms_per_render']:.1f} ms CPU) at {args.size}x{args.size}")
        for name in variants:
            row = results[task][name]
            print(f"  {name:>12}: {100 * row['share_over_2']:.3f} % of pixel values differ by > 2 levels "
                  f"(mean {row['mean_abs']:.4f}, max {row['max_abs']}); {row['ms_per_render']:.1f} ms "
                  f"({row['cpu_ms_per_render']:.1f} ms CPU), {row['speedup']:.2f}x")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"states": args.states, "size": args.size, "seed": args.seed, "results": results}, handle, indent=2)
        print(f"wrote {args.json}")
    return results


if __name__ == "__main__":
    main()
