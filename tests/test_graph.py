"""Graph, Laplacian, eigenpairs and smoothing (Section 3.1-3.2, Proposition 1)."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from lmc_kornia.graph import (
    graph_laplacian,
    knn_graph,
    laplacian_eigenpairs,
    laplacian_eigs,
    solve_smooth,
    spectral_smooth,
)
from lmc_kornia.graph.eigensolver import _select


def _projector(u: torch.Tensor) -> torch.Tensor:
    return u @ u.transpose(-1, -2)


def test_motion_residual_matches_reference(reference_dir):
    ref = np.load(reference_dir / "reference_io.npz")
    xs = torch.from_numpy(ref["xs"])[None]
    lam, u = laplacian_eigs(xs, k_e=32)
    motion = xs[..., 2:] - xs[..., :2]
    residual = spectral_smooth(motion, lam, u, 10.0) - motion
    torch.testing.assert_close(residual[0], torch.from_numpy(ref["motion_residual_eta10"]), atol=1e-4, rtol=0)
    torch.testing.assert_close(lam[0], torch.from_numpy(ref["eig_val"]), atol=1e-5, rtol=0)


@pytest.mark.parametrize("method", ["chebyshev", "scipy"])
def test_eigenpairs_span_the_dense_subspace(reference_dir, method):
    xs = torch.from_numpy(np.load(reference_dir / "reference_io.npz")["xs"])[None].double()
    lap = graph_laplacian(xs, dtype=torch.float64)
    lam_d, u_d = laplacian_eigenpairs(lap, 32, method="dense")
    lam, u = laplacian_eigenpairs(lap, 32, method=method)
    torch.testing.assert_close(lam, lam_d, atol=1e-8, rtol=0)
    torch.testing.assert_close(_projector(u), _projector(u_d), atol=1e-5, rtol=0)


def test_laplacian_reference_form_and_textbook_form(device):
    xs = torch.rand(1, 50, 4, dtype=torch.float64, device=device)
    ref = graph_laplacian(xs, laplacian="reference").to_dense()[0]
    txt = graph_laplacian(xs, laplacian="normalized").to_dense()[0]
    adj = -(ref - torch.diag(torch.diag(ref)))
    torch.testing.assert_close(ref.sum(1), ref.new_zeros(50), atol=1e-12, rtol=0)
    torch.testing.assert_close(txt, torch.eye(50, dtype=torch.float64, device=device) - adj)
    torch.testing.assert_close(ref, ref.T)
    assert torch.linalg.eigvalsh(ref).min() > -1e-10


def test_graph_follows_the_reference_recipe(device):
    """Dense re-derivation of steps 1-5 of the reference graph on a small problem."""
    xs = torch.rand(1, 30, 4, dtype=torch.float64, device=device)
    d2 = torch.cdist(xs[0], xs[0]) ** 2
    idx = d2.topk(9, largest=False).indices
    w = torch.zeros(30, 30, dtype=torch.float64, device=device)
    w.scatter_(1, idx, torch.exp(-d2.gather(1, idx) / 0.01).clamp_min(0.05))
    w.fill_diagonal_(0)
    a = (w + w.T) / 2
    dinv = a.sum(1).rsqrt()
    ahat = dinv[:, None] * a * dinv[None]
    expected = torch.diag(ahat.sum(1)) - ahat
    torch.testing.assert_close(graph_laplacian(xs).to_dense()[0], expected)


def test_knn_includes_self_and_ignores_padding(device):
    xs = torch.rand(2, 20, 4, device=device)
    mask = torch.ones(2, 20, dtype=torch.bool, device=device)
    mask[1, 12:] = False
    idx, d2, valid = knn_graph(xs, 8, mask)
    assert idx.shape == (2, 20, 9)
    assert (idx[:, :, 0] == torch.arange(20, device=device)).all()
    assert (d2[:, :, 0] == 0).all()
    assert not (valid[1, :12] & (idx[1, :12] >= 12)).any()
    assert not valid[1, 12:].any()


@pytest.mark.parametrize("backend", ["scipy", "pykdtree"])
def test_kdtree_and_brute_force_neighbours_agree(monkeypatch, backend):
    import lmc_kornia.graph.knn as g

    if backend == "pykdtree":
        pytest.importorskip("pykdtree", reason="the optional fast extra")
        before = os.environ.get("OMP_WAIT_POLICY")
        g._pykdtree()  # loads its OpenMP runtime with a passive wait policy, then restores the variable
        assert os.environ.get("OMP_WAIT_POLICY") == before
    monkeypatch.setattr(g, "KNN_BACKEND", backend)
    xs = torch.rand(2, 600, 4, dtype=torch.float64)
    mask = torch.ones(2, 600, dtype=torch.bool)
    mask[0, 500:] = False
    tree = knn_graph(xs, 8, mask)
    monkeypatch.setattr(g, "_KDTREE_MIN_N", 10**9)
    brute = knn_graph(xs, 8, mask)
    for a, b in zip(tree, brute, strict=True):
        if a.dtype == torch.bool or a.dtype == torch.long:
            assert torch.equal(a, b)
        else:
            torch.testing.assert_close(a, b)


def test_proposition_1_full_spectrum_equals_solve_and_minimises_objective(device):
    torch.manual_seed(0)
    xs = torch.rand(1, 80, 4, dtype=torch.float64, device=device)
    m = xs[..., 2:] - xs[..., :2]
    eta = 7.0
    lap = graph_laplacian(xs)
    big_l = lap.to_dense()[0]
    lam, u = laplacian_eigenpairs(lap, 80, method="dense")
    s_eig = spectral_smooth(m, lam, u, eta)
    s_direct = torch.linalg.solve(torch.eye(80, dtype=torch.float64, device=device) + eta * big_l, m[0])
    s_cg = solve_smooth(m, lap, eta, tol=1e-12)
    torch.testing.assert_close(s_eig[0], s_direct, atol=1e-10, rtol=0)
    torch.testing.assert_close(s_cg[0], s_direct, atol=1e-9, rtol=0)

    def objective(s):  # Eq. (2): ||s - m||^2 + eta * tr(s^T L s)
        return ((s - m[0]) ** 2).sum() + eta * torch.trace(s.T @ big_l @ s)

    best = objective(s_eig[0])
    for scale in (1e-1, 1e-3):
        for _ in range(5):
            assert objective(s_eig[0] + scale * torch.randn_like(s_direct)) > best


def test_spectral_smooth_eta_batched_and_gradients(device):
    xs = torch.rand(2, 100, 4, dtype=torch.float64, device=device)
    lam, u = laplacian_eigs(xs, 16)
    f = torch.randn(2, 100, 3, dtype=torch.float64, device=device, requires_grad=True)
    eta = torch.tensor(5.0, dtype=torch.float64, device=device, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, e: spectral_smooth(f, lam, u, e), (f, eta))
    per_item = spectral_smooth(f, lam, u, torch.tensor([1.0, 5.0], dtype=torch.float64, device=device))
    torch.testing.assert_close(per_item[1], spectral_smooth(f[1:], lam[1:], u[1:], 5.0)[0])


def test_solve_variant_gradcheck_including_eta(device):
    xs = torch.rand(2, 25, 4, dtype=torch.float64, device=device)
    lap = graph_laplacian(xs)
    f = torch.randn(2, 25, 2, dtype=torch.float64, device=device, requires_grad=True)
    eta = torch.tensor(3.0, dtype=torch.float64, device=device, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, e: solve_smooth(f, lap, e, tol=1e-13), (f, eta))


def test_padded_batch_eigenpairs_equal_alone(device):
    xs = torch.rand(2, 700, 4, dtype=torch.float64, device=device)
    mask = torch.ones(2, 700, dtype=torch.bool, device=device)
    mask[1, 450:] = False
    xs[1, 450:] = float("nan")
    lam, u = laplacian_eigs(xs, 24, mask=mask)
    lam1, u1 = laplacian_eigs(xs[1:, :450], 24)
    torch.testing.assert_close(lam[1], lam1[0], atol=1e-8, rtol=0)
    torch.testing.assert_close(_projector(u[1, :450]), _projector(u1[0]), atol=1e-5, rtol=0)
    assert (u[1, 450:] == 0).all()


@pytest.mark.parametrize("n", [0, 1, 2, 5, 9, 20])
def test_small_n_gives_fewer_pairs(n, device):
    xs = torch.rand(1, n, 4, device=device)
    lam, u = laplacian_eigs(xs, k_e=32)
    assert lam.shape == (1, 32) and u.shape == (1, n, 32)
    assert torch.isfinite(lam).all() and torch.isfinite(u).all()
    if n:
        assert (u[0, :, n:] == 0).all()
        torch.testing.assert_close(
            u[0, :, :n].T @ u[0, :, :n], torch.eye(n, device=device), atol=1e-5, rtol=0
        )


def test_degenerate_inputs_are_finite(device):
    same_points = torch.zeros(1, 50, 4, device=device)
    same_motion = torch.rand(1, 50, 4, device=device)
    same_motion[..., 2:] = same_motion[..., :2] + 0.1
    for xs in (same_points, same_motion):
        lam, u = laplacian_eigs(xs, 16)
        assert torch.isfinite(lam).all() and torch.isfinite(u).all()


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match=r"\(B, N, 4\)"):
        laplacian_eigs(torch.rand(1, 10, 3))
    with pytest.raises(ValueError, match="floating"):
        laplacian_eigs(torch.ones(1, 10, 4, dtype=torch.long))
    xs = torch.rand(1, 10, 4)
    xs[0, 3, 1] = float("nan")
    xs[0, 7, 0] = float("inf")
    with pytest.raises(ValueError, match="2 row"):
        laplacian_eigs(xs)
    with pytest.raises(ValueError, match="mask"):
        laplacian_eigs(torch.rand(1, 10, 4), mask=torch.ones(1, 9, dtype=torch.bool))
    with pytest.raises(ValueError, match="shapes do not agree"):
        spectral_smooth(torch.rand(1, 10, 2), torch.rand(1, 4), torch.rand(1, 11, 4), 1.0)


def test_scipy_method_ignores_padding_rows():
    xs = torch.rand(2, 300, 4, dtype=torch.float64)
    mask = torch.ones(2, 300, dtype=torch.bool)
    mask[1, 200:] = False
    lam, u = laplacian_eigs(xs, 16, mask=mask, method="scipy")
    lam1, u1 = laplacian_eigs(xs[1:, :200], 16, method="scipy")
    torch.testing.assert_close(lam[1], lam1[0], atol=1e-8, rtol=0)
    torch.testing.assert_close(_projector(u[1, :200]), _projector(u1[0]), atol=1e-6, rtol=0)
    assert (u[1, 200:] == 0).all()


def test_unconverged_eigenpairs_warn():
    xs = torch.rand(1, 600, 4, dtype=torch.float64)
    lap = graph_laplacian(xs)
    with pytest.warns(RuntimeWarning, match="not converged"):
        laplacian_eigenpairs(lap, 16, method="chebyshev", max_iter=1, degree=2, tol=1e-14)


def test_mixed_batch_takes_dense_and_chebyshev_paths_like_items_alone(device):
    # item 0 (700 rows) goes to the Chebyshev solver, item 1 (150 rows) to the dense eigh:
    # the sub-batch selection must hand each solver exactly its own block of L
    xs = torch.rand(3, 700, 4, dtype=torch.float64, device=device)
    mask = torch.ones(3, 700, dtype=torch.bool, device=device)
    mask[1, 150:] = False
    mask[2, 520:] = False
    lap = graph_laplacian(xs, mask=mask, dtype=torch.float64)
    lam, u = laplacian_eigenpairs(lap, 24)
    for i, n in enumerate([700, 150, 520]):
        alone = graph_laplacian(xs[i : i + 1, :n], dtype=torch.float64)
        lam_d, u_d = laplacian_eigenpairs(alone, 24, method="dense")
        torch.testing.assert_close(lam[i], lam_d[0], atol=1e-8, rtol=0)
        torch.testing.assert_close(_projector(u[i, :n]), _projector(u_d[0]), atol=1e-5, rtol=0)


def test_laplacian_matrix_stores_its_diagonal_and_matches_scipy():
    xs = torch.rand(2, 300, 4, dtype=torch.float64)
    mask = torch.ones(2, 300, dtype=torch.bool)
    mask[1, 200:] = False
    lap = graph_laplacian(xs, mask=mask, dtype=torch.float64)
    crow = lap.matrix.crow_indices()
    cols = lap.matrix.col_indices()
    rows = lap.rows()
    # one stored diagonal entry per row (padding rows included), sorted columns within a row
    assert int((rows == cols).sum()) == 600
    assert bool((cols[1:] > cols[:-1])[(rows[1:] == rows[:-1])].all())
    assert crow[-1] == cols.numel()
    dense = lap.to_dense()
    torch.testing.assert_close(torch.from_numpy(lap.to_scipy(1).toarray()), dense[1, :200, :200])
    torch.testing.assert_close(torch.from_numpy(lap.to_scipy(0).toarray()), dense[0])
    x = torch.randn(2, 300, 3, dtype=torch.float64)
    torch.testing.assert_close(lap.matvec(x), dense @ x)


def test_sorted_unique_keys_equal_torch_unique():
    # the CPU graph's key merge (one numpy sort of keys packed with their positions) gives
    # torch.unique's keys and inverse, also where the packed keys would not fit (torch's path)
    from lmc_kornia.graph.laplacian import _sorted_unique

    gen = torch.Generator().manual_seed(0)
    for n, high in ((1, 5), (2, 1), (1000, 50), (38000, 2000 * 2000), (5000, 2**50), (5000, 2**62)):
        keys = torch.randint(0, high, (n,), generator=gen)
        ours, ref = _sorted_unique(keys), torch.unique(keys, sorted=True, return_inverse=True)
        assert torch.equal(ours[0], ref[0]) and torch.equal(ours[1], ref[1])


@pytest.mark.parametrize("k_e", [16, 64])
def test_lanczos_estimate_bounds_lambda_max_and_a_low_estimate_is_recovered(monkeypatch, k_e):
    # k_e = 16 (24 columns of 800 rows): the first cut at its floor, the first round ends in
    # Rayleigh-Ritz; k_e = 64 (96 columns): the cut follows the block's width, the first round
    # ends in a Cholesky QR and the low estimate is only seen after the second round's filter
    import lmc_kornia.graph.chebyshev as graph

    xs = torch.rand(1, 800, 4, dtype=torch.float64)
    lap = graph_laplacian(xs, dtype=torch.float64)
    dense = torch.linalg.eigh(lap.to_dense()[0])
    est = graph.lanczos_upper_bound(lap)
    assert 0.97 * dense.eigenvalues[-1] <= est <= lap.upper_bound() + 1e-12
    # a too-low estimate lets the filter amplify the top of the spectrum: the solver must notice
    # (Ritz values above it) and fall back to the Gershgorin bound, still converging
    monkeypatch.setattr(graph, "lanczos_upper_bound", lambda lap, seed=0, gershgorin=None: 0.5 * est)
    lam, u = laplacian_eigenpairs(lap, k_e, method="chebyshev")
    torch.testing.assert_close(lam[0], dense.eigenvalues[:k_e], atol=1e-8, rtol=0)
    torch.testing.assert_close(_projector(u[0]), _projector(dense.eigenvectors[:, :k_e]), atol=1e-5, rtol=0)


def test_rayleigh_ritz_whitening_and_qr_paths_agree(monkeypatch):
    import lmc_kornia.graph.chebyshev as graph

    xs = torch.rand(1, 400, 4, dtype=torch.float64)
    lap = graph_laplacian(xs, dtype=torch.float64)
    base = torch.randn(1, 400, 12, dtype=torch.float64)
    paths: list[str] = []

    def spy(name: str):
        func = getattr(torch.linalg, name)

        def call(*args, **kwargs):
            paths.append(name)
            return func(*args, **kwargs)

        return call

    for name in ("cholesky_ex", "eigh", "qr"):
        monkeypatch.setattr(torch.linalg, name, spy(name))
    # cond(yᵀy) ~ 1, ~1e7 and ~1e14: whitening by the Cholesky factor, by the Gram's eigenpairs, a QR
    expected_paths = (
        ["cholesky_ex", "eigh"],
        ["cholesky_ex", "eigh", "eigh"],
        ["cholesky_ex", "eigh", "qr", "eigh"],
    )
    # the Ritz values to ~eps·cond(yᵀy) on the whitened paths (1e-8 at cond ~1e7)
    for scale, expected_path, atol in zip((1.0, 3e-4, 1e-7), expected_paths, (1e-9, 1e-7, 1e-9)):
        y = base.clone()
        y[..., -1] = y[..., 0] + scale * y[..., -1]
        paths.clear()
        theta, basis, lbasis, v = graph._ritz_coefficients(lap, y)
        x, lx = basis @ v, lbasis @ v
        assert paths == expected_path
        torch.testing.assert_close(
            x.transpose(1, 2) @ x, torch.eye(12, dtype=torch.float64)[None], atol=1e-7, rtol=0
        )
        torch.testing.assert_close(lx, lap.matvec(x), atol=1e-10, rtol=0)
        q = torch.linalg.qr(y)[0]
        expected = torch.linalg.eigvalsh(q.transpose(1, 2) @ lap.matvec(q))
        torch.testing.assert_close(theta, expected, atol=atol, rtol=0)


def test_float32_chebyshev_filter_stays_finite_with_the_cut_near_lambda_max():
    # a cut at 0.99 λ_max maps λ = 0 to t ≈ -199, where T_24 overflows float32 unless the
    # iterates are rescaled; real padded training batches reached this cut. Two items with
    # very different growth (cuts 0.99 and 0.1 λ_max): each is rescaled by its own maximum.
    import lmc_kornia.graph.chebyshev as graph

    lap = graph_laplacian(torch.rand(2, 600, 4, dtype=torch.float64), dtype=torch.float64)
    upper = graph.lanczos_upper_bound(lap) * 1.01
    x = torch.randn(2 * 600, 16, dtype=torch.float32)
    cut = upper * torch.tensor([0.99, 0.1], dtype=torch.float64)
    y = graph._chebyshev_filter(lap, lap.rows(), x, 24, cut, upper)
    assert torch.isfinite(y).all()
    # rescaled as often as the growth requires (every 9 degrees here), however high the degree
    assert torch.isfinite(graph._chebyshev_filter(lap, lap.rows(), x, 96, cut, upper)).all()
    # each filtered item leans on its low end: its Ritz values are the smallest eigenvalues
    theta = graph._ritz_coefficients(lap, y.reshape(2, 600, 16).double())[0]
    lam = torch.linalg.eigvalsh(lap.to_dense())
    assert (theta[:, 0] < lam[:, 40]).all()
    # and equals filtering the item alone, and the unscaled recurrence in float64 (both up to
    # the positive column scales of the rescaling)
    second = _select(lap, torch.tensor([1]))
    alone = graph._chebyshev_filter(second, second.rows(), x[600:], 24, cut[1:], upper[1:])
    dense = second.to_dense()[0]
    c, e = (upper[1] + cut[1]) / 2, (upper[1] - cut[1]) / 2
    mat = (dense - c * torch.eye(600, dtype=torch.float64)) / e
    t_prev, t = x[600:].double(), mat @ x[600:].double()
    for _ in range(23):
        t_prev, t = t, 2 * mat @ t - t_prev

    def unit(v: torch.Tensor) -> torch.Tensor:
        return v / v.norm(dim=0, keepdim=True)

    torch.testing.assert_close(unit(y[600:]), unit(alone), atol=1e-6, rtol=0)
    torch.testing.assert_close(unit(y[600:]).double(), unit(t), atol=1e-5, rtol=0)


def test_locked_pairs_give_the_dense_eigenpairs_in_a_batch(monkeypatch):
    # k_e = 64 at N = 800 with a first cut at 0.1 λ_max (below the 96th eigenvalue): the leading
    # pairs reach the filter's floor after two rounds and are locked, so later rounds filter
    # fewer columns; the result must not notice
    import lmc_kornia.graph.chebyshev as graph
    from lmc_kornia.data import SyntheticConfig, sample_pair

    monkeypatch.setattr(graph, "_FIRST_CUT_PER_COLUMN", 0.0)
    widths = []
    filt = graph._chebyshev_filter

    def spy(lap, rows, x, degree, cut, upper):
        widths.append(x.shape[1])
        return filt(lap, rows, x, degree, cut, upper)

    monkeypatch.setattr(graph, "_chebyshev_filter", spy)
    cfg = SyntheticConfig(n_range=(800, 800))
    xs = torch.stack([torch.from_numpy(sample_pair(s, cfg)["xs"]) for s in (3, 4)])
    lap = graph_laplacian(xs.double(), dtype=torch.float64)
    lam, u = laplacian_eigenpairs(lap, 64, method="chebyshev")
    assert widths[0] == 96 and min(widths) < 96  # locking happened
    lam_d, u_d = laplacian_eigenpairs(lap, 64, method="dense")
    torch.testing.assert_close(lam, lam_d, atol=1e-8, rtol=0)
    torch.testing.assert_close(_projector(u), _projector(u_d), atol=1e-5, rtol=0)
    eye = torch.eye(64, dtype=torch.float64).expand(2, 64, 64)
    torch.testing.assert_close(u.transpose(1, 2) @ u, eye, atol=1e-10, rtol=0)
    assert (lam[:, 1:] >= lam[:, :-1]).all()


@pytest.mark.parametrize("width_cut", [True, False])
def test_first_round_rayleigh_ritz_is_left_out_only_where_the_cut_follows_the_block_width(
    monkeypatch, width_cut
):
    # k_e = 48 (72 columns) at N = 600: the first cut 1.5 * 72 / 600 = 0.18 λ_max follows the
    # block's width, and a Cholesky QR stands in for the first round's Rayleigh-Ritz step; with
    # the cut at its floor (1.5 p / n below 0.1) the step runs. Both give the dense eigenpairs.
    import lmc_kornia.graph.chebyshev as graph
    from lmc_kornia.data import SyntheticConfig, sample_pair

    if not width_cut:
        monkeypatch.setattr(graph, "_FIRST_CUT_PER_COLUMN", 0.1)
    calls: list[str] = []
    for name in ("_chebyshev_filter", "_ritz_coefficients"):
        func = getattr(graph, name)

        def spy(*args, _func=func, _name=name):
            calls.append(_name)
            return _func(*args)

        monkeypatch.setattr(graph, name, spy)
    cfg = SyntheticConfig(n_range=(600, 600))
    xs = torch.stack([torch.from_numpy(sample_pair(s, cfg)["xs"]) for s in (5, 6)])
    lap = graph_laplacian(xs.double(), dtype=torch.float64)
    lam, u = laplacian_eigenpairs(lap, 48, method="chebyshev")
    # the first round filters twice; every later round filters once and ends in Rayleigh-Ritz
    assert calls[:2] == ["_chebyshev_filter", "_chebyshev_filter"]
    assert calls[2] == ("_chebyshev_filter" if width_cut else "_ritz_coefficients")
    assert calls.count("_ritz_coefficients") == calls.count("_chebyshev_filter") - (2 if width_cut else 1)
    lam_d, u_d = laplacian_eigenpairs(lap, 48, method="dense")
    torch.testing.assert_close(lam, lam_d, atol=1e-8, rtol=0)
    torch.testing.assert_close(_projector(u), _projector(u_d), atol=1e-5, rtol=0)
    eye = torch.eye(48, dtype=torch.float64).expand(2, 48, 48)
    torch.testing.assert_close(u.transpose(1, 2) @ u, eye, atol=1e-10, rtol=0)


def test_cholesky_qr_is_an_orthonormal_basis_of_the_span():
    import lmc_kornia.graph.chebyshev as graph

    gen = torch.Generator().manual_seed(0)
    y = torch.randn(2, 500, 40, generator=gen, dtype=torch.float64)
    y = y @ torch.randn(2, 40, 40, generator=gen, dtype=torch.float64)
    y[1] *= 1e3  # column scales of a filtered block
    q = graph._cholesky_qr(y)
    eye = torch.eye(40, dtype=torch.float64).expand(2, 40, 40)
    torch.testing.assert_close(q.transpose(1, 2) @ q, eye, atol=1e-10, rtol=0)
    # the same span: y = Q (Qᵀ y)
    torch.testing.assert_close(q @ (q.transpose(1, 2) @ y), y, atol=1e-8 * float(y.abs().max()), rtol=0)
    y[0, :, 3] = 0.0  # a zero column: the Gram matrix is singular, no basis
    assert graph._cholesky_qr(y) is None


def test_locality_order_is_a_per_item_relabelling_with_a_narrow_band():
    # P L Pᵀ of every item, its diagonal, mask and kNN lists relabelled alike, the padding rows
    # kept in their item's block; the band of a random-order graph narrows several times
    import lmc_kornia.graph.chebyshev as graph

    xs = torch.rand(2, 900, 4, dtype=torch.float64)
    mask = torch.ones(2, 900, dtype=torch.bool)
    mask[1, 600:] = False
    lap = graph_laplacian(xs, mask=mask, dtype=torch.float64)
    new, order = graph._locality_order(lap)
    for b in range(2):
        assert torch.equal(order[b].sort().values, torch.arange(900))
    dense, dense_new = lap.to_dense(), new.to_dense()
    for b in range(2):
        o = order[b]
        torch.testing.assert_close(dense_new[b], dense[b][o][:, o], atol=0, rtol=0)
    torch.testing.assert_close(new.diag, lap.diag.gather(1, order), atol=0, rtol=0)
    assert torch.equal(new.mask, lap.mask.gather(1, order))
    # neighbour j of node i in the new labels is the same node as before
    at = order.unsqueeze(-1).expand(-1, -1, lap.knn_idx.shape[-1])
    same = order.gather(1, new.knn_idx.flatten(1)).reshape(new.knn_idx.shape) == lap.knn_idx.gather(1, at)
    assert bool(same[new.knn_valid].all())
    x = torch.randn(2, 900, 3, dtype=torch.float64)
    torch.testing.assert_close(
        new.matvec(x.gather(1, order.unsqueeze(-1).expand(-1, -1, 3))),
        lap.matvec(x).gather(1, order.unsqueeze(-1).expand(-1, -1, 3)),
    )

    def band(lap):
        return float((lap.rows() - lap.matrix.col_indices().long()).abs().double().mean())

    assert band(new) < band(lap) / 3


def test_eigenpairs_in_locality_order_equal_those_in_the_given_order(monkeypatch):
    # the reordered solve runs the same iteration (start block reordered alike, the same λ_max
    # estimate): its eigenpairs, mapped back, are those of the plain solve; and it is taken for
    # large blocks on the CPU only
    import lmc_kornia.graph.chebyshev as graph

    calls = []
    order_fn = graph._locality_order

    def spy(lap):
        calls.append(lap.shape)
        return order_fn(lap)

    monkeypatch.setattr(graph, "_locality_order", spy)
    xs = torch.rand(2, 1500, 4, dtype=torch.float64)
    mask = torch.ones(2, 1500, dtype=torch.bool)
    mask[0, 1100:] = False
    xs[0, 1100:] = float("nan")
    lap = graph_laplacian(xs, mask=mask, dtype=torch.float64)
    # in float64 the two agree to rounding (a start block not reordered alike: 7.5e-8); a float32
    # filter rounds slightly different float64 iterates to float32
    for k_e, filter_dtype, atol in ((128, torch.float32, 1e-7), (32, torch.float64, 1e-12)):
        calls.clear()
        lam, u = laplacian_eigenpairs(lap, k_e, method="chebyshev", filter_dtype=filter_dtype)
        assert calls == [(2, 1500)]
        monkeypatch.setattr(graph, "_REORDER_MIN_BYTES", float("inf"))
        lam_p, u_p = laplacian_eigenpairs(lap, k_e, method="chebyshev", filter_dtype=filter_dtype)
        monkeypatch.setattr(graph, "_REORDER_MIN_BYTES", 256 * 1024)
        assert len(calls) == 1  # not taken where the threshold is not reached
        torch.testing.assert_close(lam, lam_p, atol=1e-10, rtol=0)
        torch.testing.assert_close(_projector(u), _projector(u_p), atol=atol, rtol=0)
        assert (u[0, 1100:] == 0).all()
    lam_d, u_d = laplacian_eigenpairs(lap, 32, method="dense")
    torch.testing.assert_close(lam, lam_d, atol=1e-8, rtol=0)
    torch.testing.assert_close(_projector(u), _projector(u_d), atol=1e-5, rtol=0)
    # a training batch's blocks (8 x 400 rows, k_e = 32: 77 KB per item) stay in the given order
    calls.clear()
    laplacian_eigenpairs(graph_laplacian(torch.rand(8, 400, 4, dtype=torch.float64)), 32, method="chebyshev")
    assert calls == []


def test_the_float32_solver_of_apple_gpus_matches_float64(device):
    """MPS has no float64: there the graph and the eigen-solve run in float32 (solver_dtype)."""
    from lmc_kornia.graph import laplacian_eigenpairs, solver_dtype

    assert solver_dtype("mps") == torch.float32 and solver_dtype("cpu") == torch.float64
    xs = (torch.rand(2, 1200, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1).to(device)
    v32, u32 = laplacian_eigenpairs(graph_laplacian(xs, dtype=torch.float32), 32)
    v64, u64 = laplacian_eigenpairs(graph_laplacian(xs, dtype=torch.float64), 32)
    assert v32.dtype == torch.float32
    torch.testing.assert_close(v32.double(), v64, atol=1e-5, rtol=0)
    for i in range(2):
        torch.testing.assert_close(_projector(u32[i].double()), _projector(u64[i]), atol=1e-3, rtol=0)
