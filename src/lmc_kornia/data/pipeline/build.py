"""Running a data source into a prepared cache: the library behind ``python -m lmc_kornia.prepare``.

:func:`build_cache` computes a source's jobs not yet in the cache (``workers`` processes, the
main one writes in order), refuses a cache made with other settings, turns SIGTERM into
:class:`~lmc_kornia.data.pipeline.jobs.Terminated` so the file is closed consistently, and
``shard=(i, n)`` computes one part (joined by :func:`~lmc_kornia.data.pipeline.cache.merge_caches`).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from lmc_kornia.data.pipeline.cache import done_names, open_cache, write_pair, write_rejected
from lmc_kornia.data.pipeline.jobs import raise_if_terminated, sigterm_raises
from lmc_kornia.twoview.geometry import normalize_matches

log = logging.getLogger(__name__)

#: one job's outcome: (pair name, record or None when the pair is not kept, why not)
Outcome = tuple[str, dict[str, Any] | None, str | None]


class Source(Protocol):
    """A data source of ``prepare``: where pairs come from and how one is labelled.

    Attributes:
        name: the cache's ``source`` attribute.
        normalization: ``"intrinsics"`` (``K`` stored, coordinates ``K^{-1}``) or ``"image"``.
    """

    name: str
    normalization: str

    def settings(self) -> dict[str, Any]:
        """What decides the content of the pairs (stored in the cache)."""
        ...

    def jobs(self) -> Iterator[dict[str, Any]]:
        """Units of work, each with ``names``: the pairs it decides (picklable dicts)."""
        ...

    def compute(self, job: dict[str, Any], features: dict[str, Any]) -> list[Outcome]:
        """The pairs of one job (runs in a worker process)."""
        ...


def eigenpairs_for(
    data: dict[str, np.ndarray], eig: dict[str, Any], normalization: str
) -> dict[str, np.ndarray]:
    """``eigvals`` (k_e,), ``eigvecs`` (n, k_e) of a record's normalised coordinates (as read back)."""
    from lmc_kornia.graph import laplacian_eigs

    px = data["pixels"].astype(np.float64)
    k0, k1 = (data.get("K0"), data.get("K1")) if normalization == "intrinsics" else (None, None)
    xs = normalize_matches(px, k0, k1, data["hw0"], data["hw1"])
    if len(xs) == 0:
        return {"eigvals": np.zeros(0), "eigvecs": np.zeros((0, 0))}
    vals, vecs = laplacian_eigs(torch.from_numpy(xs).float()[None], **eig)
    return {"eigvals": vals[0].numpy(), "eigvecs": vecs[0].numpy()}


def _run_job(args: tuple[Source, dict[str, Any], dict[str, Any], dict[str, Any] | None]) -> list[Outcome]:
    source, job, features, eig = args
    out = source.compute(job, features)
    if eig:
        out = [(n, {**d, **eigenpairs_for(d, eig, source.normalization)} if d else d, w) for n, d, w in out]
    return out


def build_cache(
    source: Source,
    output: str | Path,
    features: dict[str, Any],
    workers: int = 0,
    max_pairs: int | None = None,
    cache_eigs: dict[str, Any] | None = None,
    shard: tuple[int, int] | None = None,
    progress: bool = False,
) -> dict[str, int]:
    """Compute the pairs of ``source`` missing from the cache ``output`` and write them.

    Args:
        source: a :class:`Source`; features: detector settings (``detector``, ``num_features``,
            ``contrast_threshold``, ``weights``) passed to every job.
        workers: processes computing jobs in parallel (0: the main process).
        max_pairs: only the first this many pairs of the source.
        cache_eigs: :func:`lmc_kornia.graph.laplacian_eigs` arguments: store eigenpairs too.
        shard: ``(i, n)``: only every n-th job from the i-th (see the module docstring).

    Returns:
        ``{"written", "rejected", "skipped"}``: pairs written, pairs rejected, pairs already there.

    Raises:
        Terminated: on SIGTERM (the cache is consistent; the same call resumes).
    """
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    if shard is not None and not (0 <= shard[0] < shard[1]):
        raise ValueError(f"shard must be i/n with 0 <= i < n, got {shard[0]}/{shard[1]}")
    jobs = list(source.jobs())
    if max_pairs is not None:
        kept, count = [], 0
        for job in jobs:
            if count >= max_pairs:
                break
            names = job["names"][: max_pairs - count]
            kept.append(job if len(names) == len(job["names"]) else _head(job, len(names)))
            count += len(names)
        jobs = kept
    if shard is not None:
        jobs = jobs[shard[0] :: shard[1]]
    n_pairs = sum(len(j["names"]) for j in jobs)
    if n_pairs == 0:
        raise ValueError(f"source {source.name!r} gave no pairs: nothing to prepare")
    settings = {"source": source.settings(), "features": dict(features), "cache_eigs": cache_eigs}
    written = rejected = 0
    with sigterm_raises(), open_cache(output, source.name, settings, source.normalization) as f:
        if shard is not None:  # merge_caches checks that every shard of the partition is given
            f.attrs["shard"] = f"{shard[0]}/{shard[1]}"
        done = done_names(f)
        todo = [j for j in jobs if not set(j["names"]) <= done]
        skipped = n_pairs - sum(len(set(j["names"]) - done) for j in todo)
        args = [(source, j, dict(features), cache_eigs) for j in todo]
        from tqdm import tqdm

        bar = tqdm(total=n_pairs - skipped, desc=f"prepare {source.name}", disable=not progress)
        with contextlib.ExitStack() as stack:
            if workers > 0 and len(todo) > 1:
                pool = stack.enter_context(mp.get_context("spawn").Pool(workers))
                results: Any = pool.imap(_run_job, args)
            else:
                results = map(_run_job, args)
            for outcomes in results:
                for name, data, why in outcomes:
                    if name in done:
                        continue
                    if data is None:
                        write_rejected(f, name, why or "rejected")
                        rejected += 1
                    else:
                        attrs = {k: data.pop(k) for k in list(data) if isinstance(data[k], str)}
                        write_pair(f, name, data, attrs)
                        written += 1
                    done.add(name)
                    bar.update()
                    raise_if_terminated()
        bar.close()
        raise_if_terminated()  # a SIGTERM after the last pair whose exception a finaliser swallowed
    log.info(
        "prepared %s: %d pairs written, %d rejected, %d already there", output, written, rejected, skipped
    )
    return {"written": written, "rejected": rejected, "skipped": skipped}


def _head(job: dict[str, Any], n: int) -> dict[str, Any]:
    """The first ``n`` pairs of a job (job fields that are per-pair lists are cut alike)."""
    size = len(job["names"])
    return {k: v[:n] if isinstance(v, list) and len(v) == size else v for k, v in job.items()}
