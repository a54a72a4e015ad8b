"""LMCRefiner: the kornia dict API, weights round trip and guards."""

from __future__ import annotations

import pytest
import torch

from lmc_kornia import LMCRefiner
from lmc_kornia.model.weights import known_weights

CONF = dict(channels=16, clusters=8, num_blocks=2, k_e=8)


def _refiner(**kw):
    torch.manual_seed(0)
    return LMCRefiner(**{**CONF, **kw}).eval()


def _k(b=1):
    return torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]).expand(b, 3, 3)


def test_dict_api_with_batch_indexes_equals_score_per_pair(dtype, device):
    ref = _refiner().to(dtype).to(device)
    sizes = [150, 40, 90]
    k0 = [torch.rand(s, 2, dtype=dtype, device=device) * 600 for s in sizes]
    k1 = [torch.rand(s, 2, dtype=dtype, device=device) * 600 for s in sizes]
    bidx = torch.cat([torch.full((s,), i, device=device) for i, s in enumerate(sizes)])
    perm = torch.randperm(len(bidx), device=device)  # kornia does not promise sorted batch indexes
    data = {
        "keypoints0": torch.cat(k0)[perm],
        "keypoints1": torch.cat(k1)[perm],
        "batch_indexes": bidx[perm],
        "confidence": torch.rand(len(bidx), dtype=dtype, device=device),
        "K0": _k(3).to(dtype).to(device),
        "K1": _k(3).to(dtype).to(device),
    }
    with torch.no_grad():
        out = ref(data)
    for key in data:
        assert out[key] is data[key]
    assert out["inlier_probs"].shape == (len(bidx),) and out["inliers"].dtype == torch.bool
    assert out["inlier_probs"].device == data["keypoints0"].device
    tol = 1e-4 if dtype == torch.float32 else 1e-8
    k = _k().to(dtype).to(device)
    for i, _ in enumerate(sizes):
        with torch.no_grad():
            alone = ref.score(k0[i][None], k1[i][None], K0=k, K1=k)
        sel = data["batch_indexes"] == i
        torch.testing.assert_close(
            out["inlier_logits"][sel], alone[0][perm[sel] - sum(sizes[:i])], atol=tol, rtol=tol
        )


def test_round_trip_and_strict_loading(tmp_path):
    ref = _refiner(threshold=0.8, normalization="image")
    path = ref.save_pretrained(tmp_path / "w.pt", meta={"note": "test"})
    raw = torch.load(path, weights_only=True)
    assert set(raw) == {"config", "state_dict", "meta"} and raw["meta"]["note"] == "test"
    loaded = LMCRefiner.from_pretrained(path, map_location="cpu")
    assert loaded.threshold == 0.8 and loaded.normalization == "image"
    data = {
        "keypoints0": torch.rand(60, 2) * 300,
        "keypoints1": torch.rand(60, 2) * 300,
        "hw0": (480, 640),
        "hw1": (480, 640),
    }
    with torch.no_grad():
        torch.testing.assert_close(loaded(data)["inlier_logits"], ref(data)["inlier_logits"], atol=0, rtol=0)
    raw["config"]["model"]["channels"] = 32
    torch.save(raw, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="do not fit the recorded architecture"):
        LMCRefiner.from_pretrained(tmp_path / "bad.pt")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not an lmc_kornia checkpoint"):
        LMCRefiner.from_pretrained(tmp_path / "other.pt")


def test_official_checkpoint_through_refiner(reference_dir):
    ref = LMCRefiner.from_pretrained(reference_dir / "official_geom_only_random_checkpoint.pth")
    assert ref.normalization == "intrinsics" and ref.net.conf["image_feats_dim"] == 0


def test_unknown_name_lists_known_names():
    with pytest.raises(ValueError, match="known names"):
        LMCRefiner.from_pretrained("no-such-weights")
    assert isinstance(known_weights(), list)
    with pytest.raises(FileNotFoundError):
        LMCRefiner.from_pretrained("/no/such/file.pt")


