"""The HDF5 cache of prepared pairs (``python -m lmc_kornia.prepare``): one group per pair, written
under a temporary name and renamed when complete (layout and guarantees: data/README.md).
"""

from __future__ import annotations

import errno
import json
import shutil
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from lmc_kornia.files import atomic_path

SCHEMA_VERSION = 1
_TMP = ".partial"
#: sources of caches written before the normalisation was stored, whose coordinates are image-normalised
IMAGE_NORMALIZED = ("detrac", "warps_dynamic", "davis")


def _json(value: Any) -> Any:
    """``value`` as JSON would give it back (tuples become lists), for comparisons."""
    return json.loads(json.dumps(value, sort_keys=True, default=str))


class LazyFile:
    """A dataset over the HDF5 file ``path`` whose handle (:attr:`file`) is opened on first read in
    each process: pickled (to a DataLoader worker) without it, since h5py handles do not cross
    processes. :meth:`_open` opens a prepared cache (:func:`read_cache`); others override it."""

    path: Path
    _file: Any = None

    def _open(self) -> h5py.File:
        return read_cache(self.path)

    @property
    def file(self) -> h5py.File:
        if self._file is None:
            self._file = self._open()
        return self._file

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_file": None}


def read_cache(path: str | Path) -> h5py.File:
    """Open a cache read-only; FileNotFoundError or ValueError (unreadable, another schema) name it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"prepared cache not found: {path} (run python -m lmc_kornia.prepare)")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        if is_lock_error(err):
            raise ValueError(
                f"{path}: another process has this cache open for writing (HDF5's file lock; a "
                "prepare still running?): wait for it to finish, then read the cache"
            ) from err
        raise ValueError(
            f"{path}: not a readable HDF5 cache ({err}); a run killed while writing can leave it so: "
            "move it away and prepare it again"
        ) from err
    try:
        check_schema(f, path)
    except ValueError:
        f.close()
        raise
    return f


def is_lock_error(err: OSError) -> bool:
    """Whether h5py's ``OSError`` is HDF5's file lock held by another process ("unable to lock
    file, errno = 11"), not a damaged file (whose messages can hold "sblock")."""
    return "unable to lock file" in str(err).lower() or getattr(err, "errno", None) == 11


def check_schema(f: h5py.File, path: Path) -> None:
    """Raise unless ``f`` is a cache of this :data:`SCHEMA_VERSION`."""
    version = int(f.attrs.get("schema_version", -1))
    if version != SCHEMA_VERSION:
        raise ValueError(
            f"{path}: cache schema_version {version}, this lmc_kornia reads {SCHEMA_VERSION}; "
            "prepare it again into a new file"
        )


def cache_normalization(f: h5py.File) -> str:
    """``"intrinsics"`` or ``"image"``: how the cache's pixel coordinates are normalised."""
    norm = f.attrs.get("normalization")
    if norm is not None:
        return str(norm)
    return "image" if f.attrs.get("source") in IMAGE_NORMALIZED else "intrinsics"


def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new)):
            out += _differences(old.get(k), new.get(k), f"{prefix}{k}.")
        return out
    return [] if old == new else [f"{prefix.rstrip('.')}: {old!r} in the cache, {new!r} now"]


