"""python -m lmc_kornia.evaluate: pruners on the same pairs, the mismatch-benchmark input."""

from __future__ import annotations

import json
from importlib import resources

import numpy as np
import pytest
import torch

from lmc_kornia import LMCRefiner
from lmc_kornia.cli.evaluate import evaluate
from lmc_kornia.data.datasets.mismatch import MismatchPairs, read_mismatch_mat
from tests.helpers import eval_cfg as _cfg


@pytest.mark.realdata
def test_mismatch_benchmark_oracle_reproduces_the_labels(data_dir, tmp_path):
    root = data_dir / "rs_mismatch_sift"
    out = evaluate(
        _cfg(
            [
                "data=mismatch",
                f"data.root={root}",
                "pruners=[none,oracle,lmf,adalam,ransac_only]",
                f"output_dir={tmp_path}",
                "progress=false",
                "visualize=1",
            ]
        )
    )
    assert out["oracle"]["precision"] == 1.0 and out["oracle"]["recall"] == 1.0 and out["oracle"]["f1"] == 1.0
    assert out["none"]["recall"] == 1.0 and out["none"]["precision"] < 1.0
    for name in ("lmf", "adalam", "ransac_only"):
        assert out[name]["precision"] > out["none"]["precision"], name
    saved = json.loads((tmp_path / "results.json").read_text())
    assert set(saved["results"]) == {"none", "oracle", "lmf", "adalam", "ransac_only"}
    assert len(saved["results"]["lmf"]["per_pair"]) == saved["pairs"] == 28
    assert len(list((tmp_path / "matches").glob("*.png"))) == 5
    px, labels = read_mismatch_mat(root / "mats" / "1.mat")
    assert px.shape[1] == 4 and set(np.unique(labels)) == {-1.0, 1.0}
    item = MismatchPairs(root)[0]
    assert np.abs(item["xs"]).max() <= 1.0 + 1e-3


def test_synthetic_pose_evaluation_with_a_checkpoint(tmp_path):
    ckpt = LMCRefiner(channels=16, clusters=8, num_blocks=1, k_e=8).save_pretrained(tmp_path / "w.pt")
    out = evaluate(
        _cfg(
            [
                f"checkpoint={ckpt}",
                "data.val_size=3",
                "data.n_range=[100,200]",
                "lmf.k_e=16",
                "progress=false",
                f"output_dir={tmp_path}",
            ]
        )
    )
    assert set(out) == {"none", "lmf", "lmcnet"}
    saved = json.loads((tmp_path / "results.json").read_text())
    assert out["none"]["recall"] == 1.0 and "auc@10" in out["none"]
    assert len([p["pose_err"] for p in saved["results"]["lmf"]["per_pair"]]) == 3
    assert (tmp_path / "results.md").read_text().startswith("| pruner |")
    assert (tmp_path / "pose_accuracy.png").stat().st_size > 1000


def test_bad_pruner_and_missing_checkpoint(tmp_path):
    with pytest.raises(ValueError, match=r"unknown pruners \['magic'\]; known: \['adalam', 'gms', 'lmcnet'"):
        evaluate(_cfg(["pruners=[none,magic]", f"output_dir={tmp_path}"]))
    with pytest.raises(ValueError, match="needs checkpoint="):
        evaluate(_cfg(["pruners=[lmcnet]", "checkpoint=null", f"output_dir={tmp_path}"]))


def _pairs_cfg(data_dir, tmp_path, pruners, extra=()):
    fox = data_dir / "nerf_fox_a"
    return _cfg(
        [
            f"pairs_file={fox / 'pairs_with_gt.txt'}",
            f"image_dir={fox}",
            f"pruners=[{','.join(pruners)}]",
            "max_pairs=3",
            "features.resize_max=960",
            "lmf.k_e=64",
            f"cache_dir={tmp_path / 'cache'}",
            f"output_dir={tmp_path / 'out'}",
            "progress=false",
            "visualize=1",
            *extra,
        ]
    )


