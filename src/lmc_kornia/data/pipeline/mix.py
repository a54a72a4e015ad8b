"""Training inputs at every inlier ratio: which putatives of a prepared pair a sample keeps.

A model trained on raw putatives drops good matches from clean inputs and the other way round, so
:class:`InlierMix` draws one regime per sample from the cache's cues and labels: ``raw``,
``ratio`` (a threshold in ``ratio_range``), ``mutual``, ``mutual_ratio`` and ``clean`` (a learned
matcher's output, simulated: inliers and the best-ratio outliers, an inlier share in ``clean_range``).
A learned matcher's pair (LightGlue's matches with their ``match_scores``, prepared at a low filter
threshold) always takes the regime ``lightglue``: the matches LightGlue keeps at a filter threshold
drawn in ``lightglue_range`` (its default 0.1 for validation: ``lightglue_range=[0.1, 0.1]``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

MODES = ("raw", "ratio", "mutual", "mutual_ratio", "clean")


@dataclass
class InlierMix:
    """Weights of the input regimes and their parameters (see the module docstring)."""

    raw: float = 0.3
    ratio: float = 0.25
    mutual: float = 0.15
    mutual_ratio: float = 0.1
    clean: float = 0.2
    ratio_range: tuple[float, float] = (0.6, 0.95)
    clean_range: tuple[float, float] = (0.5, 0.98)
    lightglue_range: tuple[float, float] = (0.01, 0.5)
    min_matches: int = 16

    def __post_init__(self) -> None:
        weights = self.weights()
        if (weights < 0).any() or weights.sum() <= 0:
            raise ValueError(
                f"inlier mix weights must be >= 0 and not all 0, got {dict(zip(MODES, weights))}"
            )
        for name in ("ratio_range", "clean_range", "lightglue_range"):
            lo, hi = getattr(self, name)
            threshold = name == "lightglue_range"  # a filter threshold: 0 keeps every match, 1 none
            if not ((0 <= lo <= hi < 1) if threshold else (0 < lo <= hi <= 1)):
                rule = "0 <= lo <= hi < 1" if threshold else "0 < lo <= hi <= 1"
                raise ValueError(f"inlier mix {name} must be [lo, hi] with {rule}, got {[lo, hi]}")
        if self.min_matches < 1:
            raise ValueError(f"inlier mix min_matches must be >= 1, got {self.min_matches}")

    @classmethod
    def from_dict(cls, conf: dict | None) -> InlierMix | None:
        """An :class:`InlierMix` from plain options (None: no mix)."""
        if conf is None:
            return None
        known = {f.name for f in fields(cls)}
        unknown = set(conf) - known
        if unknown:
            raise ValueError(f"unknown inlier mix options {sorted(unknown)}; known: {sorted(known)}")
        return cls(**{k: tuple(v) if isinstance(v, list | tuple) else v for k, v in conf.items()})

    def weights(self) -> np.ndarray:
        return np.array([self.raw, self.ratio, self.mutual, self.mutual_ratio, self.clean], dtype=np.float64)

    def select(
        self,
        rng: np.random.Generator,
        labels: np.ndarray,
        ratio: np.ndarray | None,
        mutual: np.ndarray | None,
        match_scores: np.ndarray | None = None,
    ) -> tuple[np.ndarray, str]:
        """Indices of the kept putatives (sorted) and the regime drawn.

        Args:
            labels: (n,) in {+1, −1, 0}; ratio: (n,) Lowe ratios; mutual: (n,) mutual flags
                (regimes needing a missing cue are not drawn); match_scores: (n,) a learned
                matcher's confidences (the pair then takes the regime ``lightglue``).
        """
        n = len(labels)
        if match_scores is not None:
            keep = np.asarray(match_scores) > rng.uniform(*self.lightglue_range)
            if keep.sum() < min(self.min_matches, n):
                return np.arange(n), "lightglue"
            return np.flatnonzero(keep), "lightglue"
        w = self.weights()
        if ratio is None:
            w[[1, 3, 4]] = 0.0
        if mutual is None:
            w[[2, 3]] = 0.0
        if w.sum() <= 0:
            return np.arange(n), "raw"
        mode = MODES[int(rng.choice(len(MODES), p=w / w.sum()))]
        keep = np.ones(n, bool)
        if mode in ("ratio", "mutual_ratio"):
            assert ratio is not None
            keep &= ratio < rng.uniform(*self.ratio_range)
        if mode in ("mutual", "mutual_ratio"):
            assert mutual is not None
            keep &= np.asarray(mutual) > 0
        if mode == "clean":
            assert ratio is not None
            inl, out = np.flatnonzero(labels > 0), np.flatnonzero(labels < 0)
            share = rng.uniform(*self.clean_range)
            n_out = min(len(out), int(round(len(inl) * (1 - share) / share)))
            keep = np.zeros(n, bool)
            keep[inl] = True
            keep[out[np.argsort(ratio[out], kind="stable")[:n_out]]] = True
            keep |= labels == 0
        if keep.sum() < min(self.min_matches, n):
            return np.arange(n), "raw"
        return np.flatnonzero(keep), mode
