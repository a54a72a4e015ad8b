"""Synthetic two-view data and padded batching."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lmc_kornia.data import SyntheticConfig, SyntheticDataModule, pad_collate, sample_pair
from lmc_kornia.twoview.epipolar import symmetric_epipolar_distance


def _essential(it):
    r, t = it["R"].astype(np.float64), it["t"].astype(np.float64)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return torch.from_numpy(tx @ r)[None]


def test_static_pairs_are_deterministic_and_labels_exact():
    a, b = sample_pair(7), sample_pair(7)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    cfg = SyntheticConfig()
    assert cfg.n_range[0] <= len(a["xs"]) <= cfg.n_range[1]
    lab = a["labels"]
    ratio = (lab < 0).mean()
    assert cfg.outlier_ratio[0] - 0.02 <= ratio <= cfg.outlier_ratio[1] + 0.02
    xs = torch.from_numpy(a["xs"]).double()[None]
    d = symmetric_epipolar_distance(xs[..., :2], xs[..., 2:], _essential(a))[0].numpy()
    f = float(a["K0"][0, 0])
    # inliers lie on the epipolar geometry up to the pixel noise (< 1.5 px, 3 sigma)
    assert np.sqrt(np.median(d[lab > 0])) * f < 3.0
    assert np.sqrt(np.median(d[lab < 0])) * f > 20.0
    np.testing.assert_allclose(np.linalg.norm(a["t"]), 1.0, rtol=1e-5)
    np.testing.assert_allclose(a["R"] @ a["R"].T, np.eye(3), atol=1e-5)


def test_structured_outliers_come_from_one_patch():
    cfg = SyntheticConfig(structured_fraction=1.0, outlier_ratio=(0.5, 0.5))
    it = sample_pair(3, cfg)
    rand = sample_pair(3, SyntheticConfig(structured_fraction=0.0, outlier_ratio=(0.5, 0.5)))
    # a repeated pattern: the wrong matches start in one patch of image 0 (radius 120 px)
    start = it["pixels"][it["labels"] < 0, :2]
    rstart = rand["pixels"][rand["labels"] < 0, :2]
    # (as many as the patch has keypoints; the rest stay random pairs)
    centre = np.median(start, axis=0)
    near = np.linalg.norm(start - centre, axis=1) < 130
    rnear = np.linalg.norm(rstart - np.median(rstart, axis=0), axis=1) < 130
    assert near.mean() > 0.3 and near.mean() > 2 * rnear.mean()


def test_dynamic_mode_labels():
    it = sample_pair(5, SyntheticConfig(mode="dynamic"))
    assert set(np.unique(it["labels"])) <= {-1.0, 0.0, 1.0}
    assert (it["labels"] > 0).any() and (it["labels"] < 0).any() and (it["labels"] == 0).any()
    assert np.abs(it["xs"]).max() <= 1.0 + 1e-6
    assert "R" not in it


def test_simulated_features_layout():
    it = sample_pair(2, SyntheticConfig(features=True))
    n = len(it["xs"])
    assert it["image_feats"].shape == (n, 134) and it["geom_feats"].shape == (n, 2)
    assert np.abs(it["image_feats"][:, :6]).max() <= 5.0
    assert np.abs(it["geom_feats"][:, 0]).max() <= np.pi + 1e-6


def test_pad_collate_keeps_every_row():
    items = [sample_pair(i, SyntheticConfig(n_range=(100, 400))) for i in range(3)]
    batch = pad_collate(items)
    n = max(len(it["xs"]) for it in items)
    assert batch["xs"].shape == (3, n, 4)
    for i, it in enumerate(items):
        k = len(it["xs"])
        assert batch["mask"][i].sum() == k
        torch.testing.assert_close(batch["xs"][i, :k], torch.from_numpy(it["xs"]))
        assert (batch["labels"][i, k:] == 0).all()
    assert batch["has_pose"].all() and batch["virtual"].shape == (3, 400, 4)
    with_eig = pad_collate(items, eig={"k_e": 8})
    assert with_eig["eigvecs"].shape == (3, n, 8)


def test_training_pairs_without_virtual_matches_are_otherwise_the_same():
    # the generator draws nothing for the virtual matches: switching them off changes no pair
    with_v, without = (
        SyntheticDataModule(batch_size=3, n_range=(80, 120), train_virtual=v) for v in (True, False)
    )
    a, b = next(iter(with_v.train_dataloader())), next(iter(without.train_dataloader()))
    assert a["virtual"].shape == (3, 400, 4) and "virtual" not in b
    assert a.keys() - {"virtual"} == b.keys()
    for key in b:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    # validation pairs keep them (the validation's geometric loss)
    assert next(iter(without.val_dataloader()))["virtual"].shape[1] == 400
    assert "virtual" not in sample_pair(5, SyntheticConfig(virtual=False))


def test_datamodule_streams_and_rejects_unknown_options():
    dm = SyntheticDataModule(batch_size=2, val_size=3, n_range=(50, 80))
    val = list(dm.val_dataloader())
    again = list(dm.val_dataloader())
    assert len(val) == 2
    torch.testing.assert_close(val[0]["xs"], again[0]["xs"])
    it = iter(dm.train_dataloader())
    b1, b2 = next(it), next(it)
    assert b1["xs"].shape[0] == 2 and not torch.equal(b1["xs"][0, :10], b2["xs"][0, :10])
    assert dm.normalization == "intrinsics"
    assert SyntheticDataModule(mode="dynamic").normalization == "image"
    with pytest.raises(ValueError, match="unknown synthetic data options"):
        SyntheticDataModule(n_points=5)
    with pytest.raises(ValueError, match="mode"):
        SyntheticDataModule(mode="moving")