@pytest.mark.realdata
def test_pairs_pipeline_on_real_images_and_cache_reuse(data_dir, tmp_path):
    out = evaluate(
        _pairs_cfg(data_dir, tmp_path, ["none", "ratio", "mutual", "adalam", "ransac_only", "lmf"])
    )
    for name in ("ransac_only", "lmf"):
        assert out[name]["auc@20"] > 0, name
        # sane precision: clearly above the raw putatives', on a fair share of them
        assert out[name]["precision"] > out["none"]["precision"] + 0.1 and out[name]["kept"] > 50, name
    assert out["ratio"]["precision"] > out["none"]["precision"]
    first = json.loads((tmp_path / "out" / "results.json").read_text())
    lines = (data_dir / "nerf_fox_a" / "pairs_with_gt.txt").read_text().splitlines()[:3]
    images = {name for line in lines for name in line.split()[:2]}
    assert first["stages"]["features"] == {"computed": len(images), "cached": 6 - len(images)}
    assert first["stages"]["matches"] == {"computed": 3, "cached": 0}
    assert (tmp_path / "out" / "pose_accuracy.png").is_file()
    assert len(list((tmp_path / "out" / "matches").glob("000_*.png"))) == 6
    # a new pruner and another estimator: features and matches come from the cache
    again = evaluate(_pairs_cfg(data_dir, tmp_path, ["oracle"], ["estimator.method=usac_magsac"]))
    second = json.loads((tmp_path / "out" / "results.json").read_text())
    assert second["stages"]["features"] == {"computed": 0, "cached": 6}
    assert second["stages"]["matches"] == {"computed": 0, "cached": 3}
    assert again["oracle"]["precision"] == 1.0 and again["oracle"]["recall"] == 1.0
    # the same kept counts from the cached matches as from fresh ones
    kept_none = [p["n"] for p in first["results"]["none"]["per_pair"]]
    assert [p["n"] for p in second["results"]["oracle"]["per_pair"]] == kept_none
    # another matcher is another cache entry
    evaluate(_pairs_cfg(data_dir, tmp_path, ["none"], ["matching.matcher=mnn"]))
    third = json.loads((tmp_path / "out" / "results.json").read_text())
    assert third["stages"]["features"]["computed"] == 0 and third["stages"]["matches"]["computed"] == 3


def test_pairs_input_errors_name_the_file_and_line(tmp_path):
    eye3 = np.eye(3).ravel().astype(str).tolist()
    good = " ".join(["a.png", "b.png", "0", "0", *eye3, *eye3, *np.eye(4).ravel().astype(str)])
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(good + "\n" + "a.png b.png 0 0 1 2 3\n")
    base = [
        f"pairs_file={pairs}",
        f"cache_dir={tmp_path / 'c'}",
        f"output_dir={tmp_path / 'o'}",
        "pruners=[none]",
        "progress=false",
    ]
    with pytest.raises(ValueError, match=rf"{pairs}:2: expected 38 fields"):
        evaluate(_cfg(base))
    pairs.write_text(good + "\n")
    with pytest.raises(FileNotFoundError, match=r"image not found: .*a\.png"):
        evaluate(_cfg(base))
    with pytest.raises(FileNotFoundError, match="pairs file not found"):
        evaluate(_cfg([f"pairs_file={tmp_path / 'none.txt'}", f"output_dir={tmp_path}", "pruners=[none]"]))


def test_pruners_that_need_descriptors_say_so(tmp_path):
    with pytest.raises(ValueError, match=r"pruner 'ratio' needs \['ratio'\].*pairs_file="):
        evaluate(
            _cfg(
                [
                    "pruners=[ratio]",
                    "data.val_size=1",
                    "data.n_range=[100,120]",
                    f"output_dir={tmp_path}",
                    "progress=false",
                ]
            )
        )


