"""Table 5 as a sweep: ``+sweep=table5`` trains, resumes after a kill, and the ablation
evaluation turns the runs into one table with the seeds' spread."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from lmc_kornia.cli.train import run
from lmc_kornia.evaluation.ablations import ablation_table, orderings, sweep_runs
from tests.helpers import ROOT, TINY, TINY_FILES, compose, eval_cfg, tiny_cache, train_cfg


def _row(variant, seed, auc10, params=1000):
    return {
        "variant": variant,
        "seed": seed,
        "facts": {"params": params, "steps": 10, "s_per_step": 0.5, "etas": [9.0, 11.0]},
        "sets": {"val": {"auc@5": auc10 / 2, "auc@10": auc10, "auc@20": (1 + auc10) / 2, "f1": 0.5}},
    }


def test_the_table_gives_seed_means_and_spreads_and_judges_the_orderings_by_them():
    rows = [
        _row("ablation_full", 0, 0.50),
        _row("ablation_full", 1, 0.54),
        _row("ablation_baseline", 0, 0.40),
        _row("ablation_baseline", 1, 0.42),
        _row("ablation_cr", 0, 0.43),
        _row("ablation_cr", 1, 0.49),
        _row("ablation_ke64", 0, 0.60),
        _row("ablation_ke64", 1, 0.62),
    ]
    table = ablation_table(rows)
    assert list(table) == [
        "ablation_baseline",
        "ablation_cr",
        "ablation_full",
        "ablation_ke64",
    ]  # paper order
    full = table["ablation_full"]["sets"]["val"]["auc@10"]
    assert full["mean"] == pytest.approx(0.52) and full["spread"] == pytest.approx(0.04)
    assert full["seeds"] == pytest.approx([0.50, 0.54])
    assert table["ablation_full"]["eta_mean"] == pytest.approx(10.0)
    verdicts = {c["claim"]: c["verdict"] for c in orderings(table)["val"]}
    # baseline 0.41 (spread 0.02) < cr 0.46 (spread 0.06): diff 0.05 > mean spread 0.04
    assert verdicts["ablation_baseline < ablation_cr"] == "holds"
    # cr 0.46 -> full 0.52: diff 0.06 > 0.05
    assert verdicts["ablation_cr < ablation_full"] == "holds"
    # full 0.52 vs ke64 0.61: diff 0.09 > spread 0.03, so not about equal
    assert verdicts["ablation_full ≈ ablation_ke64"] == "differs"
    assert "ablation_ke16 < ablation_full" not in verdicts  # no ke16 run: no claim judged
    # cr 0.47 (spread 0.10) -> full 0.52: diff 0.05 < spread 0.07 (and no baseline: not judged)
    close = ablation_table([_row("ablation_cr", 0, 0.52), _row("ablation_cr", 1, 0.42)] + rows[:2])
    assert [c["verdict"] for c in orderings(close)["val"]] == ["within spread"]
    rev = ablation_table([_row("ablation_cr", 0, 0.60), _row("ablation_cr", 1, 0.60)] + rows[:2])
    assert orderings(rev)["val"][0] == {
        "claim": "ablation_cr < ablation_full",
        "diff": pytest.approx(-0.08),
        "spread": pytest.approx(0.02),
        "verdict": "reversed",
    }


def test_sweep_runs_refuses_a_missing_or_empty_sweep(tmp_path):
    with pytest.raises(ValueError, match="not a folder"):
        sweep_runs(tmp_path / "nope")
    (tmp_path / "a" / "seed0" / ".hydra").mkdir(parents=True)
    (tmp_path / "a" / "seed0" / ".hydra" / "config.yaml").write_text("task_name: a\nseed: 0\n")
    with pytest.raises(ValueError, match=r"no finished run .*unfinished: .*seed0"):
        sweep_runs(tmp_path)


def test_ckpt_path_auto_skips_a_finished_run_and_starts_a_new_one(tmp_path):
    over = [*TINY, "trainer.max_steps=4", "trainer.val_check_interval=2", "ckpt_path=auto"]
    first = run(train_cfg(over, tmp_path))  # nothing in the folder: a new run
    assert first["global_step"] == 4
    stamp = (tmp_path / "lmc_refiner.pt").stat().st_mtime_ns
    again = run(train_cfg(over, tmp_path))  # summary.json there: nothing redone
    assert again == json.loads((tmp_path / "summary.json").read_text())
    assert (tmp_path / "lmc_refiner.pt").stat().st_mtime_ns == stamp
    assert first["train_time_s"] > 0


def _sweep(sweep_dir, cache, extra=(), timeout=600):
    cmd = [
        sys.executable,
        "-m",
        "lmc_kornia.train",
        "+sweep=table5",
        f"hydra.sweep.dir={sweep_dir}",
        "+experiment=ablation_baseline,ablation_full",  # the command line narrows the preset's sweep
        "seed=0,1",
        f"data.train=[{cache}]",
        f"data.val={cache}",
        f"data.test={cache}",
        "data.max_rows=100",
        "data.batch_size=2",
        "data.num_workers=0",
        "trainer.max_steps=4",
        "trainer.val_check_interval=2",
        "callbacks.last_checkpoint.every_n_train_steps=1",
        *(o for o in TINY_FILES if not o.startswith("lmf.")),  # the preset has no LMF line (lmf: null)
        *extra,
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env)
    return res.returncode, res.stdout[-3000:] + res.stderr[-3000:]


@pytest.mark.slow
def test_table5_sweep_resumes_after_a_kill_and_evaluates_into_one_table(tmp_path):
    cache = tmp_path / "pairs.h5"
    tiny_cache(cache, "pairs", n_pairs=4)
    sweep = tmp_path / "sweep"
    kill = ["+callbacks.kill._target_=tests.helpers.KillAt", "+callbacks.kill.step=3"]
    rc, out = _sweep(sweep, cache, kill)  # SIGKILL in the first run, at step 3
    assert rc == -signal.SIGKILL, out
    first = sweep / "ablation_baseline" / "seed0"
    assert (first / "checkpoints" / "last.ckpt").is_file() and not (first / "summary.json").exists()
    rec = [
        "+callbacks.record._target_=tests.helpers.RecordBatches",
        f"+callbacks.record.path={tmp_path}/b.jsonl",
    ]
    rc, out = _sweep(sweep, cache, rec)  # the same sweep again: it goes on
    assert rc == 0, out
    runs, unfinished = sweep_runs(sweep)
    assert [r.key for r in runs] == [
        "ablation_baseline/seed0",
        "ablation_baseline/seed1",
        "ablation_full/seed0",
        "ablation_full/seed1",
    ]
    assert unfinished == [] and all(r.summary["global_step"] == 4 for r in runs)
    steps = [json.loads(line)["step"] for line in (tmp_path / "b.jsonl").read_text().splitlines()]
    assert steps[0] >= 2 and len(steps) == 3 * 4 + (4 - steps[0])  # the killed run resumed, not redone
    stamps = {r.key: r.weight.stat().st_mtime_ns for r in runs}
    rc, out = _sweep(sweep, cache)  # a finished sweep: nothing is redone
    assert rc == 0, out
    assert {r.key: r.weight.stat().st_mtime_ns for r in sweep_runs(sweep)[0]} == stamps
    # the evaluation: one table, every variant with both seeds
    out_dir = tmp_path / "eval"
    cfg = eval_cfg(
        [
            "+eval_experiment=ablations",
            f"sweep_dir={sweep}",
            f"data.test={cache}",
            "~ablations.sets",  # the preset's sets replaced by the tiny cache alone
            "+ablations.sets={val:{}}",
            f"output_dir={out_dir}",
            "progress=false",
        ]
    )
    from lmc_kornia.cli.evaluate import evaluate

    doc = evaluate(cfg)
    table = doc["table"]
    assert list(table) == ["ablation_baseline", "ablation_full"]
    assert all(v["seeds"] == [0, 1] for v in table.values())
    assert table["ablation_baseline"]["params"] != table["ablation_full"]["params"]
    assert {"auc@10", "f1"} <= set(table["ablation_full"]["sets"]["val"])
    md = (out_dir / "ablations.md").read_text()
    assert "| baseline | 2 |" in md and "| full | 2 |" in md and "RANSAC on every match" in md
    # baseline and full alone: no claim of the paper compares these two directly (see the unit test)
    assert json.loads((out_dir / "ablations.json").read_text())["orderings"] == {"val": []}
    assert "No two of these variants are compared" in md


def test_table5_preset_composes_every_variant_and_seed(tmp_path):
    cfg = compose("train", ["+sweep=table5"], tmp_path)
    params = cfg.hydra.sweeper.params
    assert params["+experiment"].split(",") == [
        "ablation_baseline",
        "ablation_cr",
        "ablation_full",
        "ablation_ke16",
        "ablation_ke64",
    ]
    assert params["seed"] == "0,1" and cfg.ckpt_path == "auto" and cfg.hydra.mode.name == "MULTIRUN"
    assert Path(cfg.data.val).name == "v3_val.h5" and cfg.data.mix is None
