"""LMCRefiner(backend="onnxruntime"): the network in onnxruntime, the same logits as eager (#30)."""

from __future__ import annotations

import copy

import pytest
import torch

from lmc_kornia import LMCRefiner

pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

SMALL = {"channels": 16, "clusters": 8, "num_blocks": 2, "k_e": 8, "side_info": ["ratio", "mutual"]}
K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])


def _inputs(b=2, n=300, seed=0):
    g = torch.Generator().manual_seed(seed)
    k0 = torch.rand(b, n, 2, generator=g) * 600
    k1 = k0 + torch.randn(b, n, 2, generator=g) * 3
    cues = {"ratio": torch.rand(b, n, generator=g), "mutual": (torch.rand(b, n, generator=g) > 0.5).float()}
    return k0, k1, cues


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(0)
    eager = LMCRefiner(**SMALL).eval()
    cache = tmp_path_factory.mktemp("onnx")
    return eager, copy.deepcopy(eager).set_backend("onnxruntime", cache_dir=cache), cache


@pytest.fixture
def pair(exported):
    # copies: a test may change them; the copies find the exported file in the cache
    eager, onnx, _ = exported
    return copy.deepcopy(eager), copy.deepcopy(onnx)


def test_onnxruntime_backend_gives_eager_logits_full_padded_and_small_items(pair, exported):
    eager, onnx = pair
    assert onnx.backend == "onnxruntime" and eager.backend == "torch"
    assert onnx._onnx.path.parent == exported[2] and onnx._onnx.path.is_file()
    k0, k1, cues = _inputs()
    mask = torch.ones(2, 300, dtype=torch.bool)
    mask[1, 200:] = False  # a padded item runs on its real rows
    for m in (None, mask):
        a = eager.score(k0, k1, m, K0=K, K1=K, **cues)
        b = onnx.score(k0, k1, m, K0=K, K1=K, **cues)
        torch.testing.assert_close(b, a, atol=2e-4, rtol=1e-4)
    assert (onnx.score(k0, k1, mask, K0=K, K1=K, **cues)[1, 200:] == 0).all()
    # at most max(knn, k_e) real rows: the exported graph does not take them; eager runs them
    small = torch.zeros(2, 300, dtype=torch.bool)
    small[0, :6] = True
    small[1, :250] = True
    torch.testing.assert_close(
        onnx.score(k0, k1, small, K0=K, K1=K, **cues),
        eager.score(k0, k1, small, K0=K, K1=K, **cues),
        atol=2e-4,
        rtol=1e-4,
    )
    assert onnx.score(k0[:, :0], k1[:, :0], K0=K, K1=K).shape == (2, 0)
    # the dict API goes through the same path
    flat = {"keypoints0": k0[0], "keypoints1": k1[0], "K0": K, "K1": K, "ratio": cues["ratio"][0]}
    flat["mutual"] = cues["mutual"][0]
    torch.testing.assert_close(
        onnx(flat)["inlier_logits"], eager(flat)["inlier_logits"], atol=2e-4, rtol=1e-4
    )


def test_onnxruntime_backend_keeps_the_side_information_checks(pair):
    _, onnx = pair
    k0, k1, cues = _inputs()
    with pytest.raises(ValueError, match="mutual"):
        onnx.score(k0, k1, K0=K, K1=K, ratio=cues["ratio"])