def test_robustness_study_adds_outliers_and_reports_them(tmp_path):
    out_dir = tmp_path / "rob"
    evaluate(
        _cfg(
            [
                "+eval_experiment=robustness",
                "pruners=[none,lmf,oracle]",
                "data.val_size=3",
                "data.n_range=[200,300]",
                "data.outlier_ratio=[0.5,0.6]",
                "lmf.k_e=32",
                "robustness.extra_outliers=[0.0,1.0,3.0]",
                f"output_dir={out_dir}",
                "progress=false",
            ]
        )
    )
    rob = json.loads((out_dir / "robustness.json").read_text())
    none = rob["extra_outliers"]["none"]
    # keeping everything: precision falls as outliers are added, recall stays 1
    assert none["0.0"]["precision"] > none["1.0"]["precision"] > none["3.0"]["precision"]
    assert none["3.0"]["recall"] == 1.0 and rob["extra_outliers"]["oracle"]["3.0"]["f1"] == 1.0
    # LMF prunes: it beats keeping everything once outliers dominate
    assert rob["extra_outliers"]["lmf"]["3.0"]["f1"] > none["3.0"]["f1"]
    assert sum(r["pairs"] for r in rob["by_outlier_ratio"]["none"]) == 9
    assert (out_dir / "robustness.png").stat().st_size > 1000


def test_prf_and_extra_outliers_by_hand():
    from lmc_kornia.evaluation.metrics import prf
    from lmc_kornia.evaluation.robustness import with_extra_outliers

    labels = np.array([1, 1, -1, -1, 0, 1.0])
    kept = np.array([1, 0, 1, 0, 1, 1], bool)
    p, r, f = prf(kept, labels)  # scored kept: 1, -1, 1 -> tp 2 of 3 kept, 2 of 3 positives
    assert (p, r) == (2 / 3, 2 / 3) and f == pytest.approx(2 / 3)
    assert prf(np.zeros(6, bool), labels)[0] == 0.0
    rec = {
        "name": "x",
        "norm": "image",
        "xs": np.random.default_rng(0).uniform(-1, 1, (10, 4)),
        "labels": np.ones(10),
    }
    aug = with_extra_outliers(rec, 0.5, np.random.default_rng(1))
    assert (
        aug["xs"].shape == (15, 4)
        and (aug["labels"][10:] == -1).all()
        and (aug["xs"][:10] == rec["xs"]).all()
    )
    lo, hi = rec["xs"].min(0), rec["xs"].max(0)
    assert ((aug["xs"][10:] >= lo) & (aug["xs"][10:] <= hi)).all()


def _pose_err(res, pair):
    from lmc_kornia.evaluation.metrics import pose_error_deg

    return float(
        pose_error_deg(
            torch.from_numpy(res["R"])[None],
            torch.from_numpy(res["t"])[None],
            torch.from_numpy(pair["R"]).double()[None],
            torch.from_numpy(pair["t"]).double()[None],
        )[0]
    )


