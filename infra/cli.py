r"""The command line of train.py, generated from its ``Config`` dataclass; the default run folder.

Every field becomes a ``--flag`` (underscores → hyphens) with the field's type, its choices and
its help text (``field(..., metadata={"help": ...})``); booleans get ``--flag/--no-flag`` (a
switch that is off by default, such as ``--dry-run``, just ``--flag``). ``--help`` groups the
flags by the sections the Config declares: the first field of each section names it
(``field(..., section="title")``) and the fields after it, in the sheet's order, belong to it. Settings
are applied in this order: the defaults, the benchmark protocol of the task's suite (Atari,
Crafter and Memory Maze differ from DMC), the ``--recipe``, the ``--size`` preset, the explicit
flags (which win). Bad input (unknown flag, bad choice, a word where a number belongs) is a
``ConfigError``: one line, no traceback; so is a value that cannot work (``check_config``, run
before anything is built or written).

``default_logdir`` names a run's folder by what makes it that run (task, observation,
representation loss, size, seed, recipe, and a short hash of any other setting changed), so that
the same command finds the same folder and resumes it.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json

from infra.dashboards import missing_wandb


class ConfigError(ValueError):
    """A bad command line or config; printed as one line, without a traceback."""


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are a ConfigError."""

    def error(self, message):
        raise ConfigError(message)


def _typed(kind):
    def convert(text):  # argparse's message names the flag: "argument --lr: expects a number, ..."
        try:
            value = float(text) if kind is int else kind(text)  # ints may be written 1e6
        except ValueError:
            raise argparse.ArgumentTypeError(f"expects a number, got {text!r}") from None
        if kind is int:
            if value != int(value):
                raise argparse.ArgumentTypeError(f"expects an integer, got {text!r}")
            value = int(value)
        return value
    return convert


def field(default, help_text, section: str | None = None, **kw):
    """A Config field with its help text (and ``choices``) for the generated flag; ``section``:
    the title of the ``--help`` group that this field opens (the fields after it join it)."""
    metadata = {"help": help_text, **kw, **({"section": section} if section else {})}
    return dataclasses.field(default=default, metadata=metadata)


def sections(config_cls) -> list[tuple[str, tuple[str, ...]]]:
    """The Config's sections and the fields of each, in the sheet's order: a field whose metadata
    names a ``section`` opens it; the fields before the first such field are in ``other``."""
    groups = []
    for item in dataclasses.fields(config_cls):
        if "section" in item.metadata or not groups:
            groups.append((item.metadata.get("section", "other"), []))
        groups[-1][1].append(item.name)
    return [(title, tuple(names)) for title, names in groups]


def parse_args(config_cls, presets: dict, preset_fields, argv=None, description: str = "", extra=None,
               recipes: dict | None = None, protocols=None):
    """Build ``config_cls`` from the command line: defaults, the task's benchmark protocol, the
    ``--recipe``, the ``--size`` preset, then the explicit flags.

    Args:
        config_cls: the frozen Config dataclass.
        presets: ``--size`` name → dict of field values (the model sizes).
        preset_fields: the fields a preset fills (their help says "default: from --size").
        extra: optional callable(args) → None for flags that act and exit (--list-tasks).
        recipes: ``--recipe`` name → dict of field values (a ``size`` among them picks the preset).
        protocols: optional callable(task) → dict of field values of the task's suite (Atari's
            action repeat, env count…; a ``size`` among them picks the preset unless the recipe does).
    """
    parser = _Parser(description=description, argument_default=argparse.SUPPRESS,
                     usage="%(prog)s [-h] [--list-tasks] [--recipe NAME] [--task NAME] [--FLAG VALUE ...]")
    parser.add_argument("--list-tasks", action="store_true", help="print every task by suite and exit")
    fields = {item.name: item for item in dataclasses.fields(config_cls)}
    for title, names in sections(config_cls):
        group = parser.add_argument_group(title)
        for name in names:
            _add_flag(group, fields[name], name in preset_fields)
    args = vars(parser.parse_args(argv))
    if extra is not None:
        extra(args)
    args.pop("list_tasks", None)
    protocol = dict(protocols(args.get("task", config_cls.task))) if protocols else {}
    recipe = dict((recipes or {}).get(args.get("recipe", getattr(config_cls, "recipe", None)), {}))
    preset = presets[args.get("size", recipe.get("size", protocol.get("size", config_cls.size)))]
    return config_cls(**{**protocol, **recipe, **preset, **args})


def _add_flag(group, item, from_preset: bool) -> None:
    """One ``--flag`` for a Config field; its help ends with the default, stated once."""
    flag, text = "--" + item.name.replace("_", "-"), item.metadata["help"]
    if from_preset:
        text += " (default: from --size)"
    elif "default" not in text and item.default is not False:  # a help text that explains its default keeps it
        text += f" (default {item.default})"
    if item.type == "bool" and item.default is False:
        group.add_argument(flag, action="store_true", help=text)
    elif item.type in ("bool", "bool | None"):
        group.add_argument(flag, action=argparse.BooleanOptionalAction, help=text)
    else:
        kind = {"int": int, "float": float, "str": str}[item.type]
        group.add_argument(flag, type=_typed(kind), choices=item.metadata.get("choices"), help=text)


