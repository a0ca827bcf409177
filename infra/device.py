r"""Where a run computes: the ``--device`` choice, whether bf16 autocast pays on it, a word when
the CPU's cores are already busy, the seeds of the process's generators, and moving a batch there."""

from __future__ import annotations

import os
import random

import numpy as np
import torch

from infra.cli import ConfigError


def mps_available() -> bool:
    """Whether torch reports Apple's Metal (MPS) backend usable on this machine."""
    backend = getattr(torch.backends, "mps", None)
    return bool(backend is not None and backend.is_available())


def resolve_device(name: str) -> torch.device:
    """``--device`` → torch.device; ConfigError otherwise. "auto" is CUDA when a GPU is visible,
    else the CPU: it never picks mps, which is only taken when asked for (``--device mps``)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"unknown --device {name!r}: use auto, cpu, cuda, cuda:N or mps") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {name} asked for CUDA, but no GPU is visible: use --device {available()}")
    if device.type == "mps" and not mps_available():
        raise ConfigError(f"--device {name} asked for Apple's MPS, but torch reports it unavailable here: use "
                          f"--device {available()}")
    if device.type not in ("cpu", "cuda", "mps"):
        raise ConfigError(f"unsupported --device {name!r}: use auto, cpu, cuda, cuda:N or mps")
    return device


def available() -> str:
    """The --device values that work here, for the errors: "cpu", "cpu or cuda", "cpu or mps"."""
    return " or ".join(["cpu", *(["cuda"] if torch.cuda.is_available() else []),
                        *(["mps"] if mps_available() else [])])


def bf16_is_fast(device: torch.device) -> bool:
    """Whether bf16 autocast speeds the update up on ``device`` (the ``--amp`` default): on CUDA,
    and on CPUs with bf16 matrix units (AMX or AVX512-BF16, as ``torch.cpu.get_capabilities()``
    reports). On a CPU without them bf16 is emulated and slower than float32 (docs/speed.md).
    On mps: no, untested there (``--amp`` asks for it)."""
    if device.type in ("cuda", "mps"):
        return device.type == "cuda"
    capabilities = torch.cpu.get_capabilities() if hasattr(torch.cpu, "get_capabilities") else {}
    return bool(capabilities.get("amx_bf16") or capabilities.get("avx512_bf16"))


def compile_by_default(device: torch.device) -> bool:
    """The ``--compile`` default: torch.compile on CUDA only (on the CPU it does not pay, on mps
    it is untested; ``--compile`` asks for it)."""
    return device.type == "cuda"


def replay_device(device: torch.device, on_device: bool | None) -> torch.device:
    """Where the replay lives: on the training device when ``on_device`` (``--replay-on-device``),
    in host memory when False; by default (None) on the device on CUDA, in host memory elsewhere
    (on the CPU the two are the same; on mps the replay stays in host memory)."""
    if on_device is None:
        on_device = device.type == "cuda"
    return device if on_device else torch.device("cpu")


def busy_cores_note(threads: int, device: torch.device) -> str | None:
    """A note for a CPU run at torch's default threads (one per core; ``threads`` 0 and no
    ``OMP_NUM_THREADS``) started while other work already keeps a core busy (the 1-minute load
    average): two runs side by side that way each took 2-3x as long as at one thread each. None
    otherwise."""
    cores = os.cpu_count() or 1
    if device.type != "cpu" or threads or os.environ.get("OMP_NUM_THREADS") or cores < 2:
        return None
    load = os.getloadavg()[0]
    if load < 1.0:
        return None
    return (f"note: the CPU is already busy (load {load:.1f} on {cores} cores) and this run takes a thread per "
            f"core; for runs side by side give each OMP_NUM_THREADS=1 (or --threads <cores / runs>): two runs "
            f"at the default each took 2-3x as long (docs/speed.md)")


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def to_device(data: dict, device: torch.device) -> dict:
    """numpy or torch arrays → tensors on the device (images stay uint8)."""
    return {key: torch.as_tensor(value).to(device, non_blocking=True) for key, value in data.items()}