def test_estimators_and_presets():
    from lmc_kornia.data.datasets.synthetic import sample_pair
    from lmc_kornia.twoview.estimators import OpenCVEstimator, PairPose, preset_threshold

    pair = sample_pair(3)
    good = pair["labels"] > 0
    x = pair["xs"].astype(np.float64)[good]
    for method in ("ransac", "usac_magsac"):
        res = OpenCVEstimator(method, threshold=5e-3)(x[:, :2], x[:, 2:])
        assert res["success"] and _pose_err(res, pair) < 5.0 and res["inliers"].mean() > 0.8, method
    thr, conf = preset_threshold("yfcc", pair["K0"], pair["K1"], pair["hw"], pair["hw"])
    f = pair["K0"][0, 0]
    focal = np.mean([pair["K0"][0, 0], pair["K0"][1, 1], pair["K1"][0, 0], pair["K1"][1, 1]])
    assert conf == 0.99999 and thr == pytest.approx(1.0 / (focal * 1600 / max(pair["hw"])))
    assert thr < 1.0 / f
    assert preset_threshold("sun3d") == (1e-3, 0.99)
    # a record: its calibration picks the threshold, an override wins
    rec = {"norm": "intrinsics", "xs": x, "R": pair["R"], "t": pair["t"], "K0": pair["K0"], "K1": pair["K1"]}
    assert PairPose(OpenCVEstimator(), "sun3d", threshold=5e-3)(rec)["success"]
    # degenerate kept sets (few, identical or collinear points) are failed estimates, never a crash
    est = OpenCVEstimator()
    for pts in (np.zeros((10, 2)), np.tile([[0.1, 0.2]], (7, 1)), np.zeros((3, 2))):
        res = est(pts, pts + 0.01)
        assert not res["success"] and res["R"] is None and res["inliers"].shape == (len(pts),)
    with pytest.raises(ValueError, match="method must be one of"):
        OpenCVEstimator("lo-ransac")
    with pytest.raises(ValueError, match="preset"):
        preset_threshold("kitti")


def test_every_essential_matrix_candidate_is_tried():
    """findEssentialMat returns several E (stacked) for a minimal set: the one with most
    cheirality-consistent inliers is kept, not the first."""
    import cv2

    from lmc_kornia.data.datasets.synthetic import sample_pair
    from lmc_kornia.twoview.estimators import OpenCVEstimator

    pair = sample_pair(5)
    x = pair["xs"].astype(np.float64)[pair["labels"] > 0][:5]  # five points: up to ten solutions
    cv2.setRNGSeed(0)
    E, inl = cv2.findEssentialMat(x[:, :2], x[:, 2:], np.eye(3), method=cv2.RANSAC, prob=0.99, threshold=1e-3)
    cands = [
        cv2.recoverPose(E[k : k + 3], x[:, :2], x[:, 2:], np.eye(3), mask=inl.copy())
        for k in range(0, len(E), 3)
    ]
    goods = [int(c[0]) for c in cands]
    assert len(cands) > 1 and goods[0] < max(goods)  # this pair: the first candidate is not the best
    cv2.setRNGSeed(0)
    res = OpenCVEstimator("ransac", threshold=1e-3, confidence=0.99)(x[:, :2], x[:, 2:])
    np.testing.assert_allclose(res["R"], cands[goods.index(max(goods))][1])


def test_poselib_estimator_on_all_matches():
    poselib = pytest.importorskip("poselib")  # optional: pip install lmc_kornia[poselib]
    from lmc_kornia.data.datasets.synthetic import sample_pair
    from lmc_kornia.twoview.estimators import PoselibEstimator

    assert poselib is not None
    pair = sample_pair(3)
    x = pair["xs"].astype(np.float64)  # ~75 % outliers: the estimator must cope on its own
    res = PoselibEstimator(threshold=5e-3)(x[:, :2], x[:, 2:])
    inl = res["inliers"]
    assert _pose_err(res, pair) < 2.0 and (inl & (pair["labels"] > 0)).sum() > 0.9 * inl.sum()


def test_lmcnet_f_checkpoint_gets_the_descriptor_features(tmp_path):
    conf = {"channels": 16, "clusters": 8, "num_blocks": 1, "k_e": 8}
    conf.update(image_feats_dim=134, geom_feats_dim=2)
    ckpt = LMCRefiner(**conf).save_pretrained(tmp_path / "f.pt")
    base = [
        f"checkpoint={ckpt}",
        "pruners=[lmcnet]",
        "data.val_size=2",
        "data.n_range=[100,150]",
        "progress=false",
        f"output_dir={tmp_path}",
    ]
    out = evaluate(_cfg([*base, "data.features=true"]))
    assert 0.0 <= out["lmcnet"]["recall"] <= 1.0
    # a set without descriptor features: a clear error, not a silent coordinates-only run
    with pytest.raises(ValueError, match=r"needs \['image_feats', 'geom_feats'\]"):
        evaluate(_cfg(base))


