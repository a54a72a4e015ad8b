"""Mixed-precision training (``trainer.precision=bf16-mixed``) and the fused optimizer.

Under ``torch.autocast`` the network's GEMMs run in bfloat16 while the graph, the eigenpairs
(MKL's sparse CSR products have no bfloat16 kernel: this used to crash), the spectral
smoothing, the LC-Layer differences, the losses and validation stay in full precision.
"""

from __future__ import annotations

import functools

import lightning as L
import pytest
import torch

from lmc_kornia.data import SyntheticDataModule
from lmc_kornia.model import LMCNet
from lmc_kornia.model.layers import Smoother
from lmc_kornia.model.ops import autocast_enabled, full_precision, widen
from lmc_kornia.training.module import LMCLightningModule, _fused_if_supported
from tests.helpers import quiet_trainer

bf16 = functools.partial(torch.autocast, "cpu", dtype=torch.bfloat16)


def _batch(b=3, n=260, pad=40):
    g = torch.Generator().manual_seed(0)
    xs = torch.rand(b, n, 4, generator=g)
    mask = torch.ones(b, n, dtype=torch.bool)
    mask[1, n - pad :] = False
    return xs, mask


@pytest.mark.parametrize("padded", [False, True])
def test_training_forward_and_backward_under_bf16_autocast(padded):
    torch.manual_seed(0)
    net = LMCNet(channels=32, clusters=16, num_blocks=2).train()
    xs, mask = _batch()
    m = mask if padded else None
    ref = net(xs, mask=m).detach()
    with bf16():
        out = net(xs, mask=m)
    assert out.dtype == torch.float32  # logits in full precision for the losses
    out.square().mean().backward()
    assert torch.isfinite(out).all()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)
    if padded:
        assert (out[~mask] == 0).all()
    # bfloat16 GEMMs move the logits a little, not the decisions' ordering
    corr = torch.corrcoef(torch.stack([out.detach().flatten(), ref.flatten()]))[0, 1]
    assert corr > 0.97, float(corr)


def test_lmf_under_autocast_is_lmf():
    from lmc_kornia.lmf import laplacian_motion_fitting

    xs, mask = _batch(2, 300, 50)
    ref = laplacian_motion_fitting(xs, mask=mask)
    with bf16():
        got = laplacian_motion_fitting(xs, mask=mask)
    assert torch.equal(got["inliers"], ref["inliers"]) and torch.equal(got["score"], ref["score"])


def test_smoothing_runs_in_float32_under_autocast():
    torch.manual_seed(0)
    n, k = 200, 16
    u, _ = torch.linalg.qr(torch.randn(1, n, k))
    lam = torch.rand(1, k).sort(1).values
    smoother = Smoother(lam, u)
    f = torch.randn(1, 8, n)
    eta = torch.tensor(10.0)
    ref = smoother.residual(f, eta)
    with bf16():
        assert autocast_enabled(f.device)
        got = smoother.residual(f.bfloat16(), eta)
        with full_precision(f.device):
            assert not autocast_enabled(f.device)
    assert got.dtype == torch.float32
    # only the input's rounding to bfloat16, none of the product's
    assert torch.allclose(got, smoother.residual(widen(f.bfloat16()), eta), atol=1e-6)
    assert (got - ref).abs().max() < 0.05 * ref.abs().max()


def test_validation_scores_the_same_under_bf16_mixed_and_float32():
    torch.manual_seed(0)
    dm = SyntheticDataModule(batch_size=2, val_size=4, n_range=(120, 200))
    module = LMCLightningModule(model=dict(channels=16, clusters=8, num_blocks=1, k_e=16), threshold=0.5)
    scores = []
    for precision in ("32-true", "bf16-mixed"):
        trainer = L.Trainer(
            accelerator="cpu", precision=precision, logger=False, enable_progress_bar=False, max_steps=1
        )
        scores.append(trainer.validate(module, datamodule=dm, verbose=False)[0])
    assert scores[0].keys() == scores[1].keys()
    for key, value in scores[0].items():
        assert scores[1][key] == pytest.approx(value, abs=1e-6), key


def test_bf16_mixed_training_steps_are_finite():
    L.seed_everything(0)
    dm = SyntheticDataModule(batch_size=2, val_size=2, n_range=(120, 200))
    module = LMCLightningModule(
        model=dict(channels=16, clusters=8, num_blocks=1, k_e=16), geom_loss_start=0, threshold=0.5
    )
    trainer = quiet_trainer(6, 6, precision="bf16-mixed", limit_val_batches=1)
    trainer.fit(module, datamodule=dm)
    logged = trainer.callback_metrics
    assert torch.isfinite(logged["train/loss"]) and torch.isfinite(logged["val/loss_geom"])
    assert all(torch.isfinite(p).all() for p in module.parameters())


def test_adam_is_fused_where_torch_has_the_kernel_and_steps_like_the_default():
    torch.manual_seed(0)
    a, b = LMCNet(channels=16, clusters=8, num_blocks=1), LMCNet(channels=16, clusters=8, num_blocks=1)
    b.load_state_dict(a.state_dict())
    fused = _fused_if_supported(functools.partial(torch.optim.Adam, lr=1e-3), list(a.parameters()))
    plain = torch.optim.Adam(b.parameters(), lr=1e-3)
    try:
        torch.optim.Adam([torch.zeros(1, requires_grad=True)], fused=True)
        has_kernel = True
    except RuntimeError:
        has_kernel = False
    assert bool(fused.defaults["fused"]) is has_kernel
    # the same gradients in both (through the network, gradients of parameters that an
    # instance norm cancels are rounding noise whose sign Adam would amplify to ±lr)
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        for pa, pb in zip(a.parameters(), b.parameters()):
            pa.grad = torch.randn(pa.shape, generator=g)
            pb.grad = pa.grad.clone()
        fused.step()
        plain.step()
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.allclose(pa, pb, rtol=1e-5, atol=1e-6)
    # a state saved by the plain optimizer (an older checkpoint) resumes in the fused one
    fused.load_state_dict(plain.state_dict())
    fused.step()


def test_an_optimizer_that_names_its_implementation_is_left_as_given():
    params = [torch.zeros(3, requires_grad=True)]
    opt = _fused_if_supported(functools.partial(torch.optim.Adam, lr=1e-3, foreach=False), params)
    assert not opt.defaults["fused"] and opt.defaults["foreach"] is False
    sgd = _fused_if_supported(functools.partial(torch.optim.SGD, lr=0.1), params)
    assert isinstance(sgd, torch.optim.SGD)
