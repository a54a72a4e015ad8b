"""Process settings: glibc's malloc trimming (:func:`tune_malloc`), torch threads, the commands' device."""

from __future__ import annotations

import ctypes
import logging
import os
import sys
from typing import Any

log = logging.getLogger(__name__)

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# glibc refuses mmap thresholds above HEAP_MAX_SIZE / 2: 32 MiB on 64-bit systems
_MMAP_MAX_MIB = 32
_USER_SETTINGS = ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TOP_PAD_")


def tune_malloc(trim_threshold_mib: int = 128, mmap_threshold_mib: int = 32) -> bool:
    """Keep freed heap memory in this process instead of giving it back after every op (glibc).

    Torch has no CPU caching allocator: glibc gives freed activations back after every forward, to
    be page-faulted in again. ``mallopt`` keeps up to ``trim_threshold_mib`` (>= 1) free at the
    heap top and maps only allocations of ``mmap_threshold_mib`` (1-32) or more. Process-wide, so
    never called on import (the commands do). Returns False where it does nothing (not glibc, or
    the user's own ``GLIBC_TUNABLES``/``MALLOC_*_``); ValueError for a threshold out of range.
    """
    if trim_threshold_mib < 1:
        raise ValueError(f"trim_threshold_mib must be >= 1, got {trim_threshold_mib}")
    if not 1 <= mmap_threshold_mib <= _MMAP_MAX_MIB:
        raise ValueError(
            f"mmap_threshold_mib must be in [1, {_MMAP_MAX_MIB}] (glibc's limit), got {mmap_threshold_mib}"
        )
    if not sys.platform.startswith("linux"):
        return False
    if "glibc.malloc" in os.environ.get("GLIBC_TUNABLES", "") or any(
        os.environ.get(k) for k in _USER_SETTINGS
    ):
        log.debug("tune_malloc: the environment sets the allocator already; left as it is")
        return False
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018 (present in glibc only)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, mmap_threshold_mib << 20) == 1
    return mallopt(_M_TRIM_THRESHOLD, trim_threshold_mib << 20) == 1 and ok


def available_cpus() -> int:
    """The CPUs this process may use: its affinity mask, capped by a cgroup v2 CPU quota
    (``cpu.max``, what containers and schedulers set), at least 1."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        n = os.cpu_count() or 1
    try:
        with open("/sys/fs/cgroup/cpu.max") as f:
            quota, period = f.read().split()[:2]
        if quota != "max":
            n = min(n, max(1, int(int(quota) // int(period))))
    except (OSError, ValueError):
        pass
    return max(1, n)


def match_threads_to_cpus() -> int:
    """Lower torch's intra-op thread count to :func:`available_cpus` where it is higher.

    torch counts the machine's cores, not the CPUs a container grants; left alone where
    ``OMP_NUM_THREADS`` is set. Returns the thread count in use.
    """
    import torch

    n = available_cpus()
    if torch.get_num_threads() > n and "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(n)
        log.debug("torch threads set to %d (the CPUs available to this process)", n)
    return torch.get_num_threads()


def resolve_device(device: Any) -> Any:
    """The commands' ``device=`` (None/``"auto"``: CUDA if available, else the CPU); ValueError for an
    unknown name or CUDA where there is none."""
    import torch

    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:<i>', got {device!r}") from err
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={device!r}, but torch finds no CUDA device here (use device=cpu)")
    return dev
