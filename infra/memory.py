r"""Memory: what can still be allocated, the check that the replay fits before a run starts (the
replay fills lazily, so an OOM would come hours later), and the glibc allocator setting that
keeps freed buffers."""

from __future__ import annotations

import os

import torch

from infra.cli import ConfigError
from infra.replay_files import PersistentReplay


def available_memory(device) -> int | None:
    """Bytes that can still be allocated on ``device``: free GPU memory on CUDA; on the CPU,
    MemAvailable of /proc/meminfo (else free pages from os.sysconf); None when unknown."""
    device = torch.device(device)
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def keep_freed_memory() -> bool:
    r"""Ask glibc to keep freed memory for reuse instead of returning it to the kernel.

    One update allocates and frees gigabytes of activations. By default glibc serves blocks
    above a threshold (at most 32 MiB) with mmap and unmaps them on free, so every update
    page-faults the same buffers in again, and trimming the heap does the same to the rest.
    With mmap off (M_MMAP_MAX = 0) and no trimming (M_TRIM_THRESHOLD at its maximum) the freed
    buffers are reused by the next update. On the 2-core CPU of docs/speed.md this
    took the 12M fp32 update from 6.8–8.8 s to 5.4–6.7 s; the price is that the process keeps
    its peak memory until it exits. On by default on CPU (``--no-keep-freed-memory`` or ``--no-fast`` turn it off);
    a no-op where libc is not glibc. Returns whether the setting was applied.
    """
    import ctypes
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_max = -1, -4  # from glibc's malloc.h
    return bool(mallopt(m_mmap_max, 0)) and bool(mallopt(m_trim_threshold, 2**31 - 1))


def check_replay_memory(cfg, spec: dict, device: torch.device) -> None:
    """Stop now if the full replay cannot fit (it fills lazily, so the OOM would come hours later)."""
    per_step = PersistentReplay.bytes_per_step(spec)
    needed, free = cfg.replay_capacity // cfg.envs * cfg.envs * per_step, available_memory(device)
    if free is not None and needed > free:
        raise ConfigError(
            f"the replay needs {needed / 2**30:.1f} GiB ({cfg.replay_capacity:,} transitions × {per_step:,} bytes) "
            f"but {free / 2**30:.1f} GiB is available on {device}: lower --replay-capacity to at most "
            f"{free // per_step:,} (or use --obs state, a smaller --image-size or --size)")
