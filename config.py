r"""The hyperparameter sheet: every setting of a run, and where each number comes from.

``Config`` holds every number of the method as a field, grouped by the paper's sections with its
source in a comment; each field is a ``--flag`` of ``python train.py`` (``--help`` lists them with
their defaults, the paper's DMC runs). Named settings are plain dicts applied in this order, the
explicit flags last (they win): the task suite's protocol (``SUITE_SETTINGS``), the ``--recipe``
(``RECIPES``), the ``--size`` preset (``SIZES``). ``parse_args`` builds a ``Config`` from a
command line (``train.parse_args`` gives it the task names of ``envs``). Each ``--help`` group is
the ``section`` its first field names. Importing this file has no side effects.
"""

from __future__ import annotations

import dataclasses

from infra.cli import ConfigError, field, parse_args as _parse_args

# Model sizes (paper §4, as DreamerV3's; the official size presets). `debug` is a tiny model for
# tests and smoke runs; neither it nor `small` is a size of the paper.
SIZES = {
    "debug": dict(deter=64, hidden=32, stoch=8, classes=4, blocks=4, depth=4, units=32),
    # `small`: a CPU preset (not the paper's), trained with --lr 3e-4 --warmup 100 (docs/results.md).
    "small": dict(deter=512, hidden=128, stoch=16, classes=8, blocks=4, depth=8, units=128),
    "12M": dict(deter=2048, hidden=256, stoch=32, classes=16, blocks=8, depth=16, units=256),
    "25M": dict(deter=3072, hidden=384, stoch=32, classes=24, blocks=8, depth=24, units=384),
    "50M": dict(deter=4096, hidden=512, stoch=32, classes=32, blocks=8, depth=32, units=512),
    "100M": dict(deter=6144, hidden=768, stoch=32, classes=48, blocks=8, depth=48, units=768),
    "200M": dict(deter=8192, hidden=1024, stoch=32, classes=64, blocks=8, depth=64, units=1024),
    "400M": dict(deter=12288, hidden=1536, stoch=32, classes=96, blocks=8, depth=96, units=1536),
}
MODEL_FIELDS = ("deter", "hidden", "stoch", "classes", "blocks", "depth", "units")
# Recipes: named sets of settings, applied before the --size preset and the explicit flags (which
# win). `paper` is the paper's protocol (the defaults); `cpu` learns a DMC pixel task visibly on
# two CPU cores (a whole walker_stand run alone on a 2-core host with bf16 units: 18 minutes, 24 in
# float32; 57-80 minutes two at a time, one thread each, on AVX2-only hosts; docs/speed.md);
# `smoke` runs the whole loop (collection, updates, evaluation, checkpoint) in about two minutes. Neither `cpu` nor `smoke` is a setting of the paper
# (docs/results.md: what they change and what they learn). `cpu` keeps DreamerPro's prototype
# freeze at the paper's share of a run (10,000 of 252,500 updates, 4 %; a 20k-40k-frame cpu run
# makes 1,250-2,500 updates): 100 updates, not the 10,000 that would outlast the whole run.
RECIPES = {
    "paper": {},
    "cpu": dict(size="small", steps=20_000, envs=4, train_ratio=64, batch_length=32, lr=3e-4, warmup=100,
                eval_every=5_000, replay_capacity=100_000, pro_freeze=100, shadow_size=1024),
    "smoke": dict(size="debug", steps=1_000, envs=1, train_ratio=32, batch_size=8, batch_length=16, warmup=10,
                  eval_every=1_000, eval_episodes=1, log_every=250, replay_capacity=5_000, video_every=0, threads=1),
}
# Benchmark protocols that differ from the defaults (DMC's), applied when a task of the suite is
# chosen, before the recipe, the --size preset and the flags: the official code's env configs and run
# scripts (docs/benchmarks.md). Memory Maze's 100M frames are a cluster's budget.
SUITE_SETTINGS = {
    "atari": dict(steps=410_000, envs=1, action_repeat=4, train_ratio=128, eval_episodes=100, size="200M"),
    "crafter": dict(steps=1_010_000, envs=1, action_repeat=1, train_ratio=512, size="200M"),
    "memorymaze": dict(steps=100_100_000, envs=1, action_repeat=2, train_ratio=512),
}


