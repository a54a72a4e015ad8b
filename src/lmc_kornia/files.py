"""Files written for a user are never half-written: a temporary name in the same folder, renamed.

Every file the project writes for a user (checkpoints, the refiner, caches and their merges,
evaluation reports, hloc outputs, figures) goes through :func:`atomic_path`: the data is written
to a hidden temporary file beside the target, flushed to disk (``fsync``) and renamed over the
target in one step (``os.replace``, atomic on POSIX and Windows), and the folder's entry is
flushed too. A kill (SIGKILL, SIGTERM, a crash) or an error at any moment leaves either the
previous file or the new one, never a mixture; a full disk fails the write and keeps the
previous file. Written here because neither the standard library nor a dependency offers it.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

#: the temporary files' prefix; leftovers of a killed process are removed by the next write
TMP_PREFIX = ".lmc-tmp-"


def fsync_dir(folder: str | os.PathLike) -> None:
    """Flush a folder's entries (a rename into it) to disk, where the platform allows it."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # e.g. Windows: folders cannot be opened
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def replace_durably(tmp: str | os.PathLike, path: str | os.PathLike) -> None:
    """``os.replace(tmp, path)`` with ``tmp``'s data, then the rename, flushed to disk.

    Without the first ``fsync`` a crash soon after the rename can leave ``path`` empty on some
    file systems (ext4's delayed allocation): the previous good file would be lost.
    """
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(Path(path).parent)


def temporary_name(path: str | os.PathLike) -> Path:
    """The temporary file beside ``path`` that :func:`atomic_path` writes (same folder, same suffix)."""
    path = Path(path)
    return path.with_name(f"{TMP_PREFIX}{os.getpid()}-{path.name}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s new content to; renamed over ``path`` on success.

    On any exception (``KeyboardInterrupt`` and SIGTERM-raised ones included) the temporary
    file is removed and ``path`` is left as it was. The folder must exist.

    Example:
        >>> import json, tempfile
        >>> out = Path(tempfile.mkdtemp()) / "results.json"
        >>> with atomic_path(out) as tmp:
        ...     _ = tmp.write_text(json.dumps({"f1": 0.9}))
        >>> json.loads(out.read_text())
        {'f1': 0.9}
    """
    path = Path(path)
    tmp = temporary_name(path)
    tmp.unlink(missing_ok=True)
    _remove_leftovers(path)
    try:
        yield tmp
        replace_durably(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _remove_leftovers(path: Path) -> None:
    """Delete the temporary files of ``path`` that killed processes left (their pid is gone)."""
    for old in path.parent.glob(f"{TMP_PREFIX}*-{path.name}"):
        pid = old.name[len(TMP_PREFIX) :].split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            old.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # e.g. another user's process
        return True
    return True


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (:func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
