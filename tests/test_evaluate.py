"""python -m lmc_kornia.evaluate: pruners on the same pairs, the mismatch-benchmark input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from lmc_kornia import LMCRefiner
from lmc_kornia.data.mismatch import MismatchPairs, read_mismatch_mat
from lmc_kornia.evaluate import evaluate

from .test_train import CONF


def _cfg(overrides):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("eval", overrides=overrides)


@pytest.mark.realdata
def test_mismatch_benchmark_oracle_reproduces_the_labels(data_dir, tmp_path):
    root = data_dir / "rs_mismatch_sift"
    out = evaluate(
        _cfg(["data=mismatch", f"data.root={root}", "pruners=[none,oracle,lmf]", f"output_dir={tmp_path}"])
    )
    assert out["oracle"]["precision"] == 1.0 and out["oracle"]["recall"] == 1.0 and out["oracle"]["f1"] == 1.0
    assert out["none"]["recall"] == 1.0 and out["none"]["precision"] < 1.0
    assert out["lmf"]["precision"] > out["none"]["precision"]
    saved = json.loads((tmp_path / "results.json").read_text())
    assert set(saved["results"]) == {"none", "oracle", "lmf"}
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
                f"output_dir={tmp_path}",
            ]
        )
    )
    assert set(out) == {"none", "lmf", "lmcnet"}
    assert (
        out["none"]["recall"] == 1.0 and "auc@10" in out["none"] and len(out["lmf"]["per_pair_pose_err"]) == 3
    )
    assert (tmp_path / "results.md").read_text().startswith("| pruner |")


def test_bad_pruner_and_missing_checkpoint(tmp_path):
    with pytest.raises(ValueError, match=r"unknown pruners \['magic'\]; known"):
        evaluate(_cfg(["pruners=[none,magic]", f"output_dir={tmp_path}"]))
    with pytest.raises(ValueError, match="needs checkpoint="):
        evaluate(_cfg(["pruners=[lmcnet]", f"output_dir={tmp_path}"]))
