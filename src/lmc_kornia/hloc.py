"""hloc's file formats, and filtering its matches with LMCNet (``python -m lmc_kornia.hloc_filter``).

hloc (Hierarchical-Localization) keeps local features in ``features.h5``: one group per image
name (``/`` in a name makes nested groups) with ``keypoints`` (N, 2) pixels, ``descriptors``
(D, N), ``scores`` (N,) and ``image_size`` (2,) as **(W, H)**; and matches in ``matches.h5``: one
group per pair, named ``names_to_pair(name0, name1) = name0' + "/" + name1'`` with ``/`` in the
names replaced by ``-`` (older files: ``_`` as the separator; either order), holding ``matches0``
(N0,) (index into image 1's keypoints, ``-1`` = unmatched) and ``matching_scores0`` (N0,).

:func:`filter_matches` copies ``matches.h5`` and, for every pair of a pairs list, sets
``matches0`` to ``-1`` and ``matching_scores0`` to 0 where LMCNet rejects the match; everything
else stays as it was. It sits between hloc's matching and its triangulation or localisation.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

try:
    import h5py
except ModuleNotFoundError as err:  # not a core dependency
    raise ModuleNotFoundError(
        'lmc_kornia.hloc reads HDF5 files with h5py: pip install "lmc_kornia[hloc]"'
    ) from err

from lmc_kornia.files import atomic_path
from lmc_kornia.model.side import descriptor_cues
from lmc_kornia.refiner import LMCRefiner
from lmc_kornia.runtime import resolve_device

#: what made an hloc matches.h5 (:func:`filter_matches`)
MATCHERS = ("auto", "nn", "learned")


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's key of a pair in ``matches.h5``."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def find_pair(f: h5py.File, name0: str, name1: str) -> tuple[str, bool] | None:
    """The key of a pair in ``f`` and whether it is stored reversed (image 1 first), or None."""
    for sep in ("/", "_"):
        for key, reverse in (
            (names_to_pair(name0, name1, sep), False),
            (names_to_pair(name1, name0, sep), True),
        ):
            if key in f:
                return key, reverse
    return None


def read_pairs(path: str | Path) -> list[tuple[str, str]]:
    """An hloc pairs list: one ``name0 name1`` a line."""
    pairs = []
    for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 2:
            raise ValueError(f"{path}:{lineno}: expected 'name0 name1', got {line!r}")
        pairs.append((parts[0], parts[1]))
    return pairs


def read_cameras(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per-image intrinsics: hloc's query lists with intrinsics, ``name MODEL W H params...``
    (COLMAP camera models). Returns ``name -> (K (3, 3), distortion coefficients)``."""
    from lmc_kornia.data.datasets.colmap import Camera

    out = {}
    for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        p = line.split()
        if len(p) < 5:
            raise ValueError(f"{path}:{lineno}: expected 'name MODEL W H params...', got {line!r}")
        try:
            out[p[0]] = Camera(p[1], int(p[2]), int(p[3]), np.array(p[4:], dtype=np.float64)).pinhole()
        except (ValueError, IndexError) as err:
            raise ValueError(f"{path}:{lineno}: {err}") from err
    return out


