"""Prepare-time image changes (zoom/crop with K, tones, JPEG) of posed scenes (#25, item 2)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from kornia.geometry.epipolar import fundamental_from_essential, sampson_epipolar_distance

from lmc_kornia.cli.prepare import prepare
from lmc_kornia.data.datasets.looks import ImageLooks, tone, zoom_image
from lmc_kornia.data.datasets.scenes import ScenesSource, read_scene
from lmc_kornia.data.pipeline.prepared import PreparedPairs
from lmc_kornia.twoview.geometry import essential_from_pose
from tests.helpers import prepare_cfg

H, W = 480, 640
PTS = np.array([[100.3, 80.7], [500.2, 400.6], [320.0, 240.0], [600.5, 50.25], [250.7, 300.2]])


def _blobs(sigma=3.0) -> np.ndarray:
    yy, xx = np.mgrid[:H, :W]
    img = sum(np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2)) for x, y in PTS)
    return (255 * np.clip(img, 0, 1)).astype(np.uint8)


def _centroid(img: np.ndarray, p: np.ndarray, r: int) -> np.ndarray:
    x0, y0 = int(p[0]) - r, int(p[1]) - r
    win = img[y0 : y0 + 2 * r + 1, x0 : x0 + 2 * r + 1].astype(float)
    ys, xs = np.mgrid[y0 : y0 + win.shape[0], x0 : x0 + win.shape[1]]
    return np.array([(xs * win).sum() / win.sum(), (ys * win).sum() / win.sum()])


@pytest.mark.parametrize(
    ("zoom", "at"), [(1.7, (0.3, 0.6)), (2.5, (0.4, 0.3)), (0.6, (0.0, 0.0)), (1.0, (0.5, 0.5))]
)
def test_each_point_lands_where_the_new_intrinsics_put_it(zoom, at):
    """K' = A K: a blob's centre in the changed image is A times its centre before, to 0.05 px
    (the half-pixel terms of A alone are worth 0.2-0.75 px at these zooms)."""
    out, A, (x0, y0, w, h) = zoom_image(_blobs(), zoom, at)
    assert out.shape == ((H, W) if zoom > 1 else (round(H * zoom), round(W * zoom)))
    pred = (A @ np.c_[PTS, np.ones(len(PTS))].T).T[:, :2]
    r = int(12 * max(A[0, 0], 1))
    inside = [p for p in pred if r <= p[0] < out.shape[1] - r and r <= p[1] < out.shape[0] - r]
    assert inside
    for p in inside:
        assert np.abs(_centroid(out, p, r) - p).max() < 0.05
    # the same through ImageLooks.apply with the tones and JPEG off: K' = A K
    looks = ImageLooks(
        prob=1.0, zoom=(zoom, zoom), gamma=(1, 1), contrast=(1, 1), brightness=(0, 0), jpeg_quality=(100, 100)
    )
    K = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
    img2, K2, how = looks.apply(_blobs(), K, "scene/img.jpg")
    p = json.loads(how)
    out2, A2, crop = zoom_image(_blobs(), p["zoom"], p["at"])
    np.testing.assert_array_equal(img2, out2)
    np.testing.assert_allclose(K2, A2 @ K)
    assert p["crop"] == crop and K2[0, 0] == pytest.approx(500.0 * out2.shape[1] / crop[2])


def test_each_image_gets_one_seeded_change_and_prob_zero_leaves_it():
    img, K = _blobs(), np.diag([500.0, 500.0, 1.0])
    looks = ImageLooks(prob=1.0)
    a1, Ka1, h1 = looks.apply(img, K, "s/a.jpg")
    a2, Ka2, h2 = looks.apply(img, K, "s/a.jpg")
    assert h1 == h2 and np.array_equal(a1, a2) and np.array_equal(Ka1, Ka2)  # reproducible from the name
    assert looks.draw("s/b.jpg") != looks.draw("s/a.jpg")
    assert ImageLooks(prob=1.0, seed=1).draw("s/a.jpg") != looks.draw("s/a.jpg")
    assert set(json.loads(h1)) == {"zoom", "at", "gamma", "contrast", "brightness", "jpeg_quality", "crop"}
    b, Kb, hb = ImageLooks(prob=0.0).apply(img, K, "s/a.jpg")
    assert b is img and Kb is K and hb == ""
    share = np.mean([ImageLooks(prob=0.3).draw(f"s/{i}.jpg") is not None for i in range(2000)])
    assert abs(share - 0.3) < 0.04


def test_a_small_image_is_never_cropped_past_its_border():
    out, A, (x0, y0, w, h) = zoom_image(np.zeros((20, 30), np.uint8), 3.0, (1.0, 1.0))
    assert out.shape == (20, 30) and (x0, y0, w, h) == (0, 0, 30, 20) and np.allclose(A, np.eye(3))


def test_tones_are_the_identity_at_rest_and_monotone():
    v = np.arange(256, dtype=np.uint8)[None]
    np.testing.assert_array_equal(tone(v, 1.0, 1.0, 0.0), v)
    for g, c, b in [(0.6, 1.3, 20.0), (1.6, 0.7, -25.0)]:
        assert (np.diff(tone(v, g, c, b)[0].astype(int)) >= 0).all()


@pytest.mark.parametrize(
    ("kw", "named"),
    [
        ({"prob": 1.5}, "augment.prob"),
        ({"zoom": (2.0, 1.0)}, "augment.zoom"),
        ({"jpeg_quality": (0, 50)}, "augment.jpeg_quality"),
        ({"gamma": (1.0,)}, "augment.gamma"),
    ],
)
def test_bad_augment_settings_are_refused_by_name(kw, named):
    with pytest.raises(ValueError, match=named):
        ImageLooks(**kw)


def test_an_augment_that_is_not_a_mapping_is_refused(tmp_path):
    with pytest.raises(ValueError, match="augment must be a mapping"):
        ScenesSource(root=str(tmp_path), augment=0.5)


def test_only_grayscale_uint8_images_are_changed():
    with pytest.raises(ValueError, match="grayscale uint8"):
        ImageLooks(prob=1.0).apply(np.zeros((8, 8, 3), np.uint8), np.eye(3), "k")


@pytest.mark.realdata
def test_changed_scene_pairs_keep_labels_exact_under_the_new_intrinsics(data_dir, tmp_path):
    """Every image zoomed, toned and compressed: the stored K0/K1 are the changed images', under
    which the labelled inliers lie on their epipolar lines; the scene's own K would not do."""
    out = tmp_path / "looks.h5"
    kw = {
        "source": "scenes",
        "root": data_dir / "train_scenes",
        "scenes": "[bundler_et]",
        "selection.max_candidates": "5",
        "selection.min_inlier_ratio": "0.02",
        "selection.min_inliers": "10",
        "+augment.prob": "1.0",
        "+augment.zoom": "[1.5,2.0]",
    }
    res = prepare(prepare_cfg(**kw, output=out))
    assert res["written"] >= 2
    assert prepare(prepare_cfg(**kw, output=out))["skipped"] == 5  # resumable: the same changes
    with pytest.raises(ValueError, match="augment"):
        prepare(prepare_cfg(**{**kw, "+augment.seed": "1"}, output=out))
    scene = read_scene(data_dir / "train_scenes" / "bundler_et")
    ds = PreparedPairs(out)
    for i in range(len(ds)):
        item = ds[i]
        a, b = (item[k].rsplit("/", 1)[1] for k in ("image0", "image1"))
        assert json.loads(item["look0"])["zoom"] >= 1.5 and not np.allclose(item["K0"], scene.K[a])
        E = torch.from_numpy(essential_from_pose(item["R"], item["t"]))[None]
        px = torch.from_numpy(item["pixels"])[None].double()
        inl = item["labels"] > 0

        def med(K0, K1, E=E, px=px, inl=inl):
            F = fundamental_from_essential(E, torch.from_numpy(K0)[None], torch.from_numpy(K1)[None])
            d = sampson_epipolar_distance(px[..., :2], px[..., 2:], F, squared=False)[0].numpy()
            return float(np.median(d[inl]))

        # pixels of images enlarged 1.5-2x: 2 px here is at most 1.3 px of the images as stored
        assert med(item["K0"].astype(np.float64), item["K1"].astype(np.float64)) < 2.0
        assert med(scene.K[a], scene.K[b]) > 10