def test_every_pruner_is_built_from_its_yaml_and_takes_the_top_level_settings():
    # #28: a pruner is a class and conf/pruner/<name>.yaml; no list or branch to extend
    from lmc_kornia.cli.evaluate import available_pruners, build_pose, build_pruners

    names = available_pruners()
    assert {"none", "oracle", "ratio", "mutual", "adalam", "ransac_only", "lmf", "lmcnet"} <= set(names)
    try:
        import cv2

        has_gms = hasattr(cv2, "xfeatures2d")
    except ImportError:
        has_gms = False
    chosen = [n for n in names if n != "gms" or has_gms]
    cfg = _cfg([f"pruners=[{','.join(chosen)}]", "ratio.threshold=0.7", "lmf.k_e=64", "device=cpu"])
    built = build_pruners(cfg, build_pose(cfg))
    assert list(built) == chosen
    assert built["ratio"].threshold == 0.7 and built["lmf"].kw["k_e"] == 64
    assert built["lmcnet"].refiner.prefilter == "none"  # pose-v2, the default checkpoint
    assert built["ransac_only"].pose is not None


class _FixedPose:
    """A stand-in estimator class built from config: the registry needs no list to extend."""

    def __init__(self, angle_deg: float = 0.0) -> None:
        self.angle = angle_deg

    def __call__(self, x0, x1, threshold=None, confidence=None):
        return {
            "success": True,
            "R": np.eye(3),
            "t": np.array([1.0, 0, 0]),
            "inliers": np.ones(len(x0), bool),
        }


def test_every_estimator_is_built_from_its_yaml_and_a_new_one_needs_only_a_class():
    # #28: conf/estimator/<name>.yaml holds _target_ and the class's settings; eval.yaml the preset
    from lmc_kornia.cli.evaluate import POSE_KEYS, build_pose
    from lmc_kornia.twoview.estimators import OpenCVEstimator, PoselibEstimator

    folder = resources.files("lmc_kornia.conf") / "estimator"
    names = sorted(p.name.removesuffix(".yaml") for p in folder.iterdir() if p.name.endswith(".yaml"))
    assert names == ["poselib", "ransac", "usac_magsac"]
    for name in names:
        cfg = _cfg([f"estimator={name}", "estimator.preset=yfcc", "estimator.threshold=2e-3"])
        try:
            pose = build_pose(cfg)
        except ValueError as err:  # poselib not installed: named, not a TypeError
            assert name == "poselib" and "pip install poselib" in str(err)
            continue
        assert pose.preset == "yfcc" and pose.threshold == 2e-3
        est = pose.estimator
        assert isinstance(est, PoselibEstimator if name == "poselib" else OpenCVEstimator)
        if name != "poselib":
            assert est.method == name and est.max_iters == 10000 and est.seed == 0
    cfg = _cfg([])
    cfg.estimator = {
        **{k: cfg.estimator[k] for k in POSE_KEYS},
        "_target_": f"{__name__}._FixedPose",
        "angle_deg": 3,
    }
    pose = build_pose(cfg)
    assert isinstance(pose.estimator, _FixedPose) and pose.estimator.angle == 3
    with pytest.raises(ValueError, match="unexpected keyword argument 'iters'"):
        build_pose(_cfg(["+estimator.iters=5"]))


class _SeededPose:
    """A stand-in seeded estimator: its rotation error (degrees) is its seed, so that each repeat's
    AUC is known."""

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed

    def __call__(self, x0, x1, threshold=None, confidence=None, seed=None):
        import cv2

        seed = self.seed if seed is None else seed
        R = cv2.Rodrigues(np.array([0.0, 0.0, np.deg2rad(seed)]))[0]
        return {"success": True, "R": R, "t": np.array([1.0, 0, 0]), "inliers": np.ones(len(x0), bool)}


