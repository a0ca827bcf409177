r"""The command line of train.py, generated from its ``Config`` dataclass.

Every field becomes a ``--flag`` (underscores → hyphens) with the field's type, its choices and
its help text (``field(..., metadata={"help": ...})``); booleans get ``--flag/--no-flag``. The
``--size`` preset is applied before explicit flags. Bad input (unknown flag, bad choice, a word
where a number belongs) is a ``ConfigError``: one line, no traceback; so is a value that cannot
work (``check_config``, run before anything is built or written).
"""

from __future__ import annotations

import argparse
import dataclasses


class ConfigError(ValueError):
    """A bad command line or config; printed as one line, without a traceback."""


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are a ConfigError."""

    def error(self, message):
        raise ConfigError(message)


def _typed(kind, flag):
    def convert(text):
        try:
            value = float(text) if kind is int else kind(text)  # ints may be written 1e6
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} expects a number, got {text!r}") from None
        if kind is int:
            if value != int(value):
                raise argparse.ArgumentTypeError(f"{flag} expects an integer, got {text!r}")
            value = int(value)
        return value
    return convert


def field(default, help_text, **kw):
    """A Config field with its help text (and ``choices``) for the generated flag."""
    return dataclasses.field(default=default, metadata={"help": help_text, **kw})


def parse_args(config_cls, presets: dict, preset_fields, argv=None, description: str = "", extra=None):
    """Build ``config_cls`` from the command line: defaults, then the ``--size`` preset, then flags.

    Args:
        config_cls: the frozen Config dataclass.
        presets: ``--size`` name → dict of field values (the model sizes).
        preset_fields: the fields a preset fills (their help says "default: from --size").
        extra: optional callable(parser, args) → None for flags that act and exit (--list-tasks).
    """
    parser = _Parser(description=description, argument_default=argparse.SUPPRESS)
    parser.add_argument("--list-tasks", action="store_true", help="print every task by suite and exit")
    for item in dataclasses.fields(config_cls):
        flag = "--" + item.name.replace("_", "-")
        meta = item.metadata
        default = " (default: from --size)" if item.name in preset_fields else f" (default {item.default})"
        if item.type in ("bool", "bool | None"):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, help=meta["help"] + default)
        else:
            kind = {"int": int, "float": float, "str": str}[item.type]
            parser.add_argument(flag, type=_typed(kind, flag), choices=meta.get("choices"),
                                help=meta["help"] + default)
    args = vars(parser.parse_args(argv))
    if extra is not None:
        extra(args)
    args.pop("list_tasks", None)
    preset = presets[args.get("size", config_cls.size)]
    return config_cls(**{**preset, **args})


def check_positive(cfg, names) -> None:
    """ConfigError for the first field of ``names`` that is not a positive number."""
    for name in names:
        value = getattr(cfg, name)
        if value <= 0:
            kind = "a positive integer" if isinstance(value, int) else "positive"
            raise ConfigError(f"--{name.replace('_', '-')} must be {kind}, got {value}")


def check_config(cfg, model_fields) -> None:
    """ConfigError with one clear line for a value of train.py's ``Config`` that cannot work
    (``model_fields``: the size preset's fields, all positive)."""
    check_positive(cfg, ("steps", "envs", "train_ratio", "batch_size", "batch_length", "action_repeat", "image_size",
                         "eval_every", "eval_episodes", "log_every", "replay_capacity", "horizon", "warmup",
                         "max_skips", "discount_horizon", "slow_critic_every", "bins", *model_fields))
    if cfg.pretrain < 0 or cfg.video_every < 0 or cfg.video_size < 16:
        raise ConfigError("--pretrain and --video-every must be 0 or more, --video-size 16 or more")
    if cfg.batch_size * cfg.batch_length < 2:
        raise ConfigError("--batch-size × --batch-length must be at least 2: the R2 correlation needs samples")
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
    import envs
    try:
        envs.check_task(cfg.task)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