def test_empty_input_gives_typed_empty_outputs(device):
    ref = _refiner().to(device)
    empty = torch.zeros(0, 2, device=device)
    out = ref({"keypoints0": empty, "keypoints1": empty, "K0": _k().to(device), "K1": _k().to(device)})
    assert out["inlier_probs"].shape == (0,) and out["inliers"].dtype == torch.bool
    assert out["inlier_logits"].dtype == torch.float32


@pytest.mark.parametrize("n", [1, 3, 8])
def test_few_matches_still_scored(n, device):
    ref = _refiner().to(device)
    with torch.no_grad():
        out = ref(
            {
                "keypoints0": torch.rand(n, 2, device=device) * 100,
                "keypoints1": torch.rand(n, 2, device=device) * 100,
                "K0": _k().to(device),
                "K1": _k().to(device),
            }
        )
    assert out["inlier_logits"].shape == (n,) and torch.isfinite(out["inlier_logits"]).all()


def test_guards():
    ref = _refiner()
    good = torch.rand(10, 2) * 100
    with pytest.raises(ValueError, match="keypoints1"):
        ref({"keypoints0": good})
    with pytest.raises(ValueError, match=r"keypoints0 must have shape \(NC, 2\)"):
        ref({"keypoints0": torch.rand(10, 3), "keypoints1": torch.rand(10, 3)})
    with pytest.raises(ValueError, match="batch_indexes"):
        ref({"keypoints0": good, "keypoints1": good, "batch_indexes": torch.zeros(9), "K0": _k(), "K1": _k()})
    bad = good.clone()
    bad[4] = float("inf")
    with pytest.raises(ValueError, match="kpts1 has 1 row"):
        ref({"keypoints0": good, "keypoints1": bad, "K0": _k(), "K1": _k()})
    with pytest.raises(ValueError, match="needs intrinsics K0/K1"):
        ref({"keypoints0": good, "keypoints1": good})
    with pytest.raises(ValueError, match=r"hw0 must be \(H, W\)"):
        LMCRefiner(normalization="image", **CONF)(
            {"keypoints0": good, "keypoints1": good, "hw0": (1, 2, 3), "hw1": (4, 5)}
        )
    with pytest.raises(ValueError, match="K0 must have shape"):
        ref({"keypoints0": good, "keypoints1": good, "K0": torch.eye(4)[None], "K1": _k()})
    # score(): padded batches, the same checks as everywhere (lmc_kornia.checks.check_points)
    with pytest.raises(ValueError, match=r"kpts0 \(pixels\) must have shape \(B, N, 2\)"):
        ref.score(torch.rand(1, 10, 3), torch.rand(1, 10, 3), K0=_k(), K1=_k())
    with pytest.raises(ValueError, match="kpts1 .* floating-point"):
        ref.score(good[None], torch.ones(1, 10, 2, dtype=torch.long), K0=_k(), K1=_k())
    with pytest.raises(ValueError, match="kpts0 .* must be a torch.Tensor"):
        ref.score(good[None].numpy(), good[None], K0=_k(), K1=_k())
    with pytest.raises(ValueError, match="normalization"):
        LMCRefiner(normalization="pixels")


def test_warns_on_the_other_normalisation():
    ref = _refiner()  # trained with intrinsics
    with pytest.warns(UserWarning, match="'intrinsics' normalisation"):
        ref(
            {
                "keypoints0": torch.rand(20, 2) * 100,
                "keypoints1": torch.rand(20, 2) * 100,
                "hw0": (200, 300),
                "hw1": (200, 300),
            }
        )


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    ref = _refiner()
    data = {
        "keypoints0": torch.rand(200, 2) * 500,
        "keypoints1": torch.rand(200, 2) * 500,
        "K0": _k(),
        "K1": _k(),
    }
    with torch.no_grad():
        cpu = ref(data)["inlier_logits"]
        gpu = ref.cuda()({k: v.cuda() for k, v in data.items()})["inlier_logits"]
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-3, rtol=1e-3)
