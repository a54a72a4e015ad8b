"""A SuperGlue-layout pairs file of the pairs of a ``prepare source=scenes`` cache, so that the
image-based evaluation (which detects keypoints with orientations and scales, as AdaLAM needs) runs
on exactly the cached validation pairs.

Usage::

    python benchmarks/cache_pairs_file.py outputs/prepared/v3_val_internet.h5 outputs/st_pauls_pairs.txt
    python -m lmc_kornia.evaluate pairs_file=outputs/st_pauls_pairs.txt "pruners=[none,adalam]"
"""

from __future__ import annotations

import argparse
from pathlib import Path

import h5py
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache")
    ap.add_argument("out")
    args = ap.parse_args()
    lines = []
    with h5py.File(args.cache, "r") as f:
        for name in sorted(f["pairs"]):
            g = f["pairs"][name]
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = np.asarray(g["R"]), np.asarray(g["t"]).reshape(3)
            cells = [str(Path(g.attrs["image0"]).resolve()), str(Path(g.attrs["image1"]).resolve()), "0", "0"]
            cells += [
                f"{v:.10g}" for v in (*np.asarray(g["K0"]).ravel(), *np.asarray(g["K1"]).ravel(), *T.ravel())
            ]
            lines.append(" ".join(cells))
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"{len(lines)} pairs -> {args.out}")


if __name__ == "__main__":
    main()