def test_estimator_repeats_average_the_pose_auc_over_seeds():
    """estimator.repeats=n: n estimates per pair with seeds seed..seed+n-1; AUC and mAP are the mean
    over them (a less noisy selection measure), pose_err stays the first seed's."""
    from lmc_kornia.evaluation.report import score_pruners, summarize
    from lmc_kornia.twoview.estimators import OpenCVEstimator, PairPose, PoselibEstimator
    from lmc_kornia.twoview.metrics import pose_auc

    rec = {
        "name": "p",
        "norm": "intrinsics",
        "xs": np.random.default_rng(0).uniform(-0.5, 0.5, (50, 4)),
        "R": np.eye(3),
        "t": np.array([1.0, 0.0, 0.0]),
    }
    keep_all = {"none": lambda r: np.ones(len(r["xs"]), bool)}
    pose = PairPose(_SeededPose(seed=2), repeats=3)
    assert pose.seeds() == [2, 3, 4]
    rows = score_pruners([rec, dict(rec, name="q")], keep_all, pose)["none"]["per_pair"]
    assert [r["pose_errs"] for r in rows] == [pytest.approx([2.0, 3.0, 4.0], abs=1e-6)] * 2
    assert rows[0]["pose_err"] == pytest.approx(2.0, abs=1e-6) and pose.estimator.seed == 2
    summary = summarize(rows)
    expected = np.mean([pose_auc([e, e])[1] for e in (2.0, 3.0, 4.0)])
    assert summary["auc@10"] == pytest.approx(expected, abs=1e-6) and summary["pose_repeats"] == 3
    assert summary["auc@10_std"] > 0
    one = summarize(score_pruners([rec], keep_all, PairPose(_SeededPose(seed=2)))["none"]["per_pair"])
    assert one["auc@10"] == pytest.approx(pose_auc([2.0])[1], abs=1e-6) and "pose_repeats" not in one
    with pytest.raises(ValueError, match="repeats must be >= 1"):
        PairPose(OpenCVEstimator(), repeats=0)
    with pytest.raises(ValueError, match="needs an estimator with a seed"):
        PairPose(OpenCVEstimator(seed=None), repeats=2)
    unseeded = PoselibEstimator.__new__(PoselibEstimator)  # no poselib needed to be refused
    with pytest.raises(ValueError, match="PoselibEstimator has none"):
        PairPose(unseeded, repeats=2)
    assert build_pose_repeats(["estimator.repeats=4"]) == 4


def test_opencv_estimator_seeds_are_different_draws_of_ransac():
    """OpenCV's RANSAC seeds its own generator alike on every call (cv2.setRNGSeed does not reach it):
    seed 0 is the matches as given, a seed s > 0 their permutation s, so repeats are real draws."""
    import cv2

    from lmc_kornia.twoview.estimators import OpenCVEstimator

    rng = np.random.default_rng(0)
    x0 = rng.uniform(-0.5, 0.5, (300, 2))
    x1 = x0 + [0.05, 0.0] + rng.normal(0, 2e-3, (300, 2))
    x1[:150] = rng.uniform(-0.5, 0.5, (150, 2))  # the first half outliers
    cv2.setRNGSeed(123)
    plain = OpenCVEstimator(seed=None)(x0, x1)
    np.testing.assert_array_equal(OpenCVEstimator(seed=0)(x0, x1)["R"], plain["R"])
    draws = [OpenCVEstimator(seed=s)(x0, x1) for s in (1, 2, 3)]
    assert len({d["R"].tobytes() for d in draws}) > 1  # not one estimate three times
    for d in (plain, *draws):  # inliers in the caller's order: the second half
        assert d["success"] and d["inliers"][150:].sum() > 70 and d["inliers"][:150].sum() < 10


def build_pose_repeats(overrides):
    from lmc_kornia.cli.evaluate import build_pose

    return build_pose(_cfg(overrides)).repeats