def suite_settings(task: str, suite_of) -> dict:
    """The benchmark protocol of ``task``'s suite ({} for DMC, Meta-World and unknown names);
    ``suite_of``: task name → suite name, a ValueError for an unknown name (``envs.check_task``)."""
    try:
        return SUITE_SETTINGS.get(suite_of(task), {})
    except ValueError:
        return {}


# A resumed run must agree with its checkpoint on these; other settings (steps, eval_every, lr…) may change.
RESUME_MUST_MATCH = ("task", "obs", "size", "rep_loss", "image_size", "envs", "action_repeat", *MODEL_FIELDS)


@dataclasses.dataclass(frozen=True)
class Config:
    """Every setting of a run. Defaults: the paper's DMC runs (the official dmc_vision, size12M)."""

    recipe: str = field("paper", "named settings: paper (the paper's runs), cpu (learns on 2 CPU cores in "
                        "18-80 minutes, by host: docs/speed.md) or smoke (the whole loop in about two minutes); explicit flags win",
                        choices=tuple(RECIPES),
                        section="the run")
    task: str = field("walker_walk", "task name; --list-tasks prints them all")
    obs: str = field("pixels", "observation type", choices=("pixels", "state"))
    steps: int = field(1_010_000, "environment frames to train for (action repeat included)")
    seed: int = field(0, "random seed; env i gets seed + i")
    logdir: str = field("", "run folder (default: runs/<task>/<obs>-<rep loss>-<size>-seed<seed>…, one per run: "
                        "the same command resumes; docs/runs.md)")
    device: str = field("auto", "auto (CUDA when a GPU is visible, else cpu; never mps), cpu, cuda, cuda:N or mps "
                        "(Apple GPUs: written and tested by simulation only, docs/runs.md)")
    envs: int = field(16, "parallel training environments (separate processes)")
    eval_every: int = field(10_000, "frames between evaluations (also at frame 0)")
    eval_episodes: int = field(10, "greedy episodes per evaluation")
    log_every: int = field(5_000, "frames between train metric logs")

    train_ratio: int = field(512, "replayed steps per agent step: one update per B·T·repeat/ratio frames",
                             section="data and the train ratio (paper §3, Algorithm 1)")
    batch_size: int = field(16, "B, replay sequences per update")
    batch_length: int = field(64, "T, steps per replay sequence")
    action_repeat: int = field(2, "frames per agent step")
    image_size: int = field(64, "rendered image side (a multiple of 16; the paper uses 64)")
    replay_capacity: int = field(500_000, "replay transitions kept (about 22 KB each at 12M)")
    pretrain: int = field(0, "updates at the first training iteration (the official pretrain)")

    rep_loss: str = field("r2", "representation loss: r2 (R2-Dreamer), dreamer (DreamerV3's decoder), "
                          "infonce (Dreamer-InfoNCE) or dreamerpro (DreamerPro); paper §4",
                          choices=("r2", "dreamer", "infonce", "dreamerpro"),
                          section="world model and representation (paper §2–3)")
    augment: str = field("none", "shift: train on images shifted by up to --shift-pad px (the augmentation "
                         "ablation, paper §5)", choices=("none", "shift"))
    shift_pad: int = field(3, "largest shift in pixels, of --augment shift and of DreamerPro's two views")
    r2_lambda: float = field(5e-4, "λ, weight of the off-diagonal term of L_R2 (paper §2)")
    free_nats: float = field(1.0, "KL free bits, in nats (DreamerV3)")
    unimix: float = field(0.01, "uniform mixture of the latent and discrete-action categoricals (DreamerV3)")
    bins: int = field(255, "two-hot bins of the reward and critic heads (DreamerV3)")

    scale_dyn: float = field(1.0, "scale of L_dyn, KL(sg(q) ‖ p)",
                             section="loss scales (paper §3: L = Σ scale · term)")
    scale_rep: float = field(0.1, "scale of L_rep, KL(q ‖ sg(p))")
    scale_r2: float = field(0.05, "scale of L_R2 (paper §2)")
    scale_reward: float = field(1.0, "scale of the reward NLL")
    scale_cont: float = field(1.0, "scale of the continue NLL")
    scale_policy: float = field(1.0, "scale of the actor loss")
    scale_value: float = field(1.0, "scale of the critic loss on imagination")
    scale_repval: float = field(0.3, "scale of the critic loss on replay (official repval)")

    horizon: int = field(15, "imagination horizon H",
                         section="behaviour learning in imagination (paper §3; DreamerV3)")
    discount_horizon: float = field(333.0, "γ = 1 − 1/discount_horizon")
    return_lambda: float = field(0.95, "λ of the λ-returns")
    entropy: float = field(3e-4, "η, actor entropy bonus")
    actor_layers: int = field(3, "hidden layers of the actor MLP")
    critic_layers: int = field(3, "hidden layers of the critic MLP")
    min_std: float = field(0.1, "smallest std of the bounded-normal policy")
    max_std: float = field(1.0, "largest std of the bounded-normal policy")
    slow_critic_fraction: float = field(0.02, "slow critic θ' ← f θ + (1 − f) θ'")
    slow_critic_every: int = field(1, "updates between slow-critic steps")
    return_low: float = field(0.05, "lower percentile of the return scale S")
    return_high: float = field(0.95, "upper percentile of the return scale S")
    return_decay: float = field(0.99, "EMA decay of the return percentiles")

    pro_prototypes: int = field(2500, "DreamerPro: number of prototypes",
                                section="DreamerPro, the prototype baseline (paper §4; its official settings)")
    pro_dim: int = field(32, "DreamerPro: prototype dimension")
    pro_temperature: float = field(0.1, "DreamerPro: softmax temperature of the prototype scores")
    pro_sinkhorn_eps: float = field(0.05, "DreamerPro: Sinkhorn-Knopp ε")
    pro_sinkhorn_iters: int = field(3, "DreamerPro: Sinkhorn-Knopp iterations")
    pro_ema: float = field(0.05, "DreamerPro: EMA fraction of the target encoder and projection")
    pro_freeze: int = field(10_000, "DreamerPro: updates during which the prototypes are frozen")

    lr: float = field(4e-5, "LaProp learning rate (one for all modules)",
                      section="optimisation (paper §3)")
    beta1: float = field(0.9, "LaProp β₁")
    beta2: float = field(0.999, "LaProp β₂")
    eps: float = field(1e-20, "LaProp ε")
    agc: float = field(0.3, "adaptive gradient clipping: ‖g‖ ≤ agc · max(‖θ‖, agc_pmin) per tensor")
    agc_pmin: float = field(1e-3, "the smallest ‖θ‖ AGC uses")
    warmup: int = field(1000, "updates of linear learning-rate warm-up")

    size: str = field("12M", "model size preset", choices=tuple(SIZES),
                      section="model sizes: filled from the --size preset unless given (paper §4)")
    deter: int = field(2048, "RSSM deterministic size D")
    hidden: int = field(256, "RSSM hidden width")
    stoch: int = field(32, "latent variables S")
    classes: int = field(16, "classes per latent variable K")
    blocks: int = field(8, "block-GRU blocks G")
    depth: int = field(16, "CNN depth (channels of the first stage / 2)")
    units: int = field(256, "MLP width U")

    threads: int = field(0, "torch threads (0: torch's default, OMP_NUM_THREADS or one per core); runs side by "
                         "side want cores / runs each (tools/sweep.py --local sets it; two 2-thread runs on 2 "
                         "cores update 2x slower than at --threads 1)",
                         section="engineering: the same method, faster or safer (docs/speed.md, docs/runs.md)")
    fast: bool = field(True, "exact speed rewrites (fast/; --no-fast runs the plain forms the code defines)")
    compile: bool | None = field(None, "torch.compile the model (default: on for CUDA)")
    amp: bool | None = field(None, "bf16 autocast for the update (default: on for CUDA and for CPUs with bf16 "
                             "matrix units, AMX or AVX512-BF16; off otherwise, where it is slower)")
    replay_on_device: bool | None = field(None, "keep the replay on the training device (default: on CUDA, in "
                                          "GPU memory; in host memory elsewhere, mps included); "
                                          "--no-replay-on-device keeps it in host memory and copies each batch")
    keep_freed_memory: bool = field(True, "CPU: glibc keeps freed buffers for the next update (~1.3x faster updates here)")
    fast_render: bool = field(False, "MuJoCo: no shadows/AA/reflections (faster, changes the images)")
    shadow_size: int = field(0, "MuJoCo: texels per side of the shadow map (0: the task's own, 2048 on DMC; "
                             "1024 renders faster and changes a negligible share of pixels, docs/speed.md)")
    video_every: int = field(10, "write a video of one eval episode every N evaluations (0: never)")
    video_size: int = field(256, "pixels of the larger render beside the agent's view in the videos")
    wandb: str = field("", "W&B project to mirror the scalars and videos to (pip install -r "
                       "requirements-wandb.txt; WANDB_MODE=offline needs no account); default: none, "
                       "TensorBoard and metrics.jsonl only")
    dry_run: bool = field(False, "build everything, render one observation, time two updates on a batch of it, "
                          "exit (fails if a loss is not finite)")
    max_skips: int = field(10, "stop after this many consecutive updates with a non-finite loss or gradient")

    distraction: str = field("camera,color", "dcs_<task> only: distraction types, comma-separated: color, camera, "
                             "background (needs --distraction-videos), or none",
                             section="Distracting Control Suite (docs/benchmarks.md)")
    distraction_difficulty: str = field("easy", "dcs_<task> only: the suite's preset: the colour range, camera "
                                        "angles and zoom, background videos grow with it",
                                        choices=("easy", "medium", "hard"))
    distraction_dynamic: bool = field(False, "dcs_<task> only: distractions also move within an episode (colour "
                                      "and camera random walks, the background video plays), not only at resets")
    distraction_videos: str = field("", "dcs_<task> only: folder of background videos, <video>/<frame>.jpg: DAVIS "
                                    "2017's JPEGImages/480p (default: none)")


    def __post_init__(self):
        # One spelling per set of distraction types (sorted, each once): the order of
        # --distraction does not make another run (its folder, default_logdir, hashes the text).
        if isinstance(self.distraction, str):
            names = {name.strip() for name in self.distraction.split(",") if name.strip()}
            object.__setattr__(self, "distraction", ",".join(sorted(names)))


def parse_args(argv=None, suite_of=None, list_tasks=None) -> Config:
    """Config from the command line: defaults, the task suite's protocol (``SUITE_SETTINGS``), the
    --recipe, the --size preset, then the flags.

    Args:
        argv: the flags (default: ``sys.argv[1:]``).
        suite_of: task name → suite name (``envs.check_task``) for the suite's protocol; None: none.
        list_tasks: callable() → the printable task listing of ``--list-tasks`` (``envs.list_tasks``).
    """
    def list_and_exit(args):
        if args.get("list_tasks"):
            if list_tasks is None:
                raise ConfigError("--list-tasks: no task listing given here (python train.py --list-tasks)")
            print(list_tasks())
            raise SystemExit(0)
    protocols = None if suite_of is None else (lambda task: suite_settings(task, suite_of))
    return _parse_args(Config, SIZES, MODEL_FIELDS, argv, "Train R2-Dreamer.", extra=list_and_exit, recipes=RECIPES,
                       protocols=protocols)
