"""In-plane turns of training pairs (data.roll, #25): the geometry stays true, nothing else moves."""

from __future__ import annotations

import numpy as np
import pytest

from lmc_kornia.data import PreparedDataModule
from lmc_kornia.data.pipeline.augment import InPlaneRoll, roll_matrix
from lmc_kornia.data.pipeline.prepared import PreparedPairs
from lmc_kornia.data.pipeline.stream import Draw
from lmc_kornia.twoview.geometry import essential_from_pose
from tests.helpers import tiny_cache


def _residuals(item):
    """|x1ᵀ E x0| of every match under the item's own pose."""
    e = essential_from_pose(item["R"], item["t"])
    xs = item["xs"].astype(np.float64)
    x0 = np.c_[xs[:, :2], np.ones(len(xs))]
    x1 = np.c_[xs[:, 2:], np.ones(len(xs))]
    return np.abs(np.einsum("ni,ij,nj->n", x1, e, x0))


def test_a_rolled_pair_keeps_its_epipolar_geometry_labels_and_side_information(tmp_path):
    cache = tiny_cache(tmp_path / "c.h5", "pairs")
    plain, rolled = PreparedPairs(cache), PreparedPairs(cache, roll=InPlaneRoll(1.0, 180.0))
    moved = 0
    for k in range(6):
        d = Draw(k % 3, k, 0, 0)
        a, b = plain[d], rolled[d]
        inl = a["labels"] > 0
        # the same matches under the turned pose: every residual is the same (up to rounding)
        assert np.allclose(_residuals(a), _residuals(b), atol=1e-5)
        assert 10 * np.median(_residuals(b)[inl]) < np.median(_residuals(b)[~inl])
        for key in ("labels", "ratio", "mutual", "pixels"):
            assert np.array_equal(a[key], b[key])
        assert "eigvecs" not in b
        moved += not np.allclose(a["xs"], b["xs"])
        # the virtual matches lie on the turned geometry
        v = b["virtual"].astype(np.float64)
        e = essential_from_pose(b["R"], b["t"])
        res = np.einsum("ni,ij,nj->n", np.c_[v[:, 2:], np.ones(len(v))], e, np.c_[v[:, :2], np.ones(len(v))])
        assert np.abs(res).max() < 1e-4
    assert moved == 6
    # evaluation indices are never turned
    assert np.array_equal(plain[0]["xs"], rolled[0]["xs"])


def test_roll_matrix_turns_normalised_coordinates_about_the_optical_axis():
    z = roll_matrix(90.0)
    assert np.allclose(z @ [1.0, 0.0, 1.0], [0.0, 1.0, 1.0])
    assert np.allclose(roll_matrix(30.0) @ roll_matrix(-30.0), np.eye(3))


def test_no_turn_leaves_the_item_alone_and_angles_follow_the_probability():
    rng = np.random.default_rng(0)
    off = InPlaneRoll(0.0, 180.0)
    item = {"xs": np.ones((4, 4), np.float32), "R": np.eye(3), "t": np.ones(3)}
    assert off.apply(dict(item), rng)["xs"] is item["xs"]
    half = InPlaneRoll(0.5, 90.0)
    angles = np.array([half.angles(rng) for _ in range(4000)])
    assert 0.45 < float((angles != 0).mean()) < 0.55 and float(np.abs(angles).max()) <= 90.0


@pytest.mark.parametrize(
    ("conf", "message"),
    [
        ({"prob": 1.5}, "prob must be in"),
        ({"max_deg": 270}, "max_deg must be in"),
        ({"angle": 10}, "unknown data.roll options"),
    ],
)
def test_bad_roll_options_are_refused_by_name(conf, message):
    with pytest.raises(ValueError, match=message):
        InPlaneRoll.from_dict(conf)


def test_roll_refuses_an_image_normalised_cache_and_reaches_training_only(tmp_path):
    dynamic = tiny_cache(tmp_path / "d.h5", "detrac")
    with pytest.raises(ValueError, match="data.roll turns K\\^-1 coordinates"):
        PreparedPairs(dynamic, roll=InPlaneRoll())
    cache = tiny_cache(tmp_path / "c.h5", "pairs")
    dm = PreparedDataModule(train=cache, val=cache, roll={"prob": 1.0}, num_workers=0)
    assert dm.dataset("train").roll == InPlaneRoll(1.0, 180.0)
    assert dm.dataset("val").roll is None
