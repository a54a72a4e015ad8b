"""Real posed scenes and COLMAP models as training data (prepare source=scenes|colmap), the inlier mix."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest
import torch
from kornia.geometry.epipolar import fundamental_from_essential, sampson_epipolar_distance

from lmc_kornia.cli.prepare import prepare
from lmc_kornia.data.datasets.colmap import (
    Camera,
    ColmapSource,
    Image,
    Model,
    read_model,
    rotation_to_qvec,
    write_model,
)
from lmc_kornia.data.datasets.scenes import PairSelection, Scene, ScenesSource, candidate_pairs, read_scene
from lmc_kornia.data.pipeline.mix import InlierMix
from lmc_kornia.data.pipeline.prepared import PreparedDataModule, PreparedPairs
from lmc_kornia.data.pipeline.stream import Draw
from lmc_kornia.twoview.geometry import epipolar_labels, essential_from_pose
from lmc_kornia.twoview.io import read_gray
from tests.helpers import cache_contents as _contents
from tests.helpers import prepare_cfg as _cfg

SCENES = ["bundler_et", "mast3r_nle_tower"]
FEW = {"selection.max_candidates": "6"}


def _prepare_scenes(data_dir, out, **kw):
    overrides = {
        "source": "scenes",
        "root": data_dir / "train_scenes",
        "scenes": f"[{','.join(SCENES)}]",
        **FEW,
    }
    return prepare(_cfg(**overrides, output=out, **kw))


@pytest.mark.realdata
def test_scene_pairs_are_labelled_by_the_true_epipolar_geometry(data_dir, tmp_path):
    out = tmp_path / "scenes.h5"
    res = _prepare_scenes(data_dir, out)
    assert res["written"] >= 6 and res["written"] + res["rejected"] == 12
    assert _prepare_scenes(data_dir, out) == {"written": 0, "rejected": 0, "skipped": 12}  # resumable
    scenes = {s: read_scene(data_dir / "train_scenes" / s) for s in SCENES}
    ds = PreparedPairs(out)
    assert ds.normalization == "intrinsics" and {ds[i]["scene"] for i in range(len(ds))} == set(SCENES)
    counts = np.zeros(3)  # labelled inliers under the true pose, camera-to-world poses, R transposed
    for i in range(len(ds)):
        item = ds[i]
        scene = scenes[item["scene"]]
        a, b = (item[k].rsplit("/", 1)[1] for k in ("image0", "image1"))
        T01 = scene.T_cw[b] @ np.linalg.inv(scene.T_cw[a])
        np.testing.assert_allclose(item["R"], T01[:3, :3], atol=1e-5)
        # an independent check (kornia's Sampson distance in pixels under F = K1^-T E K0^-1)
        E = torch.from_numpy(essential_from_pose(T01[:3, :3], T01[:3, 3]))[None]
        F = fundamental_from_essential(
            E, torch.from_numpy(scene.K[a])[None], torch.from_numpy(scene.K[b])[None]
        )
        px = torch.from_numpy(item["pixels"])[None]
        d = sampson_epipolar_distance(px[..., :2], px[..., 2:], F, squared=False)[0].numpy()
        inl = item["labels"] > 0
        assert inl.sum() >= 20 and np.median(d[inl]) < 1.5 and np.median(d[~inl]) > 20
        # a wrong pose convention is caught: camera-to-world poses taken as world-to-camera, or a
        # transposed rotation, leave only the chance matches that fall near a wrong epipolar line
        wrong = np.linalg.inv(scene.T_cw[b]) @ scene.T_cw[a]
        w1 = epipolar_labels(item["pixels"], scene.K[a], scene.K[b], wrong[:3, :3], wrong[:3, 3], 5.0)
        w2 = epipolar_labels(item["pixels"], scene.K[a], scene.K[b], T01[:3, :3].T, T01[:3, 3], 5.0)
        counts += [inl.sum(), (w1 > 0).sum(), (w2 > 0).sum()]
    assert counts[1] < 0.3 * counts[0] and counts[2] < 0.3 * counts[0], counts


def _colmap_model(scene: Scene) -> Model:
    cams, ims = {}, {}
    for i, name in enumerate(scene.images, 1):
        k = scene.K[name]
        h, w = read_gray(scene.image_dir / name).shape
        cams[i] = Camera("PINHOLE", w, h, np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]]))
        T = scene.T_cw[name]
        ims[i] = Image(name, i, rotation_to_qvec(T[:3, :3]), T[:3, 3])
    return Model(cams, ims)


@pytest.mark.realdata
@pytest.mark.parametrize("binary", [True, False], ids=["bin", "txt"])
def test_colmap_model_gives_the_same_pairs_and_labels_as_the_scene(data_dir, tmp_path, binary):
    name = "mast3r_nle_tower"
    scene = read_scene(data_dir / "train_scenes" / name)
    folder = write_model(_colmap_model(scene), tmp_path / "sparse", binary=binary)
    back = read_model(folder, backend="python")
    for im in back.images.values():
        np.testing.assert_allclose(im.T_cw(), scene.T_cw[im.name], atol=1e-9)
        np.testing.assert_allclose(back.cameras[im.camera_id].pinhole()[0], scene.K[im.name], atol=1e-9)
    a, b = tmp_path / "scene.h5", tmp_path / "colmap.h5"
    prepare(_cfg(source="scenes", root=data_dir / "train_scenes", scenes=f"[{name}]", output=a))
    overrides = {"source": "colmap", "sparse": folder, "images": scene.image_dir, "scene_name": name}
    prepare(_cfg(**overrides, output=b))
    ca, cb = _contents(a), _contents(b)
    assert ca.keys() == cb.keys() and len(ca) > 0
    for k in ca:
        np.testing.assert_allclose(ca[k], cb[k], atol=1e-5, err_msg=k)


@pytest.mark.realdata
def test_colmap_covisibility_selects_the_pairs_that_share_points(data_dir, tmp_path):
    scene = read_scene(data_dir / "train_scenes" / "mast3r_nle_tower")
    model = _colmap_model(scene)
    ids = sorted(model.images)
    # images 1-2 share 50 of 100 points, 2-3 share 5, the others nothing
    sets = {
        1: range(0, 100),
        2: range(50, 150),
        3: range(145, 245),
        4: range(1000, 1100),
        5: range(2000, 2100),
    }
    for i in ids:
        pts = np.array(sets[i])
        model.images[i].xys = np.zeros((len(pts), 2))
        model.images[i].point3D_ids = pts
    folder = write_model(model, tmp_path / "sparse")
    src = ColmapSource(
        str(folder), str(scene.image_dir), selection={"overlap": (0.1, 1.0), "rotation_deg": (0, 180)}
    )
    (loaded,) = src.load_scenes()
    pairs = candidate_pairs(loaded, src.selection)
    names = [model.images[i].name for i in ids]
    assert pairs == [(names[0], names[1])]


def _random_model(seed=0) -> Model:
    """Three camera models, five images with shared 3-D points (tracks), one image without any."""
    rng = np.random.default_rng(seed)
    cams = {
        1: Camera("PINHOLE", 640, 480, np.array([500.0, 510.0, 320.5, 240.25])),
        2: Camera("SIMPLE_RADIAL", 1024, 768, np.array([800.0, 512.0, 384.0, -0.05])),
        3: Camera("OPENCV", 800, 600, np.array([700.0, 705.0, 400.0, 300.0, 0.01, -0.02, 1e-3, -2e-3])),
    }
    ims = {}
    for i in range(1, 6):
        q = rng.normal(size=4)
        n = 0 if i == 4 else 40
        ids = rng.choice(np.r_[np.arange(60), -np.ones(30, np.int64)], size=n, replace=False)
        xys = rng.random((n, 2)) * 500
        ims[i * 3] = Image(f"sub/img_{i}.jpg", 1 + i % 3, q / np.linalg.norm(q), rng.normal(size=3), xys, ids)
    return Model(cams, ims)


def test_radial_cameras_give_their_distortion_and_a_wrong_parameter_count_is_named():
    # SIMPLE_RADIAL (COLMAP's default model) raised IndexError: the RADIAL entry was built too
    K, d = Camera("SIMPLE_RADIAL", 100, 80, np.array([90.0, 50.0, 40.0, -0.1])).pinhole()
    np.testing.assert_array_equal(d, [-0.1, 0, 0, 0])
    assert K[0, 0] == K[1, 1] == 90.0 and (K[0, 2], K[1, 2]) == (50.0, 40.0)
    _, d = Camera("RADIAL", 100, 80, np.array([90.0, 50.0, 40.0, -0.1, 0.02])).pinhole()
    np.testing.assert_array_equal(d, [-0.1, 0.02, 0, 0])
    _, d = Camera("FULL_OPENCV", 100, 80, np.arange(12.0)).pinhole()
    np.testing.assert_array_equal(d, np.arange(4.0, 12.0))
    with pytest.raises(ValueError, match="OPENCV has 8 parameters, got 4"):
        Camera("OPENCV", 100, 80, np.ones(4)).pinhole()


@pytest.mark.parametrize("binary", [True, False], ids=["bin", "txt"])
def test_our_colmap_reader_reads_what_pycolmap_reads(binary, tmp_path):
    # #27 item 10: read_model defers to pycolmap when installed; the reader written here (the
    # fallback of a core install) must give the same model
    pytest.importorskip("pycolmap")
    model = _random_model()
    folder = write_model(model, tmp_path / "sparse", binary=binary)
    ours, theirs = read_model(folder, backend="python"), read_model(folder, backend="pycolmap")
    observed = {int(i) for im in model.images.values() for i in im.point3D_ids if i >= 0}
    assert ours.num_points3D == theirs.num_points3D == len(observed)
    assert ours.cameras.keys() == theirs.cameras.keys() == model.cameras.keys()
    for cid, c in ours.cameras.items():
        t = theirs.cameras[cid]
        assert (c.model, c.width, c.height) == (t.model, t.width, t.height)
        np.testing.assert_allclose(c.params, t.params, rtol=1e-12)
        for a, b in zip(c.pinhole(), t.pinhole(), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12)
    assert ours.images.keys() == theirs.images.keys() == model.images.keys()
    for iid, im in ours.images.items():
        t = theirs.images[iid]
        assert (im.name, im.camera_id) == (t.name, t.camera_id)
        np.testing.assert_allclose(im.T_cw(), t.T_cw(), atol=1e-12)
        np.testing.assert_allclose(im.T_cw(), model.images[iid].T_cw(), atol=1e-12)
        np.testing.assert_allclose(im.xys, t.xys, atol=1e-12)
        np.testing.assert_array_equal(im.point3D_ids, t.point3D_ids)
        np.testing.assert_array_equal(im.point3D_ids, model.images[iid].point3D_ids)


def test_colmap_reader_rejects_fisheye_and_missing_models(tmp_path):
    with pytest.raises(FileNotFoundError, match="no COLMAP model"):
        read_model(tmp_path)
    with pytest.raises(ValueError, match="OPENCV_FISHEYE is not supported"):
        Camera("OPENCV_FISHEYE", 10, 10, np.zeros(8)).pinhole()


def test_pair_selection_rejects_bad_ranges():
    with pytest.raises(ValueError, match="rotation_deg"):
        PairSelection(rotation_deg=(30.0, 10.0))
    with pytest.raises(ValueError, match="overlap"):
        PairSelection(overlap=(0.5, 2.0))
    sel = PairSelection(min_inliers=5, min_inlier_ratio=0.1, min_tri_angle_deg=2.0)
    labels = np.r_[np.ones(10), -np.ones(40)]
    assert sel.verdict(labels, np.full(50, 5.0)) is None
    assert "inlier share" in sel.verdict(np.r_[np.ones(10), -np.ones(200)], np.full(210, 5.0))
    assert "triangulation" in sel.verdict(labels, np.full(50, 1.0))
    assert "labelled inliers" in sel.verdict(-np.ones(50), np.full(50, 5.0))


@pytest.mark.realdata
def test_unknown_scene_names_are_refused(data_dir):
    with pytest.raises(ValueError, match=r"unknown scenes \['nope'\]"):
        list(ScenesSource(str(data_dir / "train_scenes"), scenes=["nope"]).jobs())


def _fake_pair(rng, n=600, inliers=0.2):
    labels = np.where(rng.random(n) < inliers, 1.0, -1.0)
    ratio = np.where(labels > 0, rng.uniform(0.3, 0.9, n), rng.uniform(0.6, 1.0, n))
    mutual = np.where(labels > 0, rng.random(n) < 0.8, rng.random(n) < 0.2)
    return labels, ratio, mutual


def test_inlier_mix_spans_raw_to_clean_inputs():
    mix = InlierMix()
    rng = np.random.default_rng(0)
    ratios, modes = [], set()
    for k in range(400):
        labels, ratio, mutual = _fake_pair(np.random.default_rng(k), inliers=rng.uniform(0.05, 0.3))
        keep, mode = mix.select(rng, labels, ratio, mutual)
        assert len(keep) >= mix.min_matches and (np.diff(keep) > 0).all()
        ratios.append((labels[keep] > 0).mean())
        modes.add(mode)
    ratios = np.array(ratios)
    assert modes == {"raw", "ratio", "mutual", "mutual_ratio", "clean"}
    # the configured span: raw putatives down to a few percent, clean sets up to ~98 %
    assert ratios.min() < 0.1 and ratios.max() > 0.95
    assert np.mean(ratios > 0.5) > 0.2 and np.mean(ratios < 0.3) > 0.2
    with pytest.raises(ValueError, match="weights"):
        InlierMix(raw=0, ratio=0, mutual=0, mutual_ratio=0, clean=0)
    with pytest.raises(ValueError, match="unknown inlier mix options"):
        InlierMix.from_dict({"rwa": 1.0})


@pytest.mark.realdata
def test_training_draws_of_a_real_cache_span_the_inlier_ratios(data_dir, tmp_path):
    out = tmp_path / "scenes.h5"
    _prepare_scenes(data_dir, out)
    dm = PreparedDataModule(
        train=str(out), val=str(out), mix={}, max_rows=[100, 300], batch_size=4, num_workers=0
    )
    ds = dm.dataset("train")
    ratios = [(ds[Draw(i % len(ds), i, 0, 0)]["labels"] > 0).mean() for i in range(120)]
    raw = [(ds[i]["labels"] > 0).mean() for i in range(len(ds))]  # evaluation: a fixed regime per pair
    assert min(ratios) < 0.5 * np.median(raw) and max(ratios) > 0.9
    loader = iter(dm.train_dataloader())
    caps = [next(loader)["xs"].shape[1] for _ in range(8)]
    assert all(c <= 300 for c in caps) and len(set(caps)) > 1  # a cap in [100, 300] drawn per batch
    # the validation inputs do not depend on the run's seed, only on data.val_seed
    regimes = [
        [ds_val[i]["regime"] for i in range(len(ds_val))]
        for ds_val in (
            PreparedDataModule(train=str(out), val=str(out), mix={}, num_workers=0, **kw).dataset("val")
            for kw in ({"seed": 0}, {"seed": 1}, {"seed": 0, "val_seed": 1})
        )
    ]
    assert regimes[0] == regimes[1] and regimes[0] != regimes[2]


@pytest.mark.realdata
def test_sharded_prepare_merges_into_the_unsharded_cache(data_dir, tmp_path):
    whole = tmp_path / "whole.h5"
    _prepare_scenes(data_dir, whole, **{"source.chunk": "2"})
    parts = []
    for i in range(3):
        parts.append(tmp_path / f"part{i}.h5")
        _prepare_scenes(data_dir, parts[-1], shard=f"{i}/3", **{"source.chunk": "2"})
    merged = tmp_path / "merged.h5"
    # R11: 2 of 3 shards gave 7 of 10 pairs silently
    with pytest.raises(ValueError, match=r"shards of 3: missing \['1/3'\]"):
        prepare(_cfg(source="scenes", merge=f"[{parts[0]},{parts[2]}]", output=merged))
    assert not merged.exists()
    prepare(_cfg(source="scenes", merge=f"[{','.join(map(str, parts))}]", output=merged))
    a, b = _contents(whole), _contents(merged)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    with h5py.File(whole) as fw, h5py.File(merged) as fm:
        assert sorted(fw["rejected"]) == sorted(fm["rejected"])
        assert fw.attrs["settings"] == fm.attrs["settings"]
    shutil.rmtree(tmp_path / "h", ignore_errors=True)