def _undistort(xy: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    if not len(dist) or not len(xy):
        return xy
    import cv2

    return cv2.undistortPoints(xy.reshape(-1, 1, 2).astype(np.float64), K, dist, P=K).reshape(-1, 2)


def filter_matches(
    features: str | Path,
    matches: str | Path,
    pairs: str | Path,
    output: str | Path,
    refiner: LMCRefiner,
    cameras: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
    pseudo_focal: float = 1.0,
    batch_size: int = 8,
    device: str | torch.device | None = None,
    matcher: str = "auto",
) -> dict[str, int]:
    """Write ``output``: ``matches`` with LMCNet's rejections as ``-1`` for the listed pairs.

    Args:
        features, matches, pairs: hloc's ``features.h5``, ``matches.h5`` and pairs list.
        refiner: a weight without LMCNet-F features (``pose-v3``, ``pose-v2``: hloc's features
            carry no SIFT orientations or scales).
        cameras: per-image ``(K, distortion)`` (:func:`read_cameras`); without them a
            ``K^{-1}`` weight gets a plausible K (focal ``pseudo_focal`` x the long side).
        batch_size: pairs scored in one batched call of the refiner (the same verdicts as one by
            one; fewer, larger calls are faster per pair).
        device: where the refiner runs (``None``: CUDA when available, else the CPU); the
            refiner is moved there and put in eval mode.
        matcher: what made ``matches.h5``, for a weight that reads side information
            (``pose-v3``): ``"nn"`` (hloc's NN-ratio / NN-mutual: the Lowe ratio and mutual flag
            come from the descriptors, the mutual pre-filter applies), ``"learned"`` (SuperGlue,
            LightGlue: ``matching_scores0`` are the matcher's confidences, given as
            ``match_scores``; a learned matcher's matches are not pre-filtered) or ``"auto"``
            (per pair: learned when more than 0.5 % of its matches are not their keypoint's
            descriptor nearest neighbour, by L2 distance nor by dot product, which NN matching
            never gives).

    Returns:
        ``{"pairs", "missing", "kept", "rejected", "repeated", "learned"}`` counts
        (``repeated``: a pair listed again, either order, filtered once; ``learned``: pairs
        scored as a learned matcher's).

    Raises:
        FileNotFoundError: an input or the output's folder missing; ValueError: ``output`` is
        one of the inputs, or a pair's data is not hloc's layout (the pair and key named).
        ``output`` is written only when every pair is done (a temporary file renamed).
    """
    if refiner.net.conf.get("image_feats_dim"):
        raise ValueError(
            "hloc_filter takes no LMCNet-F weight (pose-sift-*: hloc's features have no SIFT "
            "orientations/scales); use pose-v3 or pose-v2"
        )
    output = Path(output)
    for name, path in (("features", features), ("matches", matches), ("pairs", pairs)):
        if not Path(path).is_file():
            raise FileNotFoundError(f"hloc {name} file not found: {path}")
        if Path(path).resolve() == output.resolve():
            raise ValueError(f"output must be a new file, not the input {name} file {path}")
    if not output.parent.is_dir():
        raise FileNotFoundError(f"the output's folder does not exist: {output.parent}")
    if matcher not in MATCHERS:
        raise ValueError(f"matcher must be one of {MATCHERS} (what made matches.h5), got {matcher!r}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be an int >= 1 (pairs per refiner call), got {batch_size!r}")
    refiner = refiner.to(resolve_device(device)).eval()
    pair_list = read_pairs(pairs)
    counts = {"pairs": 0, "missing": 0, "kept": 0, "rejected": 0, "repeated": 0, "learned": 0}
    done: set[str] = set()
    # filtered in a copy, renamed over output at the end: an error or a kill leaves no
    # unfiltered or half-filtered file under the output's name (a previous output stays)
    with atomic_path(output) as tmp:
        shutil.copyfile(matches, tmp)
        with h5py.File(features, "r") as ff, h5py.File(tmp, "r+") as fm:
            batch: list[_Pair] = []
            for n0, n1 in pair_list:
                found = find_pair(fm, n0, n1)
                if found is None:
                    counts["missing"] += 1
                    continue
                key, reverse = found
                if key in done:  # "a b" and "b a" (retrieval lists): one stored pair, filtered once
                    counts["repeated"] += 1
                    continue
                done.add(key)
                a, b = (n1, n0) if reverse else (n0, n1)  # stored orientation: matches0 indexes a's keypoints
                with _named(f"{n0} {n1}"):
                    item = _read_pair(
                        fm[key], ff, a, b, f"{n0} {n1}", refiner, cameras, pseudo_focal, matcher
                    )
                counts["pairs"] += 1
                if item is not None:
                    counts["learned"] += "match_scores" in item.data
                    if batch and set(item.data) != set(batch[0].data):  # one batch, one set of inputs
                        _filter_batch(batch, refiner, counts)
                        batch = []
                    batch.append(item)
                if len(batch) == batch_size:
                    _filter_batch(batch, refiner, counts)
                    batch = []
            if batch:
                _filter_batch(batch, refiner, counts)
    return counts


class _named:
    """Prefixes a ValueError raised inside with the pair (unless the message names it already)."""

    def __init__(self, pair: str) -> None:
        self.pair = pair

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind: Any, err: Any, tb: Any) -> bool:
        if isinstance(err, ValueError) and self.pair not in str(err):
            raise ValueError(f"pair {self.pair}: {err}") from err
        return False


