"""Process settings: glibc's malloc trimming (:func:`tune_malloc`), torch threads, the commands' device.

Torch has no caching allocator on the CPU, and glibc's trimming gives freed activations back to
the system after every forward, to be page-faulted in again; torch exposes no allocator setting,
so :func:`tune_malloc` raises glibc's threshold (the gain is measured in docs/speed.md).
"""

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

    Calls glibc's ``mallopt``: buffers below ``mmap_threshold_mib`` come from the heap (glibc's
    own upper limit for its adaptive threshold, fixed from the start), and free memory at the
    top of the heap is returned to the system only beyond ``trim_threshold_mib``. The process
    then keeps up to that much more resident memory. Affects the whole process (and processes
    forked from it later), so the package never calls it on import; ``python -m
    lmc_kornia.train|evaluate|prepare`` and ``benchmarks/bench_core.py`` do. Call it once, early,
    in a CPU inference process.

    Args:
        trim_threshold_mib: free memory kept at the top of the heap, MiB (>= 1).
        mmap_threshold_mib: allocations at least this large are mapped separately, MiB (1-32).

    Returns:
        True if applied; False where it does nothing: not Linux, no glibc (e.g. musl), or the
        user has chosen already (``GLIBC_TUNABLES`` with ``glibc.malloc``, or a ``MALLOC_*_``
        variable). With another allocator preloaded (``LD_PRELOAD``) it configures glibc's
        unused one: harmless.

    Raises:
        ValueError: a threshold out of range.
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

    torch sizes its OpenMP pool by the machine's cores, not by the CPUs a container or a job
    scheduler grants: more threads than CPUs make every parallel region wait for descheduled
    threads (docs/speed.md, "Kernels"). Only lowered, and left alone where ``OMP_NUM_THREADS`` is set
    (the user's choice). The commands call it at start. Returns the thread count in use.
    """
    import torch

    n = available_cpus()
    if torch.get_num_threads() > n and "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(n)
        log.debug("torch threads set to %d (the CPUs available to this process)", n)
    return torch.get_num_threads()


def resolve_device(device: Any) -> Any:
    """The ``device=`` of the commands as a ``torch.device``: ``None`` or ``"auto"``: CUDA when
    available, else the CPU; else ``torch.device(device)``.

    Raises:
        ValueError: an unknown device name, or CUDA asked for where there is none.
    """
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
