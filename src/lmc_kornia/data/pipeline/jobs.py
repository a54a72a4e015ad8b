"""Long jobs that stop cleanly and split: SIGTERM as an exception, and ``shard=i/n`` partitions.

Used by :func:`~lmc_kornia.data.pipeline.build.build_cache` and
:func:`~lmc_kornia.data.pipeline.cache.merge_caches` (``prepare``) and by the evaluation's shard merge.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


class Terminated(BaseException):
    """Raised in the main thread by SIGTERM while :func:`build_cache` writes its cache.

    A ``BaseException``, as ``KeyboardInterrupt``: library code that catches ``Exception``
    must not swallow it.
    """


# set by the SIGTERM handler: checked after every pair, should the exception have been lost
# (raised inside a finaliser, e.g. of an h5py object being collected, Python only prints it)
_TERMINATED = threading.Event()


@contextlib.contextmanager
def sigterm_raises() -> Iterator[None]:
    """SIGTERM (``kill``, ``timeout``, a scheduler's preemption) raised as :class:`Terminated`.

    Python's default action on SIGTERM ends the process at once, in the middle of an HDF5 write
    if it comes during one, and an HDF5 file appended in place can then be left unreadable. As an
    exception it unwinds like Ctrl-C. A second SIGTERM during that unwinding is ignored. Only in
    the main thread (the only one that can set signal handlers).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        _TERMINATED.set()
        raise Terminated(f"terminated by signal {signum}")

    _TERMINATED.clear()
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def raise_if_terminated() -> None:
    """Raise :class:`Terminated` if a SIGTERM came (its exception may have been lost in a finaliser)."""
    if _TERMINATED.is_set():
        raise Terminated("terminated by SIGTERM")


def parse_shard(shard: str | None) -> tuple[int, int] | None:
    """``"i/n"`` → ``(i, n)``, the ``shard=`` of ``prepare`` and ``evaluate`` (None stays None).

    Raises:
        ValueError: not two integers ``i/n`` with ``0 <= i < n``.

    Example:
        >>> parse_shard("1/4")
        (1, 4)
    """
    if shard is None:
        return None
    try:
        i, n = (int(v) for v in str(shard).split("/"))
    except ValueError as err:
        raise ValueError(f"shard must be i/n (e.g. 0/4), got {shard!r}") from err
    if not 0 <= i < n:
        raise ValueError(f"shard must be i/n with 0 <= i < n, got {shard!r}")
    return i, n


def partition_gaps(indices: list[int], n: int) -> tuple[list[int], list[int]]:
    """The shards of ``0..n-1`` missing from ``indices`` and those given twice (both sorted):
    what a merge of ``shard=i/n`` runs (``prepare``'s caches, ``evaluate``'s results) checks.

    Example:
        >>> partition_gaps([0, 2, 2], 4)
        ([1, 3], [2])
    """
    missing = sorted(set(range(n)) - set(indices))
    twice = sorted({i for i in indices if indices.count(i) > 1})
    return missing, twice