def _read(group: h5py.Group, key: str, where: str) -> np.ndarray:
    if key not in group:
        raise ValueError(f"{where}: no {key!r} dataset (hloc's layout: {sorted(group)})")
    return np.asarray(group[key])


class _Pair:
    """One stored pair's inputs to the refiner, and where its verdicts go."""

    def __init__(
        self, name: str, grp: h5py.Group, m: np.ndarray, scores: np.ndarray, valid: np.ndarray, data: dict
    ) -> None:
        self.name, self.grp, self.m, self.scores, self.valid, self.data = name, grp, m, scores, valid, data


def _read_pair(
    grp: h5py.Group,
    ff: h5py.File,
    a: str,
    b: str,
    pair: str,
    refiner: LMCRefiner,
    cameras: dict[str, tuple[np.ndarray, np.ndarray]] | None,
    pseudo_focal: float,
    matcher: str = "auto",
) -> _Pair | None:
    """The refiner's inputs of one stored pair (checked), or None when it has no match."""
    for n in (a, b):
        if n not in ff:
            raise ValueError(f"features: no features of image {n!r} (pair {pair})")
    m = _read(grp, "matches0", f"matches of pair {pair}").astype(np.int64)
    k0_all = _read(ff[a], "keypoints", f"features of {a!r}").astype(np.float64)
    k1_all = _read(ff[b], "keypoints", f"features of {b!r}").astype(np.float64)
    if m.ndim != 1 or len(m) != len(k0_all) or m.max(initial=-1) >= len(k1_all) or m.min(initial=0) < -1:
        raise ValueError(
            f"matches of pair {pair}: matches0 must be ({len(k0_all)},) indices into {b!r}'s "
            f"{len(k1_all)} keypoints or -1, got shape {m.shape} in [{m.min(initial=0)}, {m.max(initial=0)}]"
        )
    valid = np.flatnonzero(m >= 0)
    if len(valid) == 0:
        return None
    scores = _read(grp, "matching_scores0", f"matches of pair {pair}").astype(np.float64).copy()
    side = _side_inputs(refiner, ff[a], ff[b], valid, m[valid], scores[valid], pair, matcher)
    data = _inputs(refiner, k0_all[valid], k1_all[m[valid]], ff[a], ff[b], a, b, cameras, pseudo_focal, side)
    return _Pair(pair, grp, m, scores, valid, data)


def _filter_batch(batch: list[_Pair], refiner: LMCRefiner, counts: dict[str, int]) -> None:
    """Score the pairs of ``batch`` in one refiner call; set each one's rejected matches to -1
    (score 0) in place. A refiner error is raised again naming the pair that caused it."""
    try:
        inliers = _batch_inliers(batch, refiner)
    except ValueError:
        for p in batch:  # find the culprit: the same error, for one pair, named
            with _named(p.name):
                _batch_inliers([p], refiner)
        raise
    sizes = [len(p.valid) for p in batch]
    for p, kept in zip(batch, np.split(inliers, np.cumsum(sizes)[:-1]), strict=True):
        p.m[p.valid[~kept]] = -1
        p.scores[p.valid[~kept]] = 0.0
        p.grp["matches0"][...] = p.m.astype(p.grp["matches0"].dtype)
        p.grp["matching_scores0"][...] = p.scores.astype(p.grp["matching_scores0"].dtype)
        counts["kept"] += int(kept.sum())
        counts["rejected"] += int((~kept).sum())


