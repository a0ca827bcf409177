r"""Where a run computes: the ``--device`` choice, whether bf16 autocast pays on it, the seeds of
the process's generators, and moving a batch there."""

from __future__ import annotations

import random

import numpy as np
import torch

from infra.cli import ConfigError


def resolve_device(name: str) -> torch.device:
    """``--device`` → torch.device ("auto": CUDA when a GPU is visible); ConfigError otherwise."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"unknown --device {name!r}: use auto, cpu, cuda or cuda:N") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {name} asked for CUDA, but no GPU is visible: use --device cpu")
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"unsupported --device {name!r}: use auto, cpu, cuda or cuda:N")
    return device


def bf16_is_fast(device: torch.device) -> bool:
    """Whether bf16 autocast speeds the update up on ``device``: on CUDA, and on CPUs with bf16
    matrix units (AMX or AVX512-BF16, as ``torch.cpu.get_capabilities()`` reports). On a CPU
    without them bf16 is emulated and slower than float32 (docs/speed.md)."""
    if device.type == "cuda":
        return True
    capabilities = torch.cpu.get_capabilities() if hasattr(torch.cpu, "get_capabilities") else {}
    return bool(capabilities.get("amx_bf16") or capabilities.get("avx512_bf16"))


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def to_device(data: dict, device: torch.device) -> dict:
    """numpy or torch arrays → tensors on the device (images stay uint8)."""
    return {key: torch.as_tensor(value).to(device, non_blocking=True) for key, value in data.items()}
