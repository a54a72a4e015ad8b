"""The core benchmark runs and reports what the README says (its timings are not asserted)."""

from __future__ import annotations

import importlib.util
import json
import os

import pytest

from tests.helpers import ROOT


def _bench_module():
    spec = importlib.util.spec_from_file_location("bench_core", ROOT / "benchmarks" / "bench_core.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    env = dict(os.environ)
    try:
        spec.loader.exec_module(mod)
    finally:  # it sets OPENBLAS_NUM_THREADS for its own process: not for later tests' subprocesses
        os.environ.clear()
        os.environ.update(env)
    return mod


def test_bench_core_reports_every_timing_and_ratio():
    out = _bench_module().bench([450], repeat=1, device="cpu", pairs=2)
    json.dumps(out)  # printable as JSON
    (row,) = out["results"]
    assert row["N"] == 450 and row["pairs"] == 2
    keys = {"a_laplacian_eigs", "a1_graph", "a2_eigen_solve", "b_scipy_eigsh", "c_net_given_eigs"}
    assert set(row["ms"]) == keys | {"d_end_to_end", "e_lmf", "e0_lmf_precise"}
    assert all(v > 0 for v in row["ms"].values())
    for k in (
        "ratio_d_over_b_plus_c",
        "ratio_eigs_over_d",
        "ratio_solve_over_d",
        "ratio_a_over_b",
        "ratio_lmf_precise_over_lmf",
    ):
        assert 0 < row[k] < 100, (k, row[k])


@pytest.mark.realdata
def test_bench_adalam_runs_on_real_pairs_and_reports_ratios(data_dir):
    # #30: LMCNet end to end against kornia's AdaLAM on the same real putatives (timings not asserted)
    import subprocess
    import sys

    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_adalam.py"), "--data", str(data_dir)]
    cmd += ["--pairs", "1", "--rounds", "1", "--threads", "1", "--weights", "pose-v3", "--backends", "torch"]
    cmd += ["--turn-search"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout)
    assert set(out["results"]) == {"nerf_fox_a @ 1 thread(s)", "internet_photos @ 1 thread(s)"}
    for row in out["results"].values():
        assert row["ms_per_pair"]["adalam"] > 0 and row["ratio_to_adalam"]["lmcnet pose-v3"] > 0
        assert row["ratio_to_adalam"]["lmcnet pose-v3 turn search"] > 0


def test_eval_rotation_scores_every_pruner_at_every_turn_and_ransac_does_not_turn(tmp_path):
    import subprocess
    import sys

    from tests.helpers import tiny_cache

    cache = tiny_cache(tmp_path / "c.h5", "pairs")
    cmd = [sys.executable, str(ROOT / "benchmarks" / "eval_rotation.py"), "--cache", str(cache)]
    cmd += ["--weights", "pose-v3", "--angles", "0", "90", "--repeats", "1", "--out", str(tmp_path)]
    subprocess.run([*cmd, "--turn-search"], check=True, capture_output=True, text=True, timeout=300)
    table = json.loads((tmp_path / "rotation_eval.json").read_text())["c"]
    pruners = ("pose-v3", "pose-v3 + turn search", "ransac alone (mutual)", "ransac alone (all)")
    assert set(table) == {f"{p} @ {a}" for p in pruners for a in (0, 90)}
    # RANSAC alone is turn-invariant: the same matches, the same pose error up to its draws
    assert table["ransac alone (all) @ 0"] == pytest.approx(table["ransac alone (all) @ 90"], abs=15)


def test_paired_auc_difference_and_interval(tmp_path, capsys, monkeypatch):
    spec = importlib.util.spec_from_file_location("paired_auc", ROOT / "benchmarks" / "paired_auc.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    def write(name, errs):
        rows = [{"name": f"p{i}", "pose_err": e[0], "pose_errs": e} for i, e in enumerate(errs)]
        (tmp_path / name).write_text(json.dumps({"results": {"lmcnet": {"per_pair": rows}}}))
        return str(tmp_path / name)

    # A: half the pairs fail (None = no estimate), B: every pair at 2 degrees
    a = write("a.json", [[2.0, 2.0], [None, None]] * 10)
    b = write("b.json", [[2.0, 2.0]] * 20)
    rows = mod.per_pair(a, "lmcnet")
    assert len(rows) == 20 and all(r["pose_errs"] == [None, None] for r in rows[1::2])
    fa, fb = mod.auc10(rows), mod.auc10(mod.per_pair(b, "lmcnet"))
    assert 0.35 < fa < 0.45 and 0.75 < fb < 0.85  # the failed half of A's pairs count as lost
    monkeypatch.setattr("sys.argv", ["paired_auc.py", a, b, "--resamples", "200"])
    mod.main()
    out = capsys.readouterr().out
    assert f"A {100 * fa:.1f}, B {100 * fb:.1f}, B - A +{100 * (fb - fa):.1f}" in out
    lo, hi = (float(v) for v in out.split("[")[1].rstrip("]\n").split(", "))
    assert 0 < lo < 100 * (fb - fa) < hi  # resampling moves the share of A's failed pairs
    monkeypatch.setattr("sys.argv", ["paired_auc.py", a, write("c.json", [[2.0, 2.0]] * 19)])
    with pytest.raises(SystemExit, match="not the same pairs"):
        mod.main()
