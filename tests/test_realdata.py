"""Real images from ../shared/data through kornia matchers and the refiner (realdata marker)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import kornia.feature as KF
import numpy as np
import pytest
import torch

from lmc_kornia import LMCRefiner

pytestmark = pytest.mark.realdata
ROOT = Path(__file__).resolve().parents[1]


def _pair(data_dir: Path, long_side: int):
    folder = data_dir / "nerf_fox_a"
    line = (folder / "pairs_with_gt.txt").read_text().splitlines()[0].split()
    ims, ks = [], []
    vals = np.array(line[4:], dtype=np.float64)
    for name, k in ((line[0], vals[:9].reshape(3, 3)), (line[1], vals[9:18].reshape(3, 3))):
        im = cv2.imread(str(folder / name), cv2.IMREAD_GRAYSCALE)
        s = long_side / max(im.shape)
        im = cv2.resize(im, (round(im.shape[1] * s), round(im.shape[0] * s)), interpolation=cv2.INTER_AREA)
        k = k.copy()
        k[:2] *= s
        ims.append(torch.from_numpy(im).float()[None, None] / 255.0)
        ks.append(torch.from_numpy(k).float()[None])
    return ims, ks


def _check(out, data):
    for key in data:
        assert out[key] is data[key]
    nc = data["keypoints0"].shape[0]
    assert out["inlier_probs"].shape == (nc,) and out["inliers"].shape == (nc,)
    assert torch.isfinite(out["inlier_logits"]).all()


def test_kornia_sift_descriptor_matcher_output_through_refiner(data_dir):
    (im0, im1), (k0, k1) = _pair(data_dir, 480)
    matcher = KF.LocalFeatureMatcher(KF.SIFTFeature(num_features=500), KF.DescriptorMatcher("nn")).eval()
    with torch.no_grad():
        data = matcher({"image0": im0, "image1": im1})
    assert data["keypoints0"].shape[0] > 50 and "lafs0" in data
    data = {**data, "K0": k0, "K1": k1}
    with torch.no_grad():
        out = LMCRefiner(channels=32, clusters=16, num_blocks=1)(data)
    _check(out, data)


def test_kornia_loftr_flat_output_through_refiner(data_dir):
    (im0, im1), (k0, k1) = _pair(data_dir, 320)
    with torch.no_grad():
        data = KF.LoFTR(pretrained=None).eval()({"image0": im0, "image1": im1})
    assert {"keypoints0", "keypoints1", "confidence", "batch_indexes"} <= set(data)
    data = {**data, "K0": k0, "K1": k1}
    with torch.no_grad():
        out = LMCRefiner(channels=32, clusters=16, num_blocks=1)(data)
    _check(out, data)
    assert out["confidence"] is data["confidence"]


@pytest.mark.parametrize("matcher", ["sift", "loftr", "lightglue"])
def test_example_script_runs(data_dir, tmp_path, matcher):
    png = tmp_path / f"{matcher}.png"
    res = subprocess.run(
        [
            sys.executable,
            str(ROOT / "examples" / "refine_matches.py"),
            "--data",
            str(data_dir),
            "--matcher",
            matcher,
            "--long-side",
            "480",
            "--out",
            str(png),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert "LMCRefiner kept" in res.stdout and png.is_file()
