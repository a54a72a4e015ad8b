"""Training: configs, fast_dev_run of every experiment, sweeps, learning, resuming."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch

from lmc_kornia import LMCRefiner
from lmc_kornia.cli.train import run
from lmc_kornia.data import SyntheticDataModule
from lmc_kornia.training.module import LMCLightningModule, step_decay
from tests.helpers import CONF, ROOT, TINY, TINY_FILES, quiet_trainer, tiny_cache, train_cfg

EXPERIMENTS = sorted(p.stem for p in (CONF / "experiment").glob("*.yaml"))
# the shipped weights' recipes: they train on prepared caches
WEIGHT_EXPERIMENTS = {
    "pose_v1",
    "pose_sift_v1",
    "dynamic_v1",
    "pose_v2",
    "pose_sift_v2",
    "pose_sift_v3",
    "pose_v3",
    "pose_v3_aug",
    "pose_v3_fast",
    "pose_v3_lg",
    "pose_v3_li",
    "pose_v3_pf",
    "pose_v3_prune",
    "pose_v3_rot",
    "pose_v3_tone",
    "pose_v3_wb",
}


def test_every_experiment_is_there():
    expected = {
        "ablation_baseline",
        "ablation_cr",
        "ablation_full",
        "ablation_ke16",
        "ablation_ke32",
        "ablation_ke64",
        "ablation_solve",
        "lmcnet_f",
        "yfcc",
        "sun3d",
        "detrac",
        "pose_v1",
        "pose_sift_v1",
        "dynamic_v1",
        "pose_v2",
        "pose_sift_v2",
    }
    assert expected <= set(EXPERIMENTS)


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_experiment_composes_and_fast_dev_runs(experiment, tmp_path):
    # the dataset experiments (yfcc, sun3d, detrac) train on synthetic pairs here: no datasets in CI;
    # the shipped weights' recipes train on tiny prepared caches of synthetic pairs
    if experiment in WEIGHT_EXPERIMENTS:
        cache = tiny_cache(tmp_path / "c.h5", "detrac" if experiment == "dynamic_v1" else "pairs")
        data = [f"data.train=[{cache}]", f"data.val={cache}", f"data.test={cache}", "data.num_workers=0"]
        if experiment in ("pose_v1", "dynamic_v1"):  # the recipes that mix in synthetic pairs
            data += ["data.synthetic.size=2", "data.synthetic.n_range=[60,80]"]
        tiny = TINY_FILES
        if experiment == "pose_v3_prune":  # heads after blocks 1-3 need four blocks
            tiny = [*TINY_FILES, "model.num_blocks=4"]
    else:
        data, tiny = ["data=synthetic"], TINY
    cfg = train_cfg([f"+experiment={experiment}", *data, "+trainer.fast_dev_run=true", *tiny], tmp_path)
    assert cfg.task_name == experiment
    if experiment.startswith("ablation_ke"):
        assert cfg.model.k_e == int(experiment.removeprefix("ablation_ke"))
    out = run(cfg)
    assert out["fast_dev_run"] and out["global_step"] == 1


def test_cfg_job_prints_config_in_a_subprocess():
    res = subprocess.run(
        [sys.executable, "-m", "lmc_kornia.train", "+experiment=ablation_ke16", "--cfg", "job"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    assert "k_e: 16" in res.stdout and "task_name: ablation_ke16" in res.stdout


def test_sweep_makes_one_run_directory_per_experiment(tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "lmc_kornia.train",
        "-m",
        "+experiment=ablation_ke16,ablation_ke32,ablation_ke64",
        "+trainer.fast_dev_run=true",
        f"hydra.sweep.dir={tmp_path}",
        *TINY,
    ]
    subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=True)
    runs = sorted(p.name for p in tmp_path.iterdir() if p.is_dir())
    assert len(runs) == 3 and all(any(f"ablation_ke{k}" in r for r in runs) for k in (16, 32, 64))


def test_quick_run_writes_checkpoint_refiner_and_summary(tmp_path):
    cfg = train_cfg([*TINY, "trainer.max_steps=6", "trainer.val_check_interval=3"], tmp_path)
    summary = run(cfg)
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["global_step"] == 6 and "f1" in saved["model"] and "f1" in saved["lmf"]
    assert "f1" in saved["test"]["model"] and "f1" in saved["test"]["lmf"]
    assert summary["model"] == saved["model"]
    ref = LMCRefiner.from_pretrained(tmp_path / "lmc_refiner.pt")
    assert ref.normalization == "intrinsics" and ref.net.conf["channels"] == 16
    # #27: the threshold is tuned on the validation pairs by default (0.95 kept ~12 % of the recall)
    best = max(saved["threshold_val_f1"], key=saved["threshold_val_f1"].get)
    assert ref.threshold == saved["threshold"] == float(best)
    assert (tmp_path / "csv").is_dir() and (tmp_path / "tensorboard").is_dir()
    # the best checkpoint as a refiner: the network the run shipped, at a threshold of choice
    from lmc_kornia.training import refiner_from_checkpoint

    again = refiner_from_checkpoint(saved["best_checkpoint"], threshold=0.5)
    assert again.threshold == 0.5 and again.normalization == "intrinsics"
    for k, v in ref.net.state_dict().items():
        assert torch.equal(again.net.state_dict()[k], v), k
    with pytest.raises(ValueError, match="not a training checkpoint"):
        refiner_from_checkpoint(tmp_path / "lmc_refiner.pt")


def test_training_pairs_carry_virtual_matches_only_when_the_geometric_loss_can_start(tmp_path):
    from lmc_kornia.cli.train import _virtual_only_if_used, geometric_loss_in_run

    def decide(*overrides: str) -> bool:
        cfg = train_cfg(list(overrides), tmp_path)
        dm = SyntheticDataModule(val_size=2, train_virtual="data.train_virtual=false" not in overrides)
        _virtual_only_if_used(dm, cfg)
        assert dm.train_virtual == geometric_loss_in_run(cfg)
        return dm.train_virtual

    assert not decide()  # the quick profile: 400 steps, the loss from step 20,000
    assert decide("loss.geom_loss_start=399")
    assert not decide("loss.geom_loss_start=400")
    assert not decide("loss.geom_loss_start=0", "loss.geom_loss_weight=0")
    assert decide("trainer.max_steps=-1")
    with pytest.raises(ValueError, match="train_virtual=false, but the geometric loss starts at step 0"):
        decide("loss.geom_loss_start=0", "data.train_virtual=false")


def test_tune_threshold_picks_the_best_validation_f1():
    from lmc_kornia.cli.train import tune_threshold
    from lmc_kornia.training.module import LMCLightningModule

    module = LMCLightningModule(model={"channels": 8, "clusters": 4, "num_blocks": 1, "k_e": 4})
    # probabilities 0.97 on the inliers, 0.9 on half the outliers, 0.1 on the rest
    probs = torch.tensor([[0.97, 0.97, 0.9, 0.1, 0.9, 0.1]])
    batch = {
        "xs": torch.zeros(1, 6, 4),
        "mask": torch.ones(1, 6, dtype=torch.bool),
        "labels": torch.tensor([[1.0, 1, -1, -1, -1, -1]]),
    }
    module.forward = lambda b: torch.logit(probs)  # type: ignore[method-assign]
    best, f1 = tune_threshold(module, [batch], grid=(0.5, 0.95))
    assert best == 0.95 and f1["0.95"] == 1.0 and f1["0.5"] == pytest.approx(2 * 0.5 / 1.5)


def test_tune_threshold_scores_pairs_as_the_evaluation_does():
    # one convention with lmc_kornia.evaluate: padding and unlabelled matches are ignored, and a
    # pair without inliers scores F1 = 1 when nothing is kept (0 before the two were unified)

    from lmc_kornia.cli.train import tune_threshold
    from lmc_kornia.evaluation.metrics import prf
    from lmc_kornia.training.module import LMCLightningModule

    module = LMCLightningModule(model={"channels": 8, "clusters": 4, "num_blocks": 1, "k_e": 4})
    probs = torch.tensor([[0.97, 0.6, 0.9, 0.1, 0.99, 0.99], [0.6, 0.6, 0.1, 0.1, 0.5, 0.5]])
    batch = {
        "xs": torch.zeros(2, 6, 4),
        "mask": torch.tensor([[True] * 4 + [False] * 2, [True] * 6]),
        "labels": torch.tensor([[1.0, 1, -1, 0, 1, 1], [-1.0, -1, -1, -1, 0, -1]]),
    }
    module.forward = lambda b: torch.logit(probs)  # type: ignore[method-assign]
    grid = (0.5, 0.7, 0.95)
    best, f1 = tune_threshold(module, [batch], grid=grid)
    for t in grid:
        expected = [
            prf(probs[i].numpy()[m] > t, batch["labels"][i].numpy()[m])[2]
            for i, m in enumerate(batch["mask"].numpy())
        ]
        assert f1[str(t)] == pytest.approx(np.mean(expected))
    # first pair (rows 0-3): 0.5 keeps 2 tp + 1 fp, 0.7 keeps 1 tp + 1 fp, 0.95 keeps 1 tp;
    # second pair (no inliers): 0.5 keeps two outliers (F1 0), 0.7 and 0.95 keep nothing (F1 1).
    # The old convention scored the second pair 0 at every threshold and picked 0.5.
    assert f1["0.5"] == pytest.approx((0.8 + 0.0) / 2)
    assert f1["0.7"] == pytest.approx((0.5 + 1.0) / 2)
    assert f1["0.95"] == pytest.approx((2 / 3 + 1.0) / 2)
    assert best == 0.95


class _Record(L.Callback):
    def __init__(self) -> None:
        self.losses: list[float] = []
        self.start_step: int | None = None

    def on_train_start(self, trainer, module):
        self.start_step = trainer.global_step

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
        self.losses.append(float(outputs["loss"]))


@pytest.mark.slow
def test_a_few_hundred_steps_lower_loss_and_raise_f1():
    L.seed_everything(0)
    dm = SyntheticDataModule(batch_size=4, val_size=8, n_range=(150, 300), outlier_ratio=(0.5, 0.8))
    module = LMCLightningModule(
        model=dict(channels=32, clusters=16, num_blocks=2, k_e=16), threshold=0.5, geom_loss_start=10**9
    )
    rec = _Record()
    trainer = quiet_trainer(250, 250, limit_val_batches=2, callbacks=[rec])
    f1_before = trainer.validate(module, datamodule=dm, verbose=False)[0]["val/f1"]
    trainer.fit(module, datamodule=dm)
    f1_after = trainer.validate(module, datamodule=dm, verbose=False)[0]["val/f1"]
    first, last = sum(rec.losses[:20]) / 20, sum(rec.losses[-20:]) / 20
    assert last < 0.8 * first, (first, last)
    assert f1_after > f1_before + 0.1, (f1_before, f1_after)


def _train_subprocess(run_dir, overrides, tmp_path, timeout=600):
    """``python -m lmc_kornia.train`` in a subprocess (from the repository root, so that the
    callbacks of tests.helpers can be named in overrides); returns its exit status and output.
    It runs in a session of its own: a signal to its process group reaches only it."""
    cmd = [sys.executable, "-m", "lmc_kornia.train", f"hydra.run.dir={run_dir}", *TINY, *overrides]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run(
        cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env, start_new_session=True
    )
    return res.returncode, res.stdout[-3000:] + res.stderr[-3000:]


RESUME = [
    "trainer.max_steps=12",
    "trainer.val_check_interval=4",
    "callbacks.last_checkpoint.every_n_train_steps=0",
]


def _record(path):
    return ["+callbacks.record._target_=tests.helpers.RecordBatches", f"+callbacks.record.path={path}"]


@pytest.mark.slow
def test_killed_run_resumes_from_its_last_step_with_the_same_best_score_and_batches(tmp_path):
    from tests.helpers import read_batches

    # reference: the same 12 steps without interruption (validation at 4, 8, 12)
    full = run(train_cfg([*TINY, *RESUME, *_record(tmp_path / "full.jsonl")], tmp_path / "full"))
    # killed (SIGKILL) at the start of step 8, i.e. right after the validation at step 8
    rc, out = _train_subprocess(
        tmp_path / "killed",
        [*RESUME, "+callbacks.kill._target_=tests.helpers.KillAt", "+callbacks.kill.step=8"],
        tmp_path,
    )
    assert rc == -signal.SIGKILL, out
    last = tmp_path / "killed" / "checkpoints" / "last.ckpt"
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 8
    # resumed into a new run directory
    cfg = train_cfg(
        [*TINY, *RESUME, f"ckpt_path={last}", *_record(tmp_path / "resumed.jsonl")], tmp_path / "resumed"
    )
    resumed = run(cfg)
    seen, ref = read_batches(tmp_path / "resumed.jsonl"), read_batches(tmp_path / "full.jsonl")
    assert sorted(seen) == [8, 9, 10, 11]  # no step lost, none repeated
    assert all(seen[s] == ref[s] for s in seen)  # the same data stream
    assert resumed["global_step"] == full["global_step"] == 12
    assert resumed["best_score"] == pytest.approx(full["best_score"], abs=1e-6)
    assert Path(resumed["best_checkpoint"]).name == Path(full["best_checkpoint"]).name


def _best_state(ckpt_path):
    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=True)
    (state,) = (v for k, v in ckpt["callbacks"].items() if k.startswith("BestCheckpoint"))
    return ckpt["global_step"], state


def _refiner_state(run_dir):
    return LMCRefiner.from_pretrained(Path(run_dir) / "lmc_refiner.pt").net.state_dict()


#: periodic last.ckpt writes at every validation step (the default 100/100, scaled down)
EVERY_VALIDATION = [*RESUME[:2], "callbacks.last_checkpoint.every_n_train_steps=4"]


@pytest.mark.slow
def test_a_periodic_resume_point_on_a_validation_step_is_written_after_that_validation(tmp_path):
    # R1: last.ckpt written at the end of batch 4, before its validation, resumed past that
    # validation: its best (the run's first) was forgotten and another run's refiner shipped
    full = run(train_cfg([*TINY, *EVERY_VALIDATION], tmp_path / "full"))
    rc, out = _train_subprocess(
        tmp_path / "killed",
        [*EVERY_VALIDATION, "+callbacks.kill._target_=tests.helpers.KillAt", "+callbacks.kill.step=6"],
        tmp_path,
    )
    assert rc == -signal.SIGKILL, out
    last = tmp_path / "killed" / "checkpoints" / "last.ckpt"
    step, best = _best_state(last)
    assert step == 4 and best["best_model_score"] is not None  # the validation at step 4 is in it
    assert Path(best["best_model_path"]).is_file()
    resumed = run(train_cfg([*TINY, *EVERY_VALIDATION, f"ckpt_path={last}"], tmp_path / "resumed"))
    assert resumed["best_score"] == pytest.approx(full["best_score"], abs=1e-6)
    assert Path(resumed["best_checkpoint"]).name == Path(full["best_checkpoint"]).name
    a, b = _refiner_state(tmp_path / "full"), _refiner_state(tmp_path / "resumed")
    assert all(torch.equal(a[k], b[k]) for k in a)  # the uninterrupted run's refiner


@pytest.mark.slow
def test_sigterm_in_the_final_validation_then_the_documented_resume_finishes_the_run(tmp_path):
    # R1: last.ckpt of the final step held the best path of before that validation, which the
    # validation's better checkpoint then deleted: the resume failed with FileNotFoundError
    kill = ["+callbacks.kill._target_=tests.helpers.KillAt", "+callbacks.kill.step=12"]
    kill += [f"+callbacks.kill.signal={int(signal.SIGTERM)}", "+callbacks.kill.in_validation=true"]
    rc, out = _train_subprocess(tmp_path / "run", [*EVERY_VALIDATION, *kill], tmp_path)
    assert rc in (0, 128 + signal.SIGTERM), out
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    step, best = _best_state(last)
    assert step == 12 and Path(best["best_model_path"]).is_file()
    rc, out = _train_subprocess(tmp_path / "run", [*EVERY_VALIDATION, f"ckpt_path={last}"], tmp_path)
    assert rc == 0, out
    assert (tmp_path / "run" / "lmc_refiner.pt").is_file() and (tmp_path / "run" / "summary.json").is_file()


@pytest.mark.slow
def test_resuming_a_copied_last_ckpt_whose_run_is_gone_keeps_its_own_best(tmp_path, caplog):
    # R4: the old best checkpoint's path was kept, and the run failed at its end on loading it
    run(train_cfg([*TINY, "trainer.max_steps=8", *RESUME[1:]], tmp_path / "first"))
    copy = tmp_path / "copied.ckpt"
    shutil.copy(tmp_path / "first" / "checkpoints" / "last.ckpt", copy)
    shutil.rmtree(tmp_path / "first")
    with caplog.at_level("WARNING"):
        resumed = run(train_cfg([*TINY, *RESUME, f"ckpt_path={copy}"], tmp_path / "resumed"))
    assert "is gone" in caplog.text
    assert resumed["global_step"] == 12 and Path(resumed["best_checkpoint"]).is_file()
    assert (tmp_path / "resumed" / "lmc_refiner.pt").is_file()


def test_an_error_inside_a_step_keeps_the_resume_point_of_the_last_boundary(tmp_path):
    # R15: the state was saved mid-batch, after the failing batch was drawn: one batch ahead
    cfg = [
        *TINY,
        *EVERY_VALIDATION,
        "+callbacks.fail._target_=tests.helpers.FailAt",
        "+callbacks.fail.step=6",
    ]
    with pytest.raises(RuntimeError, match="inside step 6"):
        run(train_cfg(cfg, tmp_path / "run"))
    step, _ = _best_state(tmp_path / "run" / "checkpoints" / "last.ckpt")
    assert step == 4  # the write after the validation at step 4, not a state inside step 6


@pytest.mark.slow
def test_a_resume_with_other_settings_is_named_and_recorded(tmp_path, caplog):
    # R10: a resume with another model.k_e, batch size or seed ran silently
    run(train_cfg([*TINY, "trainer.max_steps=4", "trainer.val_check_interval=4"], tmp_path / "a"))
    last = tmp_path / "a" / "checkpoints" / "last.ckpt"
    with caplog.at_level("WARNING"):
        out = run(
            train_cfg(
                [*TINY, "trainer.max_steps=6", "trainer.val_check_interval=2", "seed=3", f"ckpt_path={last}"],
                tmp_path / "b",
            )
        )
    assert "resumed with other settings" in caplog.text and "seed: 0 -> 3" in caplog.text
    meta = LMCRefiner.from_pretrained(tmp_path / "b" / "lmc_refiner.pt").meta
    assert (
        meta["resumed_with_changes"]["seed"] == [0, 3] and "trainer.max_steps" in meta["resumed_with_changes"]
    )
    assert out["global_step"] == 6


#: a long run that SIGTERMs itself at the start of step 5 (no periodic checkpoint)
SIGTERM_AT_5 = [
    "trainer.max_steps=100000",
    "trainer.val_check_interval=1000",
    "callbacks.last_checkpoint.every_n_train_steps=0",
    "+callbacks.kill._target_=tests.helpers.KillAt",
    "+callbacks.kill.step=5",
    f"+callbacks.kill.signal={int(signal.SIGTERM)}",
]


@pytest.mark.slow
def test_sigterm_saves_a_resumable_checkpoint_and_exits_143(tmp_path):
    rc, out = _train_subprocess(tmp_path / "run", SIGTERM_AT_5, tmp_path)
    assert rc == 128 + signal.SIGTERM, out
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    step = torch.load(last, map_location="cpu", weights_only=True)["global_step"]
    assert step == 6  # the batch running when the signal came was finished, then saved
    rec = _Record()
    cfg = train_cfg(
        [*TINY, f"ckpt_path={last}", "trainer.max_steps=8", "trainer.val_check_interval=1000"],
        tmp_path / "resumed",
    )
    from hydra.utils import instantiate

    module = LMCLightningModule(model=dict(cfg.model), lmf=None)
    trainer = instantiate(cfg.trainer, callbacks=[rec], logger=False, enable_checkpointing=False)
    trainer.fit(module, datamodule=instantiate(cfg.data), ckpt_path=str(last))
    assert rec.start_step == 6 and trainer.global_step == 8


@pytest.mark.slow
def test_sigterm_to_the_whole_process_group_with_workers_still_exits_143(tmp_path):
    # a scheduler's pre-emption signals every process of the job, the DataLoader workers too:
    # they leave it to the main process, which finishes the batch, saves and exits with 143
    group = ["data.num_workers=1", "+callbacks.kill.group=true", "+callbacks.kill.linger=2.0"]
    overrides = [*SIGTERM_AT_5, *group]
    rc, out = _train_subprocess(tmp_path / "run", overrides, tmp_path)
    assert rc == 128 + signal.SIGTERM, out
    assert "killed by signal" not in out
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 6


def test_resuming_from_a_refiner_weight_says_to_use_init_from(tmp_path):
    from lmc_kornia.cli.train import check_resume_checkpoint

    path = LMCRefiner(channels=8, clusters=4, num_blocks=1).save_pretrained(tmp_path / "lmc_refiner.pt")
    with pytest.raises(ValueError, match="init_from="):
        check_resume_checkpoint(path)
    (tmp_path / "junk.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.ckpt"):
        check_resume_checkpoint(tmp_path / "junk.ckpt")


def test_lr_schedule_matches_reference():
    assert step_decay(199_999, 200_000, 20_000, 0.5, 1e-3, 1e-5) == 1.0
    assert step_decay(200_000, 200_000, 20_000, 0.5, 1e-3, 1e-5) == pytest.approx(0.5)
    assert step_decay(239_999, 200_000, 20_000, 0.5, 1e-3, 1e-5) == pytest.approx(0.25)
    assert step_decay(10**7, 200_000, 20_000, 0.5, 1e-3, 1e-5) == pytest.approx(1e-2)


@pytest.mark.parametrize("script", ["lmc-train", "lmc-eval", "lmc-prepare", "lmc-hloc-filter"])
def test_console_scripts_find_the_packaged_configs(script, tmp_path):
    import shutil

    exe = shutil.which(script) or str(Path(sys.executable).parent / script)
    if not Path(exe).exists():
        pytest.skip(f"{script} is not installed")
    res = subprocess.run([exe, "--cfg", "job"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    if script == "lmc-train":
        assert "_target_: lmc_kornia.data.SyntheticDataModule" in res.stdout
    helped = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert helped.returncode == 0 and "python -m lmc_kornia." in helped.stdout, helped.stderr[-2000:]


def test_repository_conf_is_the_packaged_conf():
    root_conf = Path(__file__).resolve().parents[1] / "conf"
    assert (root_conf / "train.yaml").is_file()
    assert root_conf.resolve() == CONF.resolve()


def test_init_from_copies_matching_tensors_and_widens_the_geometry_embedding(tmp_path):
    from lmc_kornia.cli.train import init_from
    from lmc_kornia.training.module import LMCLightningModule

    conf = {"channels": 8, "clusters": 4, "num_blocks": 1, "k_e": 4}
    src = LMCRefiner(**conf)
    path = src.save_pretrained(tmp_path / "w.pt")
    target = LMCLightningModule(model={**conf, "image_feats_dim": 134, "geom_feats_dim": 2})
    n = init_from(target, str(path))
    theirs, mine = src.net.state_dict(), target.net.state_dict()
    assert n == len(theirs)  # every tensor of the source found a place
    assert torch.equal(mine["predictor.weight"], theirs["predictor.weight"])
    w, v = mine["geom_embed.weight"], theirs["geom_embed.weight"]
    assert torch.equal(w[:, :6], v) and (w[:, 6:] == 0).all()
    assert not any(k.startswith("image_embed") for k in theirs)  # the new embedding stays as built


def _batch(seed=0, n=90, side=True):
    from lmc_kornia.data.datasets.synthetic import SyntheticConfig, sample_pair

    p = sample_pair(seed, SyntheticConfig(mode="static", n_range=(n, n)))
    xs = torch.as_tensor(p["xs"], dtype=torch.float32)[None]
    g = torch.Generator().manual_seed(seed)
    batch = {
        "xs": xs,
        "mask": torch.ones(1, n, dtype=torch.bool),
        "labels": torch.as_tensor(p["labels"])[None],
        "has_pose": torch.zeros(1, dtype=torch.bool),
    }
    if side:
        batch.update(
            ratio=torch.rand(1, n, generator=g), mutual=(torch.rand(1, n, generator=g) > 0.5).float()
        )
    return batch


def test_distillation_adds_the_teachers_loss_and_keeps_the_teacher_out_of_the_checkpoint(tmp_path):
    side = {"side_info": ["ratio", "mutual"]}
    teacher = LMCRefiner(channels=8, clusters=4, num_blocks=2, k_e=4, **side)
    path = teacher.save_pretrained(tmp_path / "teacher.pt")
    conf = {"channels": 8, "clusters": 4, "num_blocks": 1, "k_e": 4, **side}
    plain = LMCLightningModule(model=conf, geom_loss_weight=0.0)
    student = LMCLightningModule(model=conf, geom_loss_weight=0.0, distill_from=str(path), distill_weight=2.0)
    student.net.load_state_dict(plain.net.state_dict())
    batch = _batch()
    with torch.no_grad():
        extra = float(student.model_step(batch, "train")) - float(plain.model_step(batch, "train"))
        from lmc_kornia.training.losses import distillation_loss

        expected = 2.0 * float(
            distillation_loss(student(batch), student._teacher_logits(batch), batch["mask"])
        )
    assert extra == pytest.approx(expected, rel=1e-5) and expected > 0
    assert not any("teacher" in k for k in student.state_dict())
    assert set(student.state_dict()) == set(plain.state_dict())
    assert not any(p.requires_grad for p in student._teacher[0].parameters())
    # the teacher's logits are those of the weight it was loaded from, in eval mode
    from lmc_kornia.model.side import side_tensor

    with torch.no_grad():
        sides = side_tensor(side["side_info"], batch, batch["xs"], batch["mask"])
        ref = teacher.net.eval()(batch["xs"], mask=batch["mask"], side=sides)
    torch.testing.assert_close(student._teacher_logits(batch), ref)


def test_distillation_from_a_teacher_with_other_side_information_is_refused(tmp_path):
    path = LMCRefiner(channels=8, clusters=4, num_blocks=1, k_e=4).save_pretrained(tmp_path / "t.pt")
    conf = {"channels": 8, "clusters": 4, "num_blocks": 1, "k_e": 4, "side_info": ["ratio", "mutual"]}
    with pytest.raises(ValueError, match="side information"):
        LMCLightningModule(model=conf, distill_from=str(path))


def test_distillation_alone_moves_the_students_logits_towards_the_teachers(tmp_path):
    torch.manual_seed(0)
    teacher = LMCRefiner(channels=8, clusters=4, num_blocks=2, k_e=4)
    path = teacher.save_pretrained(tmp_path / "teacher.pt")
    conf = {"channels": 8, "clusters": 4, "num_blocks": 1, "k_e": 4}
    module = LMCLightningModule(model=conf, distill_from=str(path), distill_weight=1.0)
    batch = _batch(side=False)
    batch["labels"] = torch.zeros_like(batch["labels"])  # no labels: the BCE is 0, only the teacher teaches
    from lmc_kornia.training.losses import distillation_loss

    opt = torch.optim.Adam(module.net.parameters(), lr=3e-3)
    target = module._teacher_logits(batch)
    with torch.no_grad():
        before = float(distillation_loss(module(batch), target, batch["mask"]))
    for _ in range(30):
        opt.zero_grad()
        module.model_step(batch, "train").backward()
        opt.step()
    with torch.no_grad():
        after = float(distillation_loss(module(batch), target, batch["mask"]))
    assert after < before - 0.01, (before, after)


def test_a_teacher_on_another_graph_computes_its_own_eigenpairs(tmp_path):
    # the batch's eigenpairs are those of the student's graph; a teacher with another sigma
    # must not be fed them
    teacher = LMCRefiner(channels=8, clusters=4, num_blocks=1, k_e=4, sigma=0.3)
    path = teacher.save_pretrained(tmp_path / "teacher.pt")
    student = LMCLightningModule(
        model={"channels": 8, "clusters": 4, "num_blocks": 1, "k_e": 4}, distill_from=str(path)
    )
    batch = _batch(side=False)
    batch["eigvals"], batch["eigvecs"] = student.net.graph_inputs(batch["xs"], batch["mask"])
    with torch.no_grad():
        ref = teacher.net.eval()(batch["xs"], mask=batch["mask"])
    torch.testing.assert_close(student._teacher_logits(batch), ref)
