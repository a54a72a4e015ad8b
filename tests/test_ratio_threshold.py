"""A weight's second threshold for ratio-test survivors (``threshold_ratio_tested``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lmc_kornia import LMCMatcher, LMCRefiner
from lmc_kornia.model.side import RATIO_TESTED_MAX, pair_thresholds, ratio_tested
from tests.test_side import SMALL, K, _pair


def test_ratio_tested_reads_every_real_row_and_only_descriptor_cues():
    mask = torch.tensor([[True, True, True], [True, True, False], [True, True, True], [False] * 3])
    ratio = torch.tensor([[0.5, 0.8, RATIO_TESTED_MAX], [0.3, 0.4, 1.0], [0.2, 0.95, 0.1], [0.1] * 3])
    # pair 1's 1.0 is padding; pair 2 holds an ambiguous match; pair 3 has no matches
    assert ratio_tested({"ratio": ratio}, mask).tolist() == [True, True, False, False]
    assert not ratio_tested({"ratio": ratio, "match_scores": torch.ones(4, 3)}, mask).any()
    assert not ratio_tested({"mutual": torch.ones(4, 3)}, mask).any()
    thr = pair_thresholds(0.7, 0.3, mask, {"ratio": ratio})
    assert thr.tolist() == pytest.approx([0.3, 0.3, 0.7, 0.7])
    assert pair_thresholds(0.7, None, mask, {"ratio": ratio}).tolist() == pytest.approx([0.7] * 4)


def _two_pairs():
    """One pair of ratio-test survivors, one of plain nearest neighbours, as a kornia flat dict."""
    (a0, a1), (b0, b1) = ((k0[0], k1[0]) for k0, k1 in (_pair(120, 0), _pair(150, 1)))
    g = torch.Generator().manual_seed(2)
    ratio = torch.cat([torch.rand(120, generator=g) * 0.8, torch.rand(150, generator=g)])
    return {
        "keypoints0": torch.cat([a0, b0]),
        "keypoints1": torch.cat([a1, b1]),
        "batch_indexes": torch.cat([torch.zeros(120), torch.ones(150)]).long(),
        "K0": K[None],
        "K1": K[None],
        "ratio": ratio,
        "mutual": (torch.rand(270, generator=g) > 0.3).float(),
    }


def test_the_second_threshold_is_saved_and_applied_to_ratio_tested_pairs_only(tmp_path):
    torch.manual_seed(0)
    ref = LMCRefiner(side_info=["ratio", "mutual"], threshold=0.6, prefilter="none", **SMALL).eval()
    ref.threshold_ratio_tested = 0.4
    path = ref.save_pretrained(tmp_path / "w.pt")
    loaded = LMCRefiner.from_pretrained(path, prefilter="none")
    assert (loaded.threshold, loaded.threshold_ratio_tested) == (0.6, 0.4)
    data = _two_pairs()
    out = loaded(data)
    probs, first = out["inlier_probs"], data["batch_indexes"] == 0
    assert torch.equal(out["inliers"][first], probs[first] > 0.4)
    assert torch.equal(out["inliers"][~first], probs[~first] > 0.6)
    assert (out["inliers"] != (probs > 0.6)).any()  # the second threshold changed some verdicts
    # a weight without one, the authors' format and an explicit threshold: one threshold for all
    assert LMCRefiner(side_info=["ratio", "mutual"], **SMALL).threshold_ratio_tested is None
    assert "threshold_ratio_tested" not in LMCRefiner(**SMALL).checkpoint_dict()["config"]
    explicit = LMCRefiner(path, threshold=0.5, prefilter="none")
    assert explicit.threshold_ratio_tested is None
    assert torch.equal(explicit(data)["inliers"], explicit(data)["inlier_probs"] > 0.5)
    matcher = LMCMatcher(loaded, threshold=0.5)
    assert matcher.refiner.threshold_ratio_tested is None and loaded.threshold_ratio_tested == 0.4


def test_the_evaluation_pruner_decides_as_the_refiner(tmp_path):
    from lmc_kornia.twoview.geometry import normalize_matches
    from lmc_kornia.twoview.pruners import LMCNetPruner

    torch.manual_seed(0)
    ref = LMCRefiner(side_info=["ratio", "mutual"], threshold=0.6, **SMALL).eval()
    ref.threshold_ratio_tested = 0.4
    path = str(ref.save_pretrained(tmp_path / "w.pt"))
    data = _two_pairs()
    want = LMCRefiner.from_pretrained(path)(data)
    for item in (0, 1):
        rows = data["batch_indexes"] == item
        k0, k1 = data["keypoints0"][rows], data["keypoints1"][rows]
        px = torch.cat([k0, k1], -1).double().numpy()
        rec = {"xs": normalize_matches(px, K.double().numpy(), K.double().numpy()), "norm": "intrinsics"}
        rec |= {"ratio": data["ratio"][rows].numpy(), "mutual": data["mutual"][rows].numpy() > 0}
        assert np.array_equal(LMCNetPruner(path)(rec), want["inliers"][rows].numpy()), item
        one = LMCNetPruner(path, threshold=0.6)(rec)
        assert np.array_equal(one, (want["inlier_probs"][rows] > 0.6).numpy()), item


def test_pose_v3_has_its_validation_chosen_second_threshold():
    ref = LMCRefiner.from_pretrained("pose-v3")
    assert (ref.threshold, ref.threshold_ratio_tested) == (0.7, 0.3)
    assert ref.meta["threshold_ratio_tested"]["value"] == 0.3
    assert LMCRefiner.from_pretrained("pose-v2").threshold_ratio_tested is None


@pytest.mark.realdata
def test_on_a_real_pair_only_ratio_test_survivors_get_pose_v3s_second_threshold(data_dir):
    from kornia.feature import get_laf_center

    from lmc_kornia.model.side import descriptor_cues
    from tests.test_ecosystem import _fox_kornia_sift

    im0, im1, K0, K1, (lafs0, _, desc0), (lafs1, _, desc1) = _fox_kornia_sift(data_dir)
    desc0, desc1 = desc0[0], desc1[0]
    ref = LMCRefiner.from_pretrained("pose-v3")
    for mode, tested in (("nn", False), ("mnn", False), ("snn", True), ("smnn", True)):
        matcher = LMCMatcher(ref, match_mode=mode)
        with torch.inference_mode():
            _, idxs = matcher(desc0, desc1, lafs0, lafs1, hw1=im0.shape, hw2=im1.shape, K1=K0, K2=K1)
            # the same by hand: the refiner's probabilities at the threshold the input calls for
            _, all_idxs = matcher.matcher(desc0, desc1)
            ratio, mutual = descriptor_cues(desc0, desc1, all_idxs)
            kp0, kp1 = get_laf_center(lafs0)[0, all_idxs[:, 0]], get_laf_center(lafs1)[0, all_idxs[:, 1]]
            data = {"keypoints0": kp0, "keypoints1": kp1, "K0": K0, "K1": K1}
            probs = ref({**data, "ratio": ratio, "mutual": mutual})["inlier_probs"]
        every = torch.ones(1, len(ratio), dtype=torch.bool)
        assert bool(ratio_tested({"ratio": ratio[None]}, every)) == tested, mode
        assert torch.equal(idxs, all_idxs[probs > (0.3 if tested else 0.7)]), mode
        if tested:  # the second threshold keeps more of them than the first would
            assert int((probs > 0.3).sum()) > int((probs > 0.7).sum()), mode
