"""Turn search (image 1 turned by a multiple of 90°, as a photo whose EXIF orientation was not
applied) and the orientation conventions it relies on."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lmc_kornia import LMCMatcher, LMCRefiner
from lmc_kornia.data.pipeline.augment import roll_matrix
from lmc_kornia.model.turns import (
    TOP_K,
    pick_turns,
    turn_confidence,
    turn_geom_feats,
    turn_image1,
    turn_matrix,
)
from tests.test_ecosystem import fox_refiner_input


def test_turn_matrices_are_exact_and_in_the_rolls_sense():
    for deg in (0, 90, 180, 270, -90, 450):
        rot = turn_matrix(deg)
        assert set(rot.flatten().tolist()) <= {-1.0, 0.0, 1.0}
        np.testing.assert_allclose(rot.numpy(), roll_matrix(deg)[:2, :2], atol=1e-12)
    xs = torch.randn(2, 50, 4)
    assert torch.equal(turn_image1(turn_image1(xs, 90), -90), xs)
    assert torch.equal(turn_image1(xs, 90)[..., :2], xs[..., :2])
    for bad in (45, 89.5):
        with pytest.raises(ValueError, match="multiple of 90"):
            turn_matrix(bad)


def test_confidence_is_the_mean_of_the_top_logits_of_real_rows():
    logits = torch.arange(30, dtype=torch.float32).repeat(3, 1)
    mask = torch.ones(3, 30, dtype=torch.bool)
    mask[1, 25:] = False  # padding holds the largest values: never counted
    mask[2] = False
    conf = turn_confidence(logits, mask)
    assert conf[0] == pytest.approx(np.mean(np.arange(30 - TOP_K, 30)))
    assert conf[1] == pytest.approx(np.mean(np.arange(25 - TOP_K, 25)))
    assert conf[2] == float("-inf")
    few = turn_confidence(logits[:1, :5], mask[:1, :5])  # fewer rows than TOP_K: all of them
    assert few[0] == pytest.approx(2.0)
    assert turn_confidence(logits[:, :0], mask[:, :0]).tolist() == [float("-inf")] * 3


def test_a_turn_must_beat_the_upright_one_by_the_margin():
    conf = torch.tensor([[1.0, 1.0, 1.0], [1.4, 1.6, 0.0], [0.0, 0.0, float("-inf")], [1.2, 2.0, 0.5]])
    assert pick_turns(conf, margin=0.5).tolist() == [0, 3, 0]
    assert pick_turns(conf, margin=0.0).tolist() == [1, 3, 0]


@pytest.mark.realdata
def test_geometry_features_follow_opencvs_angles_of_a_turned_image(data_dir):
    """np.rot90 turns coordinates by R(-90): OpenCV's angles change by -90°; undoing the turn
    (R(+90)) gives back the upright orientation difference (0 for a keypoint with itself)."""
    import cv2

    from lmc_kornia.twoview.io import read_gray

    img = read_gray(data_dir / "nerf_fox_a" / "images" / "0001.jpg")
    w = img.shape[1]
    sift = cv2.SIFT_create(500)
    k0, k1 = sift.detect(img, None), sift.detect(np.ascontiguousarray(np.rot90(img)), None)
    c0, c1 = np.array([k.pt for k in k0]), np.array([k.pt for k in k1])
    d = ((np.c_[c0[:, 1], (w - 1) - c0[:, 0]][:, None] - c1[None]) ** 2).sum(-1)
    same = d.min(1) < 1.0  # squared pixels
    a0 = np.array([k.angle for k in k0])[same]
    a1 = np.array([k.angle for k in k1])[d.argmin(1)[same]]
    dang = torch.tensor(np.radians(a0 - a1))
    geom = torch.stack([dang, torch.zeros_like(dang)], -1)[None]
    back = turn_geom_feats(geom, 90)[0, :, 0]
    assert same.sum() > 300
    # most keypoints (OpenCV gives some several orientations at one place); the other sense, none
    assert float((back.abs() < math.radians(10)).double().mean()) > 0.75
    wrong = turn_geom_feats(geom, -90)[0, :, 0]
    assert float((wrong.abs() < math.radians(10)).double().mean()) < 0.1
    assert bool(((back > -math.pi) & (back <= math.pi)).all())


@pytest.mark.realdata
def test_kornias_orientations_are_mapped_to_opencvs_sense(data_dir):
    import kornia.feature as KF

    from lmc_kornia.model.features import kornia_sift_attributes
    from lmc_kornia.twoview.io import read_gray

    img = torch.from_numpy(read_gray(data_dir / "nerf_fox_a" / "images" / "0001.jpg"))[None, None] / 255.0
    w = img.shape[-1]
    sift = KF.SIFTFeature(num_features=300, upright=False)
    with torch.inference_mode():
        a, b = (kornia_sift_attributes(*sift(im)) for im in (img, torch.rot90(img, 1, dims=(-2, -1))))
    moved = torch.stack([a["xy"][:, 1], (w - 1) - a["xy"][:, 0]], -1)
    dist, j = torch.cdist(moved, b["xy"]).min(1)
    same = dist < 0.5
    change = torch.remainder(b["angle"][j[same]] - a["angle"][same] + 180, 360) - 180
    assert same.sum() > 200
    assert float(((change + 90).abs() < 10).double().mean()) > 0.95  # as OpenCV's: -90°
    assert bool(((a["angle"] >= 0) & (a["angle"] < 360)).all())


@pytest.fixture
def fox_xs(data_dir):
    """The first nerf_fox_a pair's SIFT putatives in K^-1 coordinates, with their cues."""
    data = fox_refiner_input(data_dir, 1000)
    ref = LMCRefiner.from_pretrained("pose-v3")
    xs = ref.normalize(data["keypoints0"][None], data["keypoints1"][None], data["K0"], data["K1"])
    return xs, {k: data[k][None] for k in ("ratio", "mutual")}


