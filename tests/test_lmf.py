"""Laplacian Motion Fitting (Algorithm 1) as a pruner on its own."""

from __future__ import annotations

import pytest
import torch
from torchmetrics.functional.classification import binary_auroc

from lmc_kornia import LaplacianMotionFitting, laplacian_motion_fitting
from lmc_kornia.graph import laplacian_eigs, spectral_smooth
from tests.helpers import coherent_motion


@pytest.mark.parametrize("spectral", ["eig", "solve"])
def test_lmf_separates_inliers_at_half_outliers(spectral, device):
    xs, labels = coherent_motion(1500, 0.5, seed=1)
    xs, labels = xs.to(device), labels.to(device)
    out = laplacian_motion_fitting(xs, spectral=spectral)
    auroc = binary_auroc(-out["score"][0], labels[0].long())
    assert auroc > 0.9, auroc
    inl = out["inliers"][0]
    precision = (inl & labels[0]).sum() / inl.sum()
    assert precision > 0.8


def test_residual_is_smoothed_motion_minus_motion():
    xs, _ = coherent_motion(600, 0.3)
    out = laplacian_motion_fitting(xs, k_e=64, eta=5.0)
    lam, u = laplacian_eigs(xs.double(), 64)
    m = (xs[..., 2:] - xs[..., :2]).double()
    expected = spectral_smooth(m, lam, u, 5.0) - m
    torch.testing.assert_close(out["score"], out["residual"].norm(dim=-1))
    # the default solve (float32, relative residual 1e-4) is close; precise=True is the network's
    torch.testing.assert_close(out["residual"].double(), expected, atol=1e-4, rtol=0)
    precise = laplacian_motion_fitting(xs, k_e=64, eta=5.0, precise=True)
    torch.testing.assert_close(precise["residual"].double(), expected, atol=1e-6, rtol=0)
    assert (precise["inliers"] == out["inliers"]).float().mean() > 0.999


def test_paper_setting_matches_dense_eigenpairs():
    # Algorithm 1 as the paper runs it (k_e = 128, 2000 matches): the default float32 solve at
    # 1e-4 keeps the residuals of LMF on dense float64 eigenpairs to well below the threshold
    xs, _ = coherent_motion(2000, 0.5, seed=3)
    out = laplacian_motion_fitting(xs)
    ref = laplacian_motion_fitting(xs.double(), eig_method="dense", precise=True)
    torch.testing.assert_close(out["score"].double(), ref["score"], atol=1e-4, rtol=0)
    assert (out["inliers"] == ref["inliers"]).float().mean() > 0.9995


def test_module_equals_function_and_padding():
    xs, _ = coherent_motion(300, 0.3)
    mod = LaplacianMotionFitting(k_e=32)
    pad = torch.cat([xs, torch.zeros(1, 50, 4)], 1)
    mask = torch.ones(1, 350, dtype=torch.bool)
    mask[0, 300:] = False
    a = mod(xs)
    b = laplacian_motion_fitting(pad, k_e=32, mask=mask)
    torch.testing.assert_close(b["score"][0, :300], a["score"][0], atol=1e-5, rtol=0)
    assert not b["inliers"][0, 300:].any()


def test_empty_and_bad_input():
    out = laplacian_motion_fitting(torch.zeros(1, 0, 4))
    assert out["residual"].shape == (1, 0, 2) and out["inliers"].dtype == torch.bool
    with pytest.raises(ValueError, match="spectral"):
        laplacian_motion_fitting(torch.rand(1, 5, 4), spectral="fft")
