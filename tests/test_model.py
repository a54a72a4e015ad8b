"""LMCNet against the authors' reference, and its properties."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lmc_kornia import LMCNet
from lmc_kornia.graph import graph_laplacian, laplacian_eigs
from lmc_kornia.model.layers import CRLayer, LCLayer, Smoother

# Absolute 1e-4 is below the float32 noise of the reference itself: our float64 model
# differs from the float32 reference logits (|logit| up to 36) by 2.5e-4, and a 1e-7
# relative perturbation of xs moves them by 1.4e-4. We compare with atol = rtol = 1e-4.
TOL = dict(atol=1e-4, rtol=1e-4)


def _ref(reference_dir):
    d = np.load(reference_dir / "reference_io.npz")
    return {k: torch.from_numpy(v)[None] for k, v in d.items()}


@pytest.mark.parametrize(
    "name,key,params",
    [
        ("official_geom_only_random_checkpoint.pth", "logits_geom_only", 925_513),
        ("official_full_random_checkpoint.pth", "logits_full", 976_585),
    ],
)
def test_official_checkpoints_reproduce_reference_logits(reference_dir, name, key, params, device):
    ref = {k: v.to(device) for k, v in _ref(reference_dir).items()}
    net = LMCNet.from_official_checkpoint(reference_dir / name).to(device)
    assert sum(p.numel() for p in net.parameters()) == params
    assert not net.training
    feats = {}
    if net.conf["image_feats_dim"]:
        assert net.conf["image_feats_dim"] == 134 and net.conf["geom_feats_dim"] == 2
        feats = {"image_feats": ref["image_feats"], "geom_feats": ref["geom_feats"]}
    with torch.no_grad():
        given = net(ref["xs"], eigvals=ref["eig_val"], eigvecs=ref["eig_vec"], **feats)
        on_the_fly = net(ref["xs"], **feats)
    torch.testing.assert_close(given[0], ref[key][0], **TOL)
    torch.testing.assert_close(on_the_fly[0], ref[key][0], **TOL)


def test_official_loader_rejects_other_files(tmp_path, reference_dir):
    torch.save({"state_dict": {}}, tmp_path / "x.pth")
    with pytest.raises(ValueError, match="network_state_dict"):
        LMCNet.from_official_checkpoint(tmp_path / "x.pth")
    ck = torch.load(reference_dir / "official_geom_only_random_checkpoint.pth", weights_only=True)
    del ck["network_state_dict"]["lmcblock_list.0.cr0.eta"]
    with pytest.raises(ValueError, match="missing"):
        LMCNet.from_official_checkpoint(ck)


def _small_net(**kw):
    torch.manual_seed(0)
    return LMCNet(channels=16, clusters=8, num_blocks=2, k_e=8, **kw).eval()


def test_permutation_equivariance(device):
    net = _small_net().to(device)
    xs = torch.rand(1, 150, 4, dtype=torch.float64, device=device)
    net = net.double()
    perm = torch.randperm(150, device=device)
    with torch.no_grad():
        out = net(xs)
        out_p = net(xs[:, perm])
    torch.testing.assert_close(out_p, out[:, perm], atol=1e-8, rtol=1e-8)


@pytest.mark.parametrize("spectral", ["eig", "solve"])
def test_padded_batch_equals_items_alone(spectral, dtype, device):
    net = _small_net(spectral=spectral).to(device, dtype)
    sizes = [120, 60, 5]
    n = max(sizes)
    xs = torch.full((3, n, 4), float("nan"), dtype=dtype, device=device)
    mask = torch.zeros(3, n, dtype=torch.bool, device=device)
    items = []
    for i, s in enumerate(sizes):
        items.append(torch.rand(1, s, 4, dtype=dtype, device=device))
        xs[i, :s] = items[-1][0]
        mask[i, :s] = True
    with torch.no_grad():
        batched = net(xs, mask=mask)
        assert torch.isfinite(batched).all()
        assert (batched[~mask] == 0).all()
        for i, s in enumerate(sizes):
            alone = net(items[i])
            # the CG solve stops at a relative residual of 1e-8, batched or not
            tol = 1e-4 if dtype == torch.float32 else (1e-9 if spectral == "eig" else 1e-6)
            torch.testing.assert_close(batched[i, :s], alone[0], atol=tol, rtol=tol)


def test_float32_and_float64_agree(device):
    net = _small_net().to(device)
    xs = torch.rand(2, 200, 4, dtype=torch.float64, device=device)
    with torch.no_grad():
        a = net.double()(xs)
        b = net.float()(xs.float())
    torch.testing.assert_close(b.double(), a, atol=1e-3, rtol=1e-3)


def test_eta_receives_gradients_and_training_step_is_finite(device):
    net = _small_net().to(device).train()
    xs = torch.rand(2, 100, 4, device=device)
    net(xs).sum().backward()
    etas = [p for k, p in net.named_parameters() if k.endswith(".eta")]
    assert len(etas) == 4
    assert all(p.grad is not None and p.grad.abs().item() > 0 for p in etas)


@pytest.mark.parametrize("train", [True, False])
def test_biases_that_cancel_are_left_out_exactly(train, device):
    # ContextNorm's first convolution feeds an instance norm and the clustering's pooling
    # convolution a softmax over N: their biases change nothing, so they are not added (and
    # frozen). Applying them, with large random values, must give the same logits
    from lmc_kornia.model.ops import Conv1x1

    torch.manual_seed(0)
    net = LMCNet().double().train(train).to(device)
    cancelling = [m for m in net.modules() if isinstance(m, Conv1x1) and m.bias_cancels]
    assert len(cancelling) == 21  # 4 blocks x (2 ContextNorm + 2 CR-Layer filters + 1 clustering) + input
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, Conv1x1):
                m.bias.normal_(0.0, 3.0)
    assert all(not m.bias.requires_grad for m in cancelling)
    assert all(
        k in net.state_dict() for k in ("blocks.0.cn0.unit1.conv.bias", "blocks.0.cluster.down.conv.bias")
    )
    xs = torch.rand(2, 300, 4, dtype=torch.float64, device=device)
    mask = torch.ones(2, 300, dtype=torch.bool, device=device)
    mask[1, 220:] = False
    # the eigenpairs once (a solve to 1e-6 may round into another number of rounds between calls)
    eig = laplacian_eigs(xs, 32)
    eig_masked = laplacian_eigs(xs, 32, mask=mask)
    out = {}
    for applied in (False, True):
        for m in cancelling:
            m.bias_cancels = not applied
        out[applied] = [
            net(xs, eigvals=eig[0], eigvecs=eig[1]),
            net(xs, eigvals=eig_masked[0], eigvecs=eig_masked[1], mask=mask),
        ]
    for a, b in zip(out[False], out[True]):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=0)


def test_cr_and_lc_layers_gradcheck():
    torch.manual_seed(0)
    xs = torch.rand(1, 20, 4, dtype=torch.float64)
    lam, u = laplacian_eigs(xs, 6)
    lap = graph_laplacian(xs)
    cr = CRLayer(4).double().eval()
    f = torch.randn(1, 4, 20, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: cr(f, Smoother(lam, u)), (f,))
    cr_solve = lambda f: cr(f, Smoother(laplacian=lap))  # noqa: E731
    assert torch.autograd.gradcheck(cr_solve, (f,), atol=1e-5)
    eta = cr.eta
    cr.eta.data = cr.eta.data.double()
    assert torch.autograd.gradcheck(lambda e: CRLayerEta(cr, e)(f.detach(), Smoother(lam, u)), (eta,))
    lc = LCLayer(4, 3).double().eval()
    assert torch.autograd.gradcheck(lambda f: lc(f, lap.knn_idx[..., :8], lap.knn_valid[..., :8]), (f,))


class CRLayerEta:
    """A CR-Layer evaluated at a given η (to gradcheck in η)."""

    def __init__(self, layer: CRLayer, eta: torch.Tensor) -> None:
        self.layer, self.eta = layer, eta

    def __call__(self, x, smoother):
        return self.layer.filter(smoother(x, self.eta.reshape(())) - x, None)


@pytest.mark.parametrize("use_lc,use_cr", [(False, False), (False, True), (True, False)])
def test_ablations_build_and_run(use_lc, use_cr, device):
    net = _small_net(use_lc=use_lc, use_cr=use_cr).to(device)
    full = _small_net()
    with torch.no_grad():
        out = net(torch.rand(1, 50, 4, device=device))
    assert out.shape == (1, 50) and torch.isfinite(out).all()
    n_ablated = sum(p.numel() for p in net.parameters())
    n_full = sum(p.numel() for p in full.parameters())
    assert 0.5 < n_ablated / n_full < 2.0
    assert any(k.endswith(".eta") for k, _ in net.named_parameters()) == use_cr


def test_any_number_of_blocks_and_k_e(device):
    net = LMCNet(num_blocks=1, k_e=4, channels=8, clusters=4).eval().to(device)
    with torch.no_grad():
        assert net(torch.rand(1, 30, 4, device=device)).shape == (1, 30)


@pytest.mark.parametrize("n", [0, 1, 3, 8, 9])
def test_small_and_empty_inputs(n, device):
    net = _small_net().to(device)
    with torch.no_grad():
        out = net(torch.rand(2, n, 4, device=device))
    assert out.shape == (2, n) and torch.isfinite(out).all()


def test_degenerate_inputs_give_finite_logits(device):
    net = _small_net().to(device)
    same = torch.zeros(1, 40, 4, device=device)
    motion = torch.rand(1, 40, 4, device=device)
    motion[..., 2:] = motion[..., :2] + 0.3
    with torch.no_grad():
        for xs in (same, motion):
            assert torch.isfinite(net(xs)).all()


def test_bad_inputs_raise_clear_errors():
    net = _small_net()
    with pytest.raises(ValueError, match=r"xs must have shape \(B, N, 4\)"):
        net(torch.rand(10, 4))
    with pytest.raises(ValueError, match="floating"):
        net(torch.zeros(1, 10, 4, dtype=torch.int32))
    bad = torch.rand(1, 10, 4)
    bad[0, 2] = float("nan")
    with pytest.raises(ValueError, match="1 row"):
        net(bad)
    with pytest.raises(ValueError, match="do not pass image_feats"):
        net(torch.rand(1, 10, 4), image_feats=torch.rand(1, 10, 134))
    with pytest.raises(ValueError, match="eigvals/eigvecs"):
        net(torch.rand(1, 10, 4), eigvals=torch.rand(1, 8), eigvecs=torch.rand(1, 9, 8))
    with pytest.raises(ValueError, match="unknown LMCNet options"):
        LMCNet(k_eig=3)
    full = LMCNet(image_feats_dim=134, geom_feats_dim=2, channels=8, clusters=4, num_blocks=1)
    with pytest.raises(ValueError, match="image_feats must have 134 channels"):
        full(torch.rand(1, 10, 4), image_feats=torch.rand(1, 10, 100), geom_feats=torch.rand(1, 10, 2))


def test_masked_batch_norm_equals_batch_norm_on_real_rows(device):
    from lmc_kornia.model.norms import MaskedBatchNorm

    torch.manual_seed(0)
    x = torch.randn(3, 5, 40, dtype=torch.float64, device=device)
    mask = torch.rand(3, 40, device=device) > 0.3
    ours = MaskedBatchNorm(5).double().train().to(device)
    ref = torch.nn.BatchNorm1d(5).double().train().to(device)
    with torch.no_grad():
        ours.weight.uniform_()
        ref.weight.copy_(ours.weight)
    y = ours(x, mask)
    rows = x.transpose(1, 2)[mask]
    expected = ref(rows)
    torch.testing.assert_close(y.transpose(1, 2)[mask], expected)
    assert (y.transpose(1, 2)[~mask] == 0).all()
    torch.testing.assert_close(ours.running_mean, ref.running_mean)
    torch.testing.assert_close(ours.running_var, ref.running_var)


def _lc_reference(lc: LCLayer, x, idx, valid, training=False):
    """Eq. 7 as the authors compute it: conv2d MLP on every difference, masked max."""
    import torch.nn.functional as F

    f = F.conv1d(x, lc.down.weight, lc.down.bias)
    b, c, n = f.shape
    k = idx.shape[-1]
    nb = f.gather(2, idx.reshape(b, 1, n * k).expand(b, c, n * k)).reshape(b, c, n, k)
    h = F.conv2d(f.unsqueeze(-1) - nb, lc.mlp_in.weight, lc.mlp_in.bias)
    bn = lc.mlp_bn
    stats = (None, None) if training else (bn.running_mean, bn.running_var)
    h = F.batch_norm(h, *stats, bn.weight, bn.bias, training, 0.0, bn.eps)
    h = F.conv2d(F.relu(h), lc.mlp_out.weight, lc.mlp_out.bias)
    h = h.masked_fill(~valid[:, None], float("-inf")).amax(-1)
    return F.conv1d(h, lc.up.weight, lc.up.bias)


def test_lc_layer_folded_eval_path_equals_the_plain_mlp(device):
    torch.manual_seed(0)
    xs = torch.rand(2, 120, 4, dtype=torch.float64, device=device)
    lap = graph_laplacian(xs)
    lc = LCLayer(16, 8).double().to(device)
    with torch.no_grad():  # non-trivial running statistics and affine parameters
        lc.mlp_bn.running_mean.uniform_(-1, 1)
        lc.mlp_bn.running_var.uniform_(0.5, 2)
        lc.mlp_bn.weight.uniform_(-2, 2)
        lc.mlp_bn.bias.uniform_(-1, 1)
    lc.eval()
    x = torch.randn(2, 16, 120, dtype=torch.float64, device=device)
    idx, valid = lap.knn_idx, lap.knn_valid.clone()
    valid[1, :, 5:] = False  # some empty slots: left out of the max
    with torch.no_grad():
        torch.testing.assert_close(
            lc(x, idx, valid), _lc_reference(lc, x, idx, valid), atol=1e-10, rtol=1e-10
        )
        # training: batch statistics of the differences (all slots real here, as the reference)
        lc.train()
        full = lap.knn_valid
        torch.testing.assert_close(
            lc(x, idx, full), _lc_reference(lc, x, idx, full, training=True), atol=1e-10, rtol=1e-10
        )


def test_pointwise_conv_equals_conv1d(device):
    from lmc_kornia.model.ops import Conv1x1

    torch.manual_seed(0)
    ours = Conv1x1(5, 7).double().to(device)
    ref = torch.nn.Conv1d(5, 7, 1).double().to(device)
    ref.load_state_dict(ours.state_dict())
    for n in (1, 7, 2001):
        x = torch.randn(3, 5, n, dtype=torch.float64, device=device)
        torch.testing.assert_close(ours(x), ref(x), atol=1e-12, rtol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fast_instance_norm_equals_torch_instance_norm(dtype):
    import torch.nn.functional as F

    from lmc_kornia.model.norms import instance_norm_affine

    torch.manual_seed(0)
    # float32 is compared with the exact (float64) norm of the same inputs, as torch's own
    # float32 instance norm is off by up to ~2e-5 on these channels
    tol = 5e-5 if dtype == torch.float32 else 1e-12
    for b, n in ((1, 2000), (3, 7), (2, 2)):
        # channels with |mean| / std up to 1e3: the two-pass variance must not cancel
        x = torch.randn(b, 6, n, dtype=dtype) * torch.logspace(-2, 1, 6, dtype=dtype)[:, None]
        x = x + torch.tensor([10.0, 1.0, -5.0, 10.0, 100.0, 0.0], dtype=dtype)[:, None]
        w, bias = torch.rand(6, dtype=dtype), torch.randn(6, dtype=dtype)
        ref = F.instance_norm(x.double(), weight=w.double(), bias=bias.double(), eps=1e-3).to(dtype)
        with torch.no_grad():
            torch.testing.assert_close(instance_norm_affine(x, w, bias, 1e-3), ref, atol=tol, rtol=tol)
            # a transposed (non-contiguous) input, as the order-aware filter passes
            xt = x.transpose(1, 2).contiguous().transpose(1, 2)
            torch.testing.assert_close(instance_norm_affine(xt, w, bias, 1e-3), ref, atol=tol, rtol=tol)
    # with gradients required it differentiates like torch's (batch norm's statistics cannot)
    x = torch.randn(2, 4, 9, dtype=torch.float64, requires_grad=True)
    w = torch.rand(4, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, w, bias: instance_norm_affine(x, w, bias, 1e-5), (x, w, bias))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_training_norms_from_raw_moments_equal_torchs(dtype):
    import torch.nn.functional as F

    from lmc_kornia.model.norms import MaskedBatchNorm, _BatchNormTrain, instance_norm

    torch.manual_seed(0)
    tol = 5e-5 if dtype == torch.float32 else 1e-10
    # channels with |mean| / std from 0 to 1e4: above 10 the raw moments would cancel, and the
    # variance is the centred two-pass one
    for spread in (torch.ones(6), torch.logspace(-2, 1, 6)):
        x = torch.randn(3, 6, 500, dtype=torch.float64) * spread.double()[:, None]
        x = (x + torch.tensor([0.0, 1.0, -5.0, 10.0, 100.0, 0.5], dtype=torch.float64)[:, None]).to(dtype)
        x.requires_grad_()
        g = torch.randn(3, 6, 500, dtype=dtype)
        ours, ref = MaskedBatchNorm(6).to(dtype).train(), torch.nn.BatchNorm1d(6).double().train()
        with torch.no_grad():
            ours.weight.uniform_()
            ref.weight.copy_(ours.weight)
        y = ours(x)
        (dx,) = torch.autograd.grad(y, x, g)
        x64 = x.detach().double().requires_grad_()
        y64 = ref(x64)
        (dx64,) = torch.autograd.grad(y64, x64, g.double())
        torch.testing.assert_close(y.double(), y64, atol=tol, rtol=tol)
        torch.testing.assert_close(dx.double(), dx64, atol=tol, rtol=tol)
        torch.testing.assert_close(ours.running_mean.double(), ref.running_mean, atol=tol, rtol=tol)
        torch.testing.assert_close(ours.running_var.double(), ref.running_var, atol=tol, rtol=tol)
        assert int(ours.num_batches_tracked) == 1
        y = instance_norm(x, None, 1e-3)
        (dx,) = torch.autograd.grad(y, x, g)
        y64 = F.instance_norm(x64, eps=1e-3)
        (dx64,) = torch.autograd.grad(y64, x64, g.double())
        torch.testing.assert_close(y.double(), y64, atol=tol, rtol=tol)
        torch.testing.assert_close(dx.double(), dx64, atol=tol, rtol=tol)
    x = torch.randn(2, 4, 9, dtype=torch.float64, requires_grad=True)
    w = torch.rand(4, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, w, b: _BatchNormTrain.apply(x, w, b, 1e-5)[0], (x, w, bias))
    assert torch.autograd.gradcheck(lambda x: instance_norm(x, None, 1e-3), (x,))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_instance_then_batch_norm_equals_the_composition(dtype):
    # BN(IN(x)) in training mode from one set of statistics: output, gradients of x, γ and β,
    # and the running statistics equal torch's composed instance_norm + BatchNorm1d (float64
    # reference), also for rows far from zero mean (the centred variance); gradchecked
    import torch.nn.functional as F

    from lmc_kornia.model.layers import NormActConv
    from lmc_kornia.model.norms import MaskedBatchNorm, _InstanceBatchNormTrain, instance_batch_norm

    torch.manual_seed(0)
    tol = 5e-5 if dtype == torch.float32 else 1e-10
    for offset in (0.0, 5.0):  # |mean| / std up to ~1e2 with the offset: the centred variance
        x = (
            torch.randn(3, 6, 500, dtype=torch.float64)
            * torch.logspace(-1, 1, 6, dtype=torch.float64)[:, None]
        )
        x = (x + offset * torch.randn(3, 6, 1, dtype=torch.float64)).to(dtype).requires_grad_()
        g = torch.randn(3, 6, 500, dtype=dtype)
        ours, ref = MaskedBatchNorm(6).to(dtype).train(), torch.nn.BatchNorm1d(6).double().train()
        with torch.no_grad():
            ours.weight.uniform_(0.5, 2.0)
            ours.bias.uniform_(-1.0, 1.0)
            ref.weight.copy_(ours.weight)
            ref.bias.copy_(ours.bias)
        for _ in range(2):  # the running statistics after two updates
            y = instance_batch_norm(x, ours, 1e-3)
            x64 = x.detach().double().requires_grad_()
            y64 = ref(F.instance_norm(x64, eps=1e-3))
        dx, dw, db = torch.autograd.grad(y, (x, ours.weight, ours.bias), g)
        dx64, dw64, db64 = torch.autograd.grad(y64, (x64, ref.weight, ref.bias), g.double())
        for a, b in ((y, y64), (dx, dx64), (dw, dw64), (db, db64)):
            torch.testing.assert_close(a.double(), b, atol=tol, rtol=tol)
        torch.testing.assert_close(ours.running_mean.double(), ref.running_mean, atol=tol, rtol=tol)
        torch.testing.assert_close(ours.running_var.double(), ref.running_var, atol=tol, rtol=tol)
        assert int(ours.num_batches_tracked) == 2
    x = torch.randn(2, 4, 9, dtype=torch.float64, requires_grad=True)
    w = torch.rand(4, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda x, w, b: _InstanceBatchNormTrain.apply(x, w, b, 1e-3, 1e-5)[0], (x, w, bias)
    )
    # the network's unit takes the fused path in training, and gives the composed unit's numbers
    unit = NormActConv(4, 3, 1e-3).double().train()
    calls = []
    fn = _InstanceBatchNormTrain.apply

    def spy(*args):
        calls.append(1)
        return fn(*args)

    _InstanceBatchNormTrain.apply = spy
    try:
        out = unit(x, None)
    finally:
        _InstanceBatchNormTrain.apply = fn
    assert calls == [1]
    composed = unit.conv(
        F.relu(F.batch_norm(F.instance_norm(x, eps=1e-3), None, None, unit.bn.weight, unit.bn.bias, True))
    )
    torch.testing.assert_close(out, composed, atol=1e-12, rtol=0)


def test_fused_masked_instance_then_batch_norm_equals_the_composition():
    # the padded-batch version: statistics over real rows only (an item with none included),
    # padding rows 0, the same output, gradients and running statistics as the masked instance
    # norm and batch norm composed, and gradchecked
    from lmc_kornia.model.norms import (
        MaskedBatchNorm,
        _MaskedInstanceBatchNorm,
        instance_batch_norm,
        instance_norm,
    )

    torch.manual_seed(0)
    x = torch.randn(4, 5, 60, dtype=torch.float64) * 2 + torch.randn(4, 5, 1, dtype=torch.float64)
    x.requires_grad_()
    mask = torch.ones(4, 60, dtype=torch.bool)
    mask[1, 35:] = False
    mask[2] = False  # an item without real rows
    mask[3, 1::2] = False
    g = torch.randn(4, 5, 60, dtype=torch.float64)
    ours, ref = MaskedBatchNorm(5).double().train(), MaskedBatchNorm(5).double().train()
    with torch.no_grad():
        ours.weight.uniform_(0.5, 2.0)
        ours.bias.uniform_(-1.0, 1.0)
        ref.load_state_dict(ours.state_dict())
    for _ in range(2):
        y = instance_batch_norm(x, ours, 1e-3, mask)
        y_ref = ref(instance_norm(x, mask, 1e-3), mask)
    torch.testing.assert_close(y, y_ref, atol=1e-12, rtol=0)
    assert (y[~mask[:, None, :].expand_as(y)] == 0).all()
    grads = torch.autograd.grad(y, (x, ours.weight, ours.bias), g)
    grads_ref = torch.autograd.grad(y_ref, (x, ref.weight, ref.bias), g)
    for a, b in zip(grads, grads_ref):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    torch.testing.assert_close(ours.running_mean, ref.running_mean, atol=1e-14, rtol=0)
    torch.testing.assert_close(ours.running_var, ref.running_var, atol=1e-14, rtol=0)
    w = mask[:, None, :].double()
    xs = x[:, :, :12].detach().requires_grad_()
    gamma = torch.rand(5, dtype=torch.float64, requires_grad=True)
    beta = torch.randn(5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda t, a, b: _MaskedInstanceBatchNorm.apply(t, w[:, :, :12], a, b, 1e-3, 1e-5)[0],
        (xs, gamma, beta),
    )


def _masked_norm_reference(x, w, eps, dims):
    """The masked norm as plain autograd ops (what the fused functions replace)."""
    cnt = w.sum(dims, keepdim=True).clamp_min(1.0)
    mean = (x * w).sum(dims, keepdim=True) / cnt
    var = (((x - mean) * w) ** 2).sum(dims, keepdim=True) / cnt
    return (x - mean) * torch.rsqrt(var + eps) * w


def test_fused_masked_norms_equal_the_plain_formula_and_gradcheck():
    from lmc_kornia.model.norms import MaskedBatchNorm, _MaskedBatchNorm, _MaskedInstanceNorm

    torch.manual_seed(0)
    x = torch.randn(3, 4, 11, dtype=torch.float64, requires_grad=True)
    mask = torch.rand(3, 11) > 0.3
    mask[2] = False  # an item without real rows
    w = mask[:, None, :].double()
    torch.testing.assert_close(_MaskedInstanceNorm.apply(x, w, 1e-3), _masked_norm_reference(x, w, 1e-3, -1))
    assert torch.autograd.gradcheck(lambda t: _MaskedInstanceNorm.apply(t, w, 1e-3), (x,))
    gamma = torch.rand(4, dtype=torch.float64, requires_grad=True)
    beta = torch.randn(4, dtype=torch.float64, requires_grad=True)
    ref = _masked_norm_reference(x, w, 1e-5, (0, 2)) * gamma[:, None] + beta[:, None] * w
    torch.testing.assert_close(_MaskedBatchNorm.apply(x, w, gamma, beta, 1e-5)[0], ref)
    assert torch.autograd.gradcheck(
        lambda t, g, b: _MaskedBatchNorm.apply(t, w, g, b, 1e-5)[0], (x, gamma, beta)
    )
    bn = MaskedBatchNorm(4).double().train()
    bn(x, mask).sum().backward()
    assert bn.weight.grad is not None and torch.isfinite(bn.running_var).all()