@pytest.mark.realdata
@pytest.mark.parametrize("turn", [0, 90, 180, 270])
def test_turn_search_finds_the_turn_and_gives_the_upright_scores(fox_xs, turn):
    xs, cues = fox_xs
    upright = LMCRefiner.from_pretrained("pose-v3")
    search = LMCRefiner.from_pretrained("pose-v3", turn_search=True)
    want = upright.score_normalized(xs, **cues)
    turned = turn_image1(xs, turn)
    logits, turn1 = search.score_normalized(turned, **cues, return_turns=True)
    assert turn1.tolist() == [turn]
    if turn == 0:  # an upright pair keeps its own graph: the plain scores
        torch.testing.assert_close(logits, want, atol=1e-4, rtol=1e-4)
    else:  # the turned-back copy takes the given pair's graph, the same up to ties among neighbours
        assert float((logits - want).abs().max()) < 0.5
        keep, want_keep = (upright.probabilities(v) > upright.threshold for v in (logits, want))
        assert float((keep == want_keep).float().mean()) > 0.98
    if turn:  # what the search repairs: the upright weight alone scores a turned pair otherwise
        assert float((upright.score_normalized(turned, **cues) - want).abs().max()) > 1.0


@pytest.mark.realdata
def test_the_dict_api_reports_each_items_turn(data_dir):
    data = fox_refiner_input(data_dir, 600)
    ref = LMCRefiner("pose-v3", turn_search=True)
    n = data["keypoints0"].shape[0]
    k, c = data["K1"][0], data["K1"][0, :2, 2]
    rot = turn_matrix(180).to(c)
    # item 2: image 1 turned by 180° about its principal point (its K kept); item 1 has no matches
    kp1_turned = ((data["keypoints1"].double() - c) @ rot.T + c).float()
    flat = {
        "keypoints0": data["keypoints0"].repeat(2, 1),
        "keypoints1": torch.cat([data["keypoints1"], kp1_turned]),
        "batch_indexes": torch.cat([torch.zeros(n), torch.full((n,), 2)]).long(),
        "K0": data["K0"][0],
        "K1": k,
        "ratio": data["ratio"].repeat(2),
        "mutual": data["mutual"].repeat(2),
    }
    out = ref(flat)
    assert out["turn1"].tolist() == [0, 0, 180]
    assert (out["inliers"][:n] == out["inliers"][n:]).float().mean() > 0.98
    assert "turn1" not in LMCRefiner("pose-v3")(flat)
    empty = ref({"keypoints0": torch.zeros(0, 2), "keypoints1": torch.zeros(0, 2), "K0": k, "K1": k})
    assert empty["turn1"].shape == (0,) and empty["inliers"].shape == (0,)


def test_the_matcher_passes_turn_search_to_its_refiner():
    assert LMCMatcher("pose-v3", turn_search=True).refiner.turn_search
    given = LMCRefiner("pose-v3")
    matcher = LMCMatcher(given, turn_search=True)
    assert matcher.refiner.turn_search and not given.turn_search  # the caller's refiner is left as it is
    assert not LMCMatcher(given).refiner.turn_search


def test_evaluate_and_hloc_filter_configs_turn_the_search_on(compose):
    from lmc_kornia.cli.evaluate import build_pruners
    from tests.helpers import CONF

    for flag in (False, True):
        cfg = compose("eval", ["pruners=[lmcnet]", "checkpoint=pose-v3", f"lmcnet_turn_search={flag}"])
        assert build_pruners(cfg, None)["lmcnet"].refiner.turn_search is flag
    assert compose("hloc_filter", ["turn_search=true"], config_dir=CONF / "hloc").turn_search is True


def test_a_turned_images_unit_square_coordinates_are_the_turned_coordinates():
    """Image normalisation: np.rot90 of an (H, W) image (pixel (x, y) to (y, W - 1 - x), size
    (W, H)) turns the [-1, 1] coordinates by exactly R(-90), whatever the aspect ratio."""
    from lmc_kornia.model.normalization import normalize_with_image_size

    h, w = 480.0, 640.0
    px = torch.rand(1, 50, 2, dtype=torch.float64) * torch.tensor([w - 1, h - 1], dtype=torch.float64)
    turned = torch.stack([px[..., 1], (w - 1) - px[..., 0]], -1)
    n = normalize_with_image_size(px, torch.tensor([[h, w]], dtype=torch.float64))
    n_turned = normalize_with_image_size(turned, torch.tensor([[w, h]], dtype=torch.float64))
    torch.testing.assert_close(n_turned, n @ turn_matrix(-90).T)
