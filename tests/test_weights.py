"""The shipped weights: offline, strict loading, recorded configs, and the fixed real pairs."""

from __future__ import annotations

import sys

import pytest
import torch

from lmc_kornia import LMCRefiner
from lmc_kornia.model.weights import known_weights, resolve_weight
from tests.helpers import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))  # the fixed-pair check is a developer script there
from model_cards import FIXED_PAIRS, fixed_pair_result, recorded  # noqa: E402

EXPECTED = {
    # name: (normalisation, LMCNet-F feature channels, training experiment)
    "pose-v1": ("intrinsics", 0, "pose_v1"),
    "pose-sift-v1": ("intrinsics", 134, "pose_sift_v1"),
    "dynamic-v1": ("image", 0, "dynamic_v1"),
    "pose-v2": ("intrinsics", 0, "pose_v2"),
    "pose-sift-v2": ("intrinsics", 134, "pose_sift_v2"),
    "pose-v3": ("intrinsics", 0, "pose_v3"),
    "pose-sift-v3": ("intrinsics", 134, "pose_sift_v3"),
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_named_weight_loads_offline_and_strictly(name, monkeypatch):
    monkeypatch.delenv("LMC_KORNIA_WEIGHTS", raising=False)
    assert name in known_weights()
    path = resolve_weight(name)  # a file inside the package, never a URL
    assert not isinstance(path, str) and path.is_file() and path.stat().st_size < 8 * 2**20
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    ref = LMCRefiner.from_pretrained(name)
    norm, feats, task = EXPECTED[name]
    assert ref.normalization == norm and ref.net.conf["image_feats_dim"] == feats
    assert ref.meta["task_name"] == task and ref.meta["global_step"] > 0
    # the recorded config rebuilds exactly this architecture: every tensor present, same shapes
    fresh = LMCRefiner(**ckpt["config"]["model"]).net.state_dict()
    assert {k: v.shape for k, v in fresh.items()} == {k: v.shape for k, v in ckpt["state_dict"].items()}
    assert all(torch.isfinite(v).all() for v in ckpt["state_dict"].values() if v.is_floating_point())


@pytest.mark.realdata
@pytest.mark.parametrize("name", sorted(FIXED_PAIRS))
def test_fixed_real_pair_matches_the_model_card(name, data_dir):
    want = recorded()[name]
    got = fixed_pair_result(name, data_dir)
    assert got["pair"] == want["pair"] and got["matches"] == want["matches"]
    assert abs(got["kept"] - want["kept"]) <= max(3, 0.01 * want["kept"])
    assert got["precision"] == pytest.approx(want["precision"], abs=0.01)
    if "pose_err_deg" in want:
        assert got["pose_err_deg"] == pytest.approx(want["pose_err_deg"], abs=1.0)