def test_onnxruntime_backend_follows_weight_changes_and_reuses_its_cache(pair, exported, monkeypatch):
    # one export in all (weight B); every other weight here is already in the cache, so each way
    # of changing the weights is checked by its logits (A and B differ in sign) at no export
    eager, onnx = pair
    cache = exported[2]
    before = set(cache.glob("lmcnet-*.onnx"))
    k0, k1, cues = _inputs(b=1)
    original = copy.deepcopy(eager)  # weight A, exported by the fixture
    logits_a = original.score(k0, k1, K0=K, K1=K, **cues)
    with torch.no_grad():
        eager.net.predictor.weight.mul_(-1.0)  # weight B
    onnx.load_state_dict(eager.state_dict())  # in place: the exported graph is stale now
    logits_b = eager.score(k0, k1, K0=K, K1=K, **cues)
    assert (logits_b - logits_a).abs().max() > 1e-2  # the change shows in the logits
    torch.testing.assert_close(onnx.score(k0, k1, K0=K, K1=K, **cues), logits_b, atol=2e-4, rtol=1e-4)
    assert len(set(cache.glob("lmcnet-*.onnx")) - before) == 1  # one file per weight

    import lmc_kornia.model.onnx_backend as backend

    def no_export(net):
        raise AssertionError("exported again although the cache has this weight")

    monkeypatch.setattr(backend, "_export_bytes", no_export)
    # a replaced submodule (back to A) and a replaced parameter object (B again) are followed too
    onnx.net.predictor = copy.deepcopy(original.net.predictor)
    torch.testing.assert_close(onnx.score(k0, k1, K0=K, K1=K, **cues), logits_a, atol=2e-4, rtol=1e-4)
    onnx.net.predictor.weight = torch.nn.Parameter(eager.net.predictor.weight.detach().clone())
    torch.testing.assert_close(onnx.score(k0, k1, K0=K, K1=K, **cues), logits_b, atol=2e-4, rtol=1e-4)
    again = copy.deepcopy(eager).set_backend("onnxruntime", cache_dir=cache)
    torch.testing.assert_close(again.score(k0, k1, K0=K, K1=K, **cues), logits_b, atol=2e-4, rtol=1e-4)


def test_onnxruntime_backend_leaves_training_and_gradients_to_torch(pair):
    _, onnx = pair
    k0, k1, cues = _inputs(b=1)
    copied = copy.deepcopy(onnx)  # sessions are not copied; made again on use
    torch.testing.assert_close(
        copied.score(k0, k1, K0=K, K1=K, **cues), onnx.score(k0, k1, K0=K, K1=K, **cues)
    )
    # float64 runs eagerly
    double = copy.deepcopy(onnx).double()
    assert double.score(k0.double(), k1.double(), K0=K, K1=K, **cues).dtype == torch.float64
    k0 = k0.clone().requires_grad_(True)
    onnx.score(k0, k1, K0=K, K1=K, **cues).sum().backward()  # eager: a gradient reaches the input
    assert k0.grad is not None and bool(k0.grad.abs().sum() > 0)
    onnx.train()  # (its batch norms' statistics change: an eval call would export again)
    assert onnx.score(k0.detach(), k1, K0=K, K1=K, **cues).requires_grad


def test_bad_backends_are_refused_by_name(tmp_path):
    with pytest.raises(ValueError, match="backend must be one of"):
        LMCRefiner(backend="tensorrt")
    with pytest.raises(ValueError, match="solve"):
        LMCRefiner(spectral="solve", channels=16, clusters=8, num_blocks=1).set_backend(
            "onnxruntime", cache_dir=tmp_path
        )


@pytest.mark.realdata
@pytest.mark.slow
def test_pose_v3_in_onnxruntime_keeps_the_eager_inliers_on_a_real_pair(data_dir, tmp_path):
    # the shipped weight's 597-node graph with side information, end to end through the dict API
    from tests.test_ecosystem import fox_refiner_input

    data = fox_refiner_input(data_dir, 2000)
    eager = LMCRefiner.from_pretrained("pose-v3")
    onnx = LMCRefiner.from_pretrained("pose-v3").set_backend("onnxruntime", cache_dir=tmp_path)
    a, b = eager(data), onnx(data)
    torch.testing.assert_close(b["inlier_logits"], a["inlier_logits"], atol=5e-4, rtol=1e-4)
    n = len(data["keypoints0"])
    assert (a["inliers"] != b["inliers"]).float().mean() < 0.005 and 0 < int(a["inliers"].sum()) < n


def test_onnxruntime_backend_runs_the_turn_search_as_eager(pair):
    eager, onnx = pair
    eager.turn_search = onnx.turn_search = True
    k0, k1, cues = _inputs()
    mask = torch.ones(2, 300, dtype=torch.bool)
    mask[1, 150:] = False
    a, turns_a = eager.score(k0, k1, mask, K0=K, K1=K, **cues, return_turns=True)
    b, turns_b = onnx.score(k0, k1, mask, K0=K, K1=K, **cues, return_turns=True)
    torch.testing.assert_close(b, a, atol=2e-4, rtol=1e-4)
    assert torch.equal(turns_a, turns_b) and turns_a.shape == (2,)