def _batch_inliers(batch: list[_Pair], refiner: LMCRefiner) -> np.ndarray:
    """The refiner's verdicts on the matches of every pair of ``batch``, concatenated."""
    dev = next(refiner.parameters()).device
    data: dict[str, Any] = {}
    for key in batch[0].data:
        parts = [p.data[key] for p in batch]
        if key in ("K0", "K1", "hw0", "hw1"):
            data[key] = torch.stack([torch.as_tensor(v, dtype=torch.float64) for v in parts]).to(dev)
        else:
            data[key] = torch.cat(parts).to(dev)
    sizes = [len(p.valid) for p in batch]
    data["batch_indexes"] = torch.repeat_interleave(torch.arange(len(batch)), torch.tensor(sizes)).to(dev)
    with torch.no_grad():
        return refiner(data)["inliers"].cpu().numpy()


def _side_inputs(
    refiner: LMCRefiner,
    f0: h5py.Group,
    f1: h5py.Group,
    i0: np.ndarray,
    i1: np.ndarray,
    scores: np.ndarray,
    pair: str,
    matcher: str = "auto",
) -> dict[str, torch.Tensor]:
    """The side information a weight reads: Lowe ratio and mutual flag from hloc's descriptors
    ``(D, N)``, and for a learned matcher (``matcher``, see :func:`filter_matches`) its
    ``matching_scores0`` as ``match_scores`` (a weight without that channel is not pre-filtered)."""
    side = refiner.net.conf.get("side_info") or []
    if not side:
        return {}
    out: dict[str, torch.Tensor] = {}
    learned = matcher == "learned"
    if "ratio" in side and "descriptors" in f0 and "descriptors" in f1:
        d0 = torch.from_numpy(np.asarray(f0["descriptors"], dtype=np.float32).T)
        d1 = torch.from_numpy(np.asarray(f1["descriptors"], dtype=np.float32).T)
        idx = torch.from_numpy(np.stack([i0, i1], 1))
        dm = torch.cdist(d0, d1)
        if matcher == "auto":  # NN matching gives each keypoint its nearest neighbour (L2 or dot product)
            rows, cols = idx.unbind(1)
            not_l2 = dm[rows].argmin(1) != cols  # the dot products only of those (none for NN matches)
            far = (d0[rows[not_l2]] @ d1.T).argmax(1) != cols[not_l2]
            learned = bool(far.sum() > 0.005 * len(cols))
        out["ratio"], out["mutual"] = descriptor_cues(d0, d1, idx, dm)
    if learned or (not out and "match_scores" in side):
        out["match_scores"] = torch.from_numpy(np.clip(scores, 0.0, 1.0)).float()
    if not any(k in side for k in out):
        raise ValueError(
            f"features of pair {pair}: this weight needs the descriptors for its side information"
        )
    return out


def _inputs(
    refiner: LMCRefiner,
    k0: np.ndarray,
    k1: np.ndarray,
    f0: h5py.Group,
    f1: h5py.Group,
    a: str,
    b: str,
    cameras: dict[str, tuple[np.ndarray, np.ndarray]] | None,
    pseudo_focal: float,
    side: dict[str, torch.Tensor] | None = None,
) -> dict[str, Any]:
    """The refiner's dict of the matches ``(k0[i], k1[i])`` of images ``a``, ``b`` (one pair)."""
    hw = [
        _read(g, "image_size", f"features of {n!r}").astype(np.float64)[::-1] for g, n in ((f0, a), (f1, b))
    ]
    data: dict[str, Any] = {}
    if refiner.normalization == "intrinsics":
        if cameras is not None:
            for n in (a, b):
                if n not in cameras:
                    raise ValueError(f"cameras: no intrinsics of image {n!r}")
            (K0, d0), (K1, d1) = cameras[a], cameras[b]
            k0, k1 = _undistort(k0, K0, d0), _undistort(k1, K1, d1)
        else:
            from lmc_kornia.twoview.geometry import centred_intrinsics

            K0, K1 = centred_intrinsics(hw[0], pseudo_focal), centred_intrinsics(hw[1], pseudo_focal)
        data.update(K0=K0, K1=K1)
    else:
        data.update(hw0=hw[0], hw1=hw[1])
    data.update(
        keypoints0=torch.from_numpy(k0).float(), keypoints1=torch.from_numpy(k1).float(), **(side or {})
    )
    return data
