"""OANet HDF5 dumps (data=yfcc|sun3d): a tiny file in the OANet schema, made here, trains a few steps."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from lmc_kornia.data import OANetDataModule, OANetPairs, SyntheticConfig, sample_pair
from lmc_kornia.twoview.epipolar import symmetric_epipolar_distance
from lmc_kornia.twoview.geometry import essential_from_pose, point_to_line_distance
from tests.helpers import run_steps, train_cfg


def write_dump(
    path: Path, n_pairs: int, seed: int = 0, drop: str | None = None, bad_shape: bool = False
) -> None:
    import torch

    groups = ["xs", "ys", "Rs", "ts", "ratios", "mutuals", "cx1s", "cy1s", "cx2s", "cy2s", "f1s", "f2s"]
    with h5py.File(path, "w") as f:
        g = {name: f.create_group(name) for name in groups if name != drop}
        for i in range(n_pairs):
            it = sample_pair(seed * 1000 + i, SyntheticConfig(n_range=(80, 150)))
            xs = it["xs"].astype(np.float64)
            e = essential_from_pose(it["R"], it["t"])
            t = torch.from_numpy(xs)[None]
            ys = symmetric_epipolar_distance(t[..., :2], t[..., 2:], torch.from_numpy(e)[None])[0].numpy()
            k = str(i)
            data = {
                "xs": xs[None] if not bad_shape else xs[None, :, :3],
                "ys": ys[:, None],
                "Rs": it["R"],
                "ts": it["t"][:, None],
                "ratios": np.ones((len(xs), 1)),
                "mutuals": np.ones((len(xs), 1)),
                "cx1s": np.zeros(1),
                "cy1s": np.zeros(1),
                "cx2s": np.zeros(1),
                "cy2s": np.zeros(1),
                "f1s": np.ones(1),
                "f2s": np.ones(1),
            }
            for name, grp in g.items():
                grp.create_dataset(k, data=np.asarray(data[name], dtype=np.float32))


@pytest.fixture
def dumps(tmp_path):
    for i, split in enumerate(("train", "val", "test")):
        write_dump(tmp_path / f"yfcc-sift-2000-{split}.hdf5", 4, seed=i)
    return tmp_path


def test_reader_labels_and_virtual_matches(dumps):
    ds = OANetPairs(dumps / "yfcc-sift-2000-train.hdf5")
    assert len(ds) == 4
    item = ds[0]
    assert item["xs"].shape[1] == 4 and item["virtual"].shape == (400, 4)
    ref = OANetPairs(dumps / "yfcc-sift-2000-train.hdf5", label_rule="reference")[0]
    # both rules agree on the clean synthetic inliers/outliers for most rows
    assert (item["labels"] == ref["labels"]).mean() > 0.9
    e = essential_from_pose(item["R"], item["t"])
    assert point_to_line_distance(item["virtual"].astype(np.float64), e).max() < 1e-4  # float32 storage


def test_trains_a_few_steps_through_data_yfcc(dumps, tmp_path):
    summary = run_steps(["data=yfcc", f"data.root={dumps}", "data.num_workers=0"], tmp_path / "run", 3)
    assert summary["global_step"] == 3 and "f1" in summary["model"]


def test_experiment_yfcc_composes():
    cfg = train_cfg(["+experiment=yfcc", "data.root=/nowhere"])
    assert cfg.data._target_.endswith("OANetDataModule") and cfg.trainer.max_steps == 500_000
    assert train_cfg(["+experiment=sun3d"]).data.name == "sun3d"


def test_errors_name_file_and_key(tmp_path):
    with pytest.raises(FileNotFoundError, match="yfcc-sift-2000-train.hdf5"):
        OANetDataModule(root=str(tmp_path)).dataset("train")
    write_dump(tmp_path / "nors.hdf5", 2, drop="Rs")
    with pytest.raises(KeyError, match=r"nors.hdf5: missing group 'Rs'"):
        OANetPairs(tmp_path / "nors.hdf5")
    write_dump(tmp_path / "bad.hdf5", 2, bad_shape=True)
    with pytest.raises(ValueError, match=r"bad.hdf5: xs/0 must have shape"):
        OANetPairs(tmp_path / "bad.hdf5")[0]
    with pytest.raises(ValueError, match="data.root"):
        OANetDataModule(root=None)
    with pytest.raises(ValueError, match="label_rule"):
        OANetPairs(tmp_path / "bad.hdf5", label_rule="magic")


def test_evaluate_reads_the_oanet_test_dump(dumps, tmp_path):
    from lmc_kornia.cli.evaluate import evaluate
    from tests.helpers import eval_cfg

    cfg = eval_cfg(
        [
            "data=yfcc",
            f"data.root={dumps}",
            "pruners=[none,oracle,lmf]",
            "lmf.k_e=16",
            f"output_dir={tmp_path / 'ev'}",
            "progress=false",
        ]
    )
    out = evaluate(cfg)
    # the test dump's 4 pairs, with poses: AUC for every pruner, the labels' own P/R for the oracle
    assert out["oracle"]["precision"] == 1.0 and out["oracle"]["recall"] == 1.0
    assert all("auc@20" in out[p] for p in ("none", "oracle", "lmf"))
    assert out["oracle"]["auc@20"] >= out["none"]["auc@20"]