def open_cache(
    path: str | Path,
    source: str,
    settings: dict[str, Any] | None = None,
    normalization: str | None = None,
) -> h5py.File:
    """Open (or create) a cache for appending; partial groups are dropped. An existing cache with
    another schema, ``source`` or ``settings`` raises ValueError naming each difference."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    want = _json(settings) if settings is not None else None
    if path.exists():
        with read_cache(path) as existing:  # checked read-only first: a mismatching cache is never touched
            if existing.attrs.get("source") != source:
                raise ValueError(
                    f"{path}: cache holds source {existing.attrs.get('source')!r}, not {source!r}; "
                    "use another output file"
                )
            stored = existing.attrs.get("settings")
            if want is not None and stored is not None:
                diff = _differences(json.loads(stored), want)
                if diff:
                    raise ValueError(
                        f"{path}: the cache was prepared with other settings ({'; '.join(diff)}); "
                        "use another output file, or delete this one to prepare it again"
                    )
    f = h5py.File(path, "a")
    if "schema_version" not in f.attrs:
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["source"] = source
    if normalization is not None and "normalization" not in f.attrs:
        f.attrs["normalization"] = normalization
    if want is not None and "settings" not in f.attrs:
        f.attrs["settings"] = json.dumps(want, sort_keys=True)
    for group in ("pairs", "rejected"):
        drop_partial(f.require_group(group))
    return f


def write_group(
    parent: h5py.Group,
    name: str,
    arrays: dict[str, Any],
    attrs: dict[str, str] | None = None,
    dtype: Any = None,
) -> None:
    """Write one group atomically (a ``.partial`` name, renamed when complete, flushed): the one write
    path of every HDF5 cache; ``dtype``: of the stored arrays (None: as they are)."""
    check_free_space(Path(parent.file.filename), arrays)
    tmp = parent.create_group(name + _TMP)
    for key, value in arrays.items():
        arr = np.asarray(value, dtype=dtype)
        chunks = (min(len(arr), 1024),) + arr.shape[1:] if arr.ndim >= 2 and len(arr) > 0 else None
        tmp.create_dataset(key, data=arr, chunks=chunks)
    for key, value in (attrs or {}).items():
        tmp.attrs[key] = str(value)
    parent.move(name + _TMP, name)
    parent.file.flush()


#: free space kept beyond a group's size: HDF5's metadata and the file's close need some
HEADROOM_BYTES = 8 << 20


class DiskFullError(OSError):
    """Too little free disk space to write the next group; the file holds every group before it."""


def check_free_space(path: Path, arrays: dict[str, Any]) -> None:
    """Raise :class:`DiskFullError` unless ``path``'s disk has room for ``arrays``: HDF5 hit by a full
    disk mid-write can segfault, so the write is refused before it starts."""
    need = sum(np.asarray(v).nbytes for v in arrays.values()) + HEADROOM_BYTES
    free = shutil.disk_usage(path.parent).free
    if free < need:
        raise DiskFullError(
            errno.ENOSPC,
            f"{path}: the disk is (nearly) full ({free / 2**20:.1f} MiB free, the next entry needs about "
            f"{need / 2**20:.1f} MiB); every entry written so far is kept: free some space and run the "
            "same command again to resume",
        )


def drop_partial(group: h5py.Group) -> int:
    """Delete the groups an interrupted write left (``.partial``); returns how many."""
    stale = [n for n in group if n.endswith(_TMP)]
    for name in stale:
        del group[name]
    return len(stale)


def done_names(f: h5py.File) -> set[str]:
    """Pairs a cache has decided: written or rejected."""
    return set(f["pairs"]) | set(f.get("rejected", ()))


def write_pair(f: h5py.File, name: str, data: dict[str, Any], attrs: dict[str, str] | None = None) -> None:
    """Write one pair atomically, arrays as float32, ``attrs`` as group attributes."""
    write_group(f["pairs"], name, data, attrs, dtype=np.float32)


def write_rejected(f: h5py.File, name: str, reason: str) -> None:
    """Record that the source did not keep pair ``name`` (and why)."""
    write_group(f.require_group("rejected"), name, {}, {"reason": reason})


def merge_caches(inputs: list[str | Path], output: str | Path) -> dict[str, int]:
    """Merge caches (e.g. the shards of one ``prepare`` run) into ``output``.

    Inputs must share schema, source, normalisation and settings, and a pair in two of them the
    same data. Written to a temporary file renamed over ``output``: a kill leaves it as it was.

    Returns:
        ``{"pairs": ..., "rejected": ...}`` counts added to ``output``.
    """
    from lmc_kornia.data.pipeline.jobs import sigterm_raises

    if not inputs:
        raise ValueError("merge needs at least one input cache")
    output = Path(output)
    if any(Path(p).resolve() == output.resolve() for p in inputs):
        raise ValueError(f"merge: the output {output} is one of the inputs; choose another output file")
    heads, shards = [], []
    for p in inputs:
        with read_cache(p) as f:
            heads.append((str(f.attrs["source"]), cache_normalization(f), f.attrs.get("settings")))
            shards.append(f.attrs.get("shard"))
    _check_shards(inputs, shards)
    if len(set(heads)) != 1:
        first = heads[0]
        raise ValueError(
            f"caches to merge differ from {inputs[0]} in source, normalisation or settings: "
            + "; ".join(
                _head_difference(p, first, h) for p, h in zip(inputs, heads, strict=True) if h != first
            )
        )
    source, norm, settings = heads[0]
    output.parent.mkdir(parents=True, exist_ok=True)
    added = {"pairs": 0, "rejected": 0}
    with sigterm_raises(), atomic_path(output) as tmp:
        if output.exists():
            read_cache(output).close()  # unreadable: refused before anything is copied
            shutil.copyfile(output, tmp)
        with open_cache(tmp, source, json.loads(settings) if settings else None, norm) as out:
            for p in inputs:
                with read_cache(p) as f:
                    for group in ("pairs", "rejected"):
                        for name in f.get(group, ()):
                            if name.endswith(_TMP):
                                continue
                            if name in out[group]:
                                if group == "pairs" and not _same_group(f[group][name], out[group][name]):
                                    raise ValueError(
                                        f"pair {name!r} of {p} differs from the one already in {output}"
                                    )
                                continue
                            f.copy(f[group][name], out[group], name=name)
                            added[group] += 1
    return added


def _check_shards(inputs: list[str | Path], shards: list[Any]) -> None:
    """Refuse shards of ``prepare shard=i/n`` that are not the whole partition (each once)."""
    from lmc_kornia.data.pipeline.jobs import parse_shard, partition_gaps

    given = [parse_shard(s) for s in shards if s is not None]
    if not given:
        return
    counts = {n for _, n in given}
    if len(counts) != 1 or len(given) != len(shards):
        raise ValueError(
            "merge: the inputs are shards of different partitions (or shards and whole caches): "
            + ", ".join(f"{p}: {s or 'not a shard'}" for p, s in zip(inputs, shards, strict=True))
        )
    (n,) = counts
    missing, twice = partition_gaps([i for i, _ in given], n)
    if missing or twice:
        raise ValueError(
            f"merge: shards of {n}: missing {[f'{i}/{n}' for i in missing]}, given twice {twice}"
        )


def _head_difference(path: str | Path, first: tuple, head: tuple) -> str:
    """What of (source, normalisation, settings) ``path`` has other than the first input."""
    what = []
    if head[0] != first[0]:
        what.append(f"source {head[0]!r} (not {first[0]!r})")
    if head[1] != first[1]:
        what.append(f"normalisation {head[1]!r} (not {first[1]!r})")
    if head[2] != first[2]:
        diff = _differences(json.loads(first[2] or "{}"), json.loads(head[2] or "{}"))
        what.append("settings " + ", ".join(d.replace(" in the cache, ", " in the first, ") for d in diff))
    return f"{path}: {'; '.join(what)}"


def _same_group(a: h5py.Group, b: h5py.Group) -> bool:
    return set(a) == set(b) and all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in a)