# Settings that do not make a different run: how long it trains, how it is watched and where it
# runs. Changing them resumes the same run folder; every other setting is part of its identity.
NOT_IDENTITY = ("steps", "logdir", "device", "eval_every", "eval_episodes", "log_every", "video_every",
                "video_size", "dry_run", "max_skips", "threads", "fast", "compile", "amp", "replay_on_device",
                "keep_freed_memory", "wandb")


def default_logdir(cfg, recipes: dict, presets: dict, protocols=None) -> str:
    r"""The run folder of ``cfg`` when no --logdir is given: ``runs/<task>/<name>``.

    The name is ``<obs>-<rep_loss>[-shift]-<size>-seed<seed>`` plus ``-<recipe>`` for a recipe
    other than ``paper`` and ``-<8 hex digits>``, a hash of every other setting that differs from
    the baseline (the Config that ``cfg``'s benchmark protocol, recipe and ``--size`` preset alone
    give, in ``parse_args``'s order), leaving out ``NOT_IDENTITY``. So the same command always finds the
    same folder, and a run with another seed, agent or learning rate gets its own.
    """
    recipe = getattr(cfg, "recipe", "paper")
    protocol = dict(protocols(cfg.task)) if protocols else {}
    baseline = type(cfg)(**{**protocol, **recipes.get(recipe, {}), **presets[cfg.size], "recipe": recipe,
                            "task": cfg.task, "size": cfg.size})
    name = f"{cfg.obs}-{cfg.rep_loss}{'-shift' if cfg.augment != 'none' else ''}-{cfg.size}-seed{cfg.seed}"
    if recipe != "paper":
        name += f"-{cfg.recipe}"
    named = {"task", "obs", "rep_loss", "augment", "size", "seed", "recipe"}
    changed = {item.name: getattr(cfg, item.name) for item in dataclasses.fields(cfg)
               if item.name not in (*NOT_IDENTITY, *named) and getattr(cfg, item.name) != getattr(baseline, item.name)}
    if changed:
        name += "-" + hashlib.sha1(json.dumps(changed, sort_keys=True).encode()).hexdigest()[:8]
    return f"runs/{cfg.task.replace(':', '_').replace('/', '_')}/{name}"  # gym:ALE/Pong-v5: one folder


def check_positive(cfg, names) -> None:
    """ConfigError for the first field of ``names`` that is not a positive number."""
    for name in names:
        value = getattr(cfg, name)
        if value <= 0:
            kind = "a positive integer" if isinstance(value, int) else "positive"
            raise ConfigError(f"--{name.replace('_', '-')} must be {kind}, got {value}")


def check_config(cfg, model_fields, check_task=None) -> None:
    """ConfigError with one clear line for a value of train.py's ``Config`` that cannot work
    (``model_fields``: the size preset's fields, all positive; ``check_task``: optional
    callable(cfg) that raises ValueError, in one line, for settings the task cannot work with,
    such as ``envs.check_config``)."""
    if cfg.threads < 0:
        raise ConfigError(f"--threads must be 0 (torch's default) or more, got {cfg.threads}")
    if cfg.shadow_size < 0:
        raise ConfigError(f"--shadow-size must be 0 (the task's own) or more texels, got {cfg.shadow_size}")
    check_positive(cfg, ("steps", "envs", "train_ratio", "batch_size", "batch_length", "action_repeat", "image_size",
                         "eval_every", "eval_episodes", "log_every", "replay_capacity", "horizon", "warmup",
                         "max_skips", "discount_horizon", "slow_critic_every", "bins", *model_fields))
    if cfg.pretrain < 0 or cfg.video_every < 0 or cfg.video_size < 16:
        raise ConfigError("--pretrain and --video-every must be 0 or more, --video-size 16 or more")
    if cfg.batch_length < 2:
        raise ConfigError(f"--batch-length must be at least 2 (each sequence's first step only gives the "
                          f"context latent), got {cfg.batch_length}")
    if cfg.image_size % 16:
        raise ConfigError(f"--image-size must be a multiple of 16 (four 2× poolings), got {cfg.image_size}")
    if cfg.deter % cfg.blocks:
        raise ConfigError(f"--deter {cfg.deter} must be divisible by --blocks {cfg.blocks}")
    if cfg.bins % 2 == 0:
        raise ConfigError(f"--bins must be odd (a bin at exactly 0), got {cfg.bins}")
    if cfg.replay_capacity // cfg.envs < cfg.batch_length + 1:
        raise ConfigError("--replay-capacity must hold at least batch_length + 1 steps per env")
    if cfg.rep_loss == "dreamerpro" and cfg.obs != "pixels":
        raise ConfigError("--rep-loss dreamerpro augments images: use it with --obs pixels")
    if getattr(cfg, "wandb", "") and missing_wandb():
        raise ConfigError(missing_wandb())
    if check_task is not None:
        try:
            check_task(cfg)  # the task's name and its suite's settings (docs/benchmarks.md)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
