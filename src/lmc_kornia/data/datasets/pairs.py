"""SuperGlue-style pairs files as training pairs: ``prepare source=pairs``.

The file format and its reader are :mod:`lmc_kornia.twoview.io`. Labels: +1 when the mean
point-to-epipolar-line distance under the true pose is below ``label_threshold_px`` pixels,
else −1.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from lmc_kornia.data.datasets.sources import putative_record, single
from lmc_kornia.twoview.geometry import epipolar_labels
from lmc_kornia.twoview.io import PairEntry, read_gray, read_pairs_file


class PairsFileSource:
    """``prepare source=pairs``: the pairs of a pairs file, labelled by their true poses.

    Args:
        pairs_file: the file; image_dir: the folder its names are relative to (default: its folder).
        label_threshold_px: epipolar label threshold.
    """

    name = "pairs"
    normalization = "intrinsics"

    def __init__(
        self, pairs_file: str, image_dir: str | None = None, label_threshold_px: float = 5.0
    ) -> None:
        if not pairs_file:
            raise ValueError("source=pairs needs pairs_file=<SuperGlue-style pairs file> (and image_dir)")
        self.pairs_file, self.image_dir = str(pairs_file), image_dir
        self.label_threshold_px = float(label_threshold_px)

    def settings(self) -> dict[str, Any]:
        # the image folder decides what a pair name means: another folder is another cache
        root = Path(self.image_dir) if self.image_dir else Path(self.pairs_file).parent
        return {"label_threshold_px": self.label_threshold_px, "image_dir": str(root.resolve())}

    def jobs(self) -> Iterator[dict[str, Any]]:
        entries = read_pairs_file(self.pairs_file, self.image_dir)
        # every image checked up front: a missing one stopped the run mid-way, hours in
        missing = sorted({str(p) for e in entries for p in (e.image0, e.image1) if not Path(p).is_file()})
        if missing:
            raise FileNotFoundError(
                f"{self.pairs_file}: {len(missing)} image(s) of its pairs not found, e.g. {missing[:3]}"
            )
        for e in entries:
            yield {"names": [e.name], "entry": e}

    def compute(self, job: dict[str, Any], features: dict[str, Any]) -> list:
        e: PairEntry = job["entry"]
        data = putative_record(read_gray(e.image0), read_gray(e.image1), features)
        data["labels"] = epipolar_labels(data["pixels"], e.K0, e.K1, e.R, e.t, self.label_threshold_px)
        data.update(K0=e.K0, K1=e.K1, R=e.R, t=e.t, image0=str(e.image0), image1=str(e.image1))
        return single(e.name, data)
