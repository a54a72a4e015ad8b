"""Balanced BCE and the geometric loss (Section 3.5)."""

from __future__ import annotations

import math

import torch

from lmc_kornia.data import sample_pair
from lmc_kornia.training.losses import balanced_bce, geometric_loss, geometric_loss_from_weights
from lmc_kornia.twoview.epipolar import symmetric_epipolar_distance, weighted_eight_point


def test_balanced_bce_against_hand_computed_value():
    logits = torch.tensor([[2.0, -1.0, 0.5, 0.0]])
    labels = torch.tensor([[True, False, True, False]])
    pos = (math.log(1 + math.exp(-2.0)) + math.log(1 + math.exp(-0.5))) / 2
    neg = (math.log(1 + math.exp(-1.0)) + math.log(2.0)) / 2
    torch.testing.assert_close(balanced_bce(logits, labels), torch.tensor(0.5 * pos + 0.5 * neg))


def test_balanced_bce_ignores_zero_labels_and_padding():
    logits = torch.tensor([[2.0, -1.0, 9.0, 4.0]])
    labels = torch.tensor([[1.0, -1.0, 0.0, -1.0]])
    mask = torch.tensor([[True, True, True, False]])
    expected = 0.5 * math.log(1 + math.exp(-2.0)) + 0.5 * math.log(1 + math.exp(-1.0))
    torch.testing.assert_close(balanced_bce(logits, labels, mask), torch.tensor(expected))


def _pair(seed=0):
    it = sample_pair(seed)
    xs = torch.from_numpy(it["xs"])[None].double()
    lab = torch.from_numpy(it["labels"])[None]
    virt = torch.from_numpy(it["virtual"])[None].double()
    r, t = torch.from_numpy(it["R"]).double(), torch.from_numpy(it["t"]).double()
    tx = torch.tensor([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]], dtype=torch.float64)
    return xs, lab, virt, (tx @ r)[None]


def test_virtual_correspondences_lie_on_true_epipolar_geometry():
    _, _, virt, e = _pair()
    assert virt.shape == (1, 400, 4)
    assert symmetric_epipolar_distance(virt[..., :2], virt[..., 2:], e).max() < 1e-10


def test_eight_point_recovers_essential_from_true_inliers():
    xs, lab, _, e = _pair(1)
    est, ok = weighted_eight_point(xs[..., :2], xs[..., 2:], (lab > 0).double())
    assert ok.all()
    cos = (est.flatten() @ e.flatten()).abs() / e.norm()
    assert cos > 0.99  # up to the pixel noise of the inliers


def test_geometric_loss_is_near_zero_at_ground_truth_weights(device):
    xs, lab, virt, _ = (t.to(device) for t in _pair(2))
    gt_loss, ok = geometric_loss_from_weights(xs, (lab > 0).double(), virt)
    uniform_loss, _ = geometric_loss_from_weights(xs, torch.ones_like(lab).double(), virt)
    assert ok.all()
    assert gt_loss < 1e-3 and uniform_loss > 10 * gt_loss


def test_geometric_loss_gradcheck_float64():
    torch.manual_seed(0)
    xs, lab, virt, _ = _pair(3)
    xs, lab = xs[:, :40], lab[:, :40]
    logits = (lab * 2.0 + 0.1 * torch.randn(1, 40, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda z: geometric_loss(z, xs, virt), (logits,))


def test_geometric_loss_is_finite_on_degenerate_input():
    xs, _, virt, _ = _pair(4)
    cases = [
        torch.full((1, xs.shape[1]), -5.0, dtype=torch.float64),  # all weights zero
        torch.cat([torch.full((1, 5), 5.0), torch.full((1, xs.shape[1] - 5), -5.0)], 1).double(),  # 5 points
    ]
    for logits in cases:
        logits.requires_grad_(True)
        loss = geometric_loss(logits, xs, virt)
        loss.backward()
        assert torch.isfinite(loss) and torch.isfinite(logits.grad).all()
    same = torch.zeros(1, 30, 4, dtype=torch.float64)  # all points identical
    z = torch.ones(1, 30, dtype=torch.float64, requires_grad=True)
    loss = geometric_loss(z, same, virt)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(z.grad).all()
