"""python -m lmc_kornia.prepare on real frames, the cache format, and data=detrac|pairs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from lmc_kornia.cli.prepare import prepare
from lmc_kornia.data import PreparedDataModule, PreparedPairs
from lmc_kornia.data.datasets.detrac import read_detrac_xml
from lmc_kornia.data.datasets.oanet import OANetRawSource
from lmc_kornia.data.pipeline.cache import open_cache, write_pair
from lmc_kornia.data.pipeline.jobs import Terminated, sigterm_raises
from tests.helpers import cache_contents as _contents
from tests.helpers import prepare_cfg as _cfg
from tests.helpers import run_steps, sigkill_driver

DETRAC = "ua_detrac_MVI_20011"


@pytest.mark.realdata
def test_detrac_labels_follow_the_boxes(data_dir, tmp_path):
    out = tmp_path / "detrac.h5"
    assert prepare(_cfg(source="detrac", root=data_dir / DETRAC, output=out)) == {
        "written": 3,
        "rejected": 0,
        "skipped": 0,
    }
    seq = read_detrac_xml(data_dir / DETRAC / "MVI_20011_v3.xml")
    with h5py.File(out, "r") as f:
        g = f["pairs"]["MVI_20011_00001_00002"]
        px, lab = np.asarray(g["pixels"]), np.asarray(g["labels"])
        assert g["image_feats"].shape == (len(px), 134) and len(px) > 1000

    # an independent, point-by-point reading of the boxes
    def owner(p, frame):
        ids, boxes = seq.frames[frame]
        hits = [(b[2] - b[0]) * (b[3] - b[1]) for b in boxes]
        inside = [i for i, b in enumerate(boxes) if b[0] <= p[0] <= b[2] and b[1] <= p[1] <= b[3]]
        return int(ids[min(inside, key=lambda i: hits[i])]) if inside else -1

    def ignored(p):
        return any(b[0] <= p[0] <= b[2] and b[1] <= p[1] <= b[3] for b in seq.ignored)

    for i in range(0, len(px), 7):
        o0, o1 = owner(px[i, :2], 1), owner(px[i, 2:], 2)
        expected = (
            0.0
            if (o0 < 0 and o1 < 0) or ignored(px[i, :2]) or ignored(px[i, 2:])
            else (1.0 if o0 == o1 else -1.0)
        )
        assert lab[i] == expected, (i, px[i], o0, o1)
    assert (lab == 1).sum() > 20 and (lab == -1).sum() > 20


@pytest.mark.realdata
def test_pairs_file_second_run_is_a_no_op_and_data_pairs_reads_it(data_dir, tmp_path):
    out = tmp_path / "pairs.h5"
    cfg = _cfg(
        source="pairs", pairs_file=data_dir / "nerf_fox_a" / "pairs_with_gt.txt", output=out, max_pairs=2
    )
    assert prepare(cfg)["written"] == 2
    before = _contents(out)
    assert prepare(cfg) == {"written": 0, "rejected": 0, "skipped": 2}
    after = _contents(out)
    assert before.keys() == after.keys() and all(np.array_equal(before[k], after[k]) for k in before)
    ds = PreparedPairs(out)
    item = ds[0]
    assert ds.source == "pairs" and item["xs"].shape[1] == 4 and item["virtual"].shape == (400, 4)
    assert 0.2 < (item["labels"] > 0).mean() < 0.9
    dm = PreparedDataModule(train=str(out), test=str(out), batch_size=2, num_workers=0)
    assert dm.normalization == "intrinsics" and next(iter(dm.train_dataloader()))["has_pose"].all()


def _start_prepare(data_dir, tmp_path, max_pairs, kill_after=None, **popen):
    """A reference cache of ``max_pairs`` nerf_fox_a pairs prepared in-process, and the same
    preparation into ``out.h5`` started as ``python -m lmc_kornia.prepare`` (``kill_after=n``: a
    process that SIGKILLs itself right after its n-th pair is on disk, the way a crash, an OOM
    kill or a pulled plug between pairs ends it).

    Returns ``(process, reference path, output path, overrides)`` (``_cfg(**overrides)``
    prepares the same pairs in-process).
    """
    overrides = {
        "source": "pairs",
        "pairs_file": str(data_dir / "nerf_fox_a" / "pairs_with_gt.txt"),
        "max_pairs": str(max_pairs),
        "progress": "false",
    }
    ref, out = tmp_path / "ref.h5", tmp_path / "out.h5"
    prepare(_cfg(**overrides, output=ref))
    args = [f"{k}={v}" for k, v in overrides.items()] + [f"hydra.run.dir={tmp_path / 'h'}", f"output={out}"]
    cmd = [sys.executable, "-m", "lmc_kornia.prepare", *args]
    if kill_after is not None:
        cmd = [
            sys.executable,
            "-c",
            sigkill_driver("lmc_kornia.prepare", "lmc_kornia.data.pipeline.cache", kill_after),
            *args,
        ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, **popen)
    return proc, ref, out, overrides


def _assert_same_cache(a_path, b_path):
    a, b = _contents(a_path), _contents(b_path)
    assert a.keys() == b.keys(), sorted(set(a) ^ set(b))
    differ = {}
    for k in a:
        if not np.array_equal(a[k], b[k]):
            same_shape = a[k].shape == b[k].shape and a[k].dtype.kind in "fiu"
            gap = float(np.abs(a[k].astype(float) - b[k].astype(float)).max()) if same_shape else None
            differ[k] = (a[k].shape, b[k].shape, gap)
    assert not differ, differ  # which arrays, their shapes and largest difference


@pytest.mark.slow
@pytest.mark.realdata
def test_killed_and_restarted_run_gives_the_same_file(data_dir, tmp_path):
    # SIGKILL between pairs, deterministically after the second (an outside kill timed by the file's
    # growth was flaky under load: a process descheduled inside a write looks idle). A kill inside
    # the milliseconds of a write itself is not survivable with an HDF5 file appended in place
    # (data/README.md says so).
    proc, ref, out, overrides = _start_prepare(data_dir, tmp_path, 5, kill_after=2)
    assert proc.wait(timeout=300) == -signal.SIGKILL
    with h5py.File(out, "r") as f:
        done = len([n for n in f["pairs"] if not n.endswith(".partial")])
    assert done == 2
    result = prepare(_cfg(**overrides, output=out))
    assert result["skipped"] == 2 and result["written"] == 3
    _assert_same_cache(ref, out)


def _pair(n):
    return {
        "pixels": np.arange(4 * n, dtype=np.float32).reshape(n, 4),
        "labels": np.ones(n),
        "image_feats": np.zeros((n, 134)),
        "geom_feats": np.zeros((n, 2)),
        "hw0": np.array([10, 10]),
        "hw1": np.array([10, 10]),
    }


class _TermMidway(dict):
    """A pair whose write gets a SIGTERM after its first dataset."""

    def items(self):
        for i, kv in enumerate(super().items()):
            if i == 1:
                os.kill(os.getpid(), signal.SIGTERM)
            yield kv


@pytest.mark.slow
def test_sigterm_during_a_write_leaves_a_readable_cache_without_the_pair(tmp_path):
    path = tmp_path / "c.h5"
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Terminated), sigterm_raises(), open_cache(path, "detrac") as f:
        write_pair(f, "a", _pair(3))
        write_pair(f, "b", _TermMidway(_pair(5)))
        pytest.fail("SIGTERM did not stop the write")  # pragma: no cover
    assert signal.getsignal(signal.SIGTERM) is before  # the previous handling is back
    with h5py.File(path, "r") as f:  # closed cleanly: readable, the cut pair only partial
        assert sorted(f["pairs"]) == ["a", "b.partial"]
        assert list(f["pairs"]["b.partial"]) == ["pixels"]
    with open_cache(path, "detrac") as f:  # the next run drops it
        assert sorted(f["pairs"]) == ["a"]
    ds = PreparedPairs(path)
    assert len(ds) == 1 and np.array_equal(ds[0]["pixels"], _pair(3)["pixels"])
    # a DataLoader worker gets the dataset pickled: without the open handle, and it reads alike
    import pickle

    assert ds._file is not None
    copy = pickle.loads(pickle.dumps(ds))
    assert copy._file is None and ds._file is not None
    assert np.array_equal(copy[0]["pixels"], ds[0]["pixels"])


@pytest.mark.realdata
def test_terminated_run_exits_143_and_a_restart_gives_the_same_file(data_dir, tmp_path):
    proc, ref, out, overrides = _start_prepare(data_dir, tmp_path, 3)
    try:
        # SIGTERM as soon as the first pair's write makes the file grow (during or just after
        # it): by more than the few kB of its creation, a pair's arrays are ~1 MB
        deadline, size = time.time() + 120, 0
        while time.time() < deadline and proc.poll() is None:
            now = out.stat().st_size if out.exists() else 0
            size = size or now
            if size and now > size + 10_000:
                break
            time.sleep(0.002)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    finally:
        proc.kill()
        proc.wait()
    result = prepare(_cfg(**overrides, output=out))
    assert result["skipped"] + result["written"] == 3 and result["written"] >= 2
    _assert_same_cache(ref, out)


def test_cache_errors_name_file_and_key_and_overwrite_nothing(tmp_path):
    with pytest.raises(FileNotFoundError, match="prepared cache not found"):
        PreparedPairs(tmp_path / "none.h5")
    good = {
        "pixels": np.zeros((3, 4)),
        "labels": np.zeros(3),
        "image_feats": np.zeros((3, 134)),
        "geom_feats": np.zeros((3, 2)),
        "hw0": np.array([10, 10]),
        "hw1": np.array([10, 10]),
    }
    path = tmp_path / "c.h5"
    with open_cache(path, "detrac") as f:
        write_pair(f, "a", {k: v for k, v in good.items() if k != "labels"})
    with pytest.raises(KeyError, match=r"c.h5: pair 'a' lacks dataset 'labels'"):
        PreparedPairs(path)
    path2 = tmp_path / "d.h5"
    with open_cache(path2, "detrac") as f:
        write_pair(f, "a", {**good, "pixels": np.zeros((3, 3))})
    with pytest.raises(ValueError, match=r"d.h5: pairs/a/pixels must be \(n, 4\)"):
        PreparedPairs(path2)
    old = tmp_path / "old.h5"
    with h5py.File(old, "w") as f:
        f.attrs["schema_version"] = 0
        f.attrs["source"] = "detrac"
    stamp = old.read_bytes()
    with pytest.raises(ValueError, match=r"old.h5: cache schema_version 0"):
        open_cache(old, "detrac")
    with pytest.raises(ValueError, match=r"old.h5: cache schema_version 0"):
        PreparedPairs(old)
    assert old.read_bytes() == stamp
    with pytest.raises(ValueError, match="holds source 'detrac'"):
        open_cache(path2, "pairs")


def test_malformed_pairs_line_names_file_and_line(tmp_path):
    bad = tmp_path / "pairs.txt"
    bad.write_text("a.jpg b.jpg 0 0 1 2 3\n")
    with pytest.raises(ValueError, match=r"pairs.txt:1: expected 38 fields"):
        prepare(_cfg(source="pairs", pairs_file=bad, output=tmp_path / "x.h5"))


@pytest.mark.realdata
def test_data_detrac_trains_a_few_steps(data_dir, tmp_path):
    out = tmp_path / "detrac.h5"
    prepare(_cfg(source="detrac", root=data_dir / DETRAC, output=out))
    data = ["+experiment=detrac", f"data.train={out}", f"data.test={out}", "data.num_workers=0", "lmf=null"]
    summary = run_steps(data, tmp_path / "run", 2)
    assert summary["global_step"] == 2 and "f1" in summary["model"]
    assert Path(tmp_path / "run" / "lmc_refiner.pt").is_file()


def _fake_oanet_raw(root, fox, split="test"):
    """A raw OANet sequence of three nerf_fox_a photos with their true calibration."""
    import pickle
    import shutil

    line = (fox / "pairs_with_gt.txt").read_text().splitlines()[0].split()
    vals = np.array(line[4:], dtype=np.float64)
    k, t01 = vals[:9].reshape(3, 3), vals[18:].reshape(4, 4)
    d = root / "fox" / split
    (d / "images").mkdir(parents=True)
    (d / "calibration").mkdir()
    names = [line[0], line[1], "images/0012.jpg"]
    poses = [(np.eye(3), np.zeros(3)), (t01[:3, :3], t01[:3, 3]), (np.eye(3), np.array([1.0, 0, 0]))]
    for i, (name, (r, t)) in enumerate(zip(names, poses, strict=True)):
        shutil.copy(fox / name, d / "images" / f"{i}.jpg")
        rel = k.copy()
        rel[0, 2] -= (1080 - 1) * 0.5  # OANet: principal point relative to the image centre
        rel[1, 2] -= (1920 - 1) * 0.5
        with h5py.File(d / "calibration" / f"calibration_{i}.h5", "w") as f:
            f["K"], f["R"], f["T"], f["imsize"] = rel, r, t.reshape(3, 1), np.array([[1080, 1920]])
        np.savetxt(d / f"vis_{i}.txt", np.array([[0, 80, 10], [80, 0, 60], [10, 60, 0]])[i][None])
    (d / "images.txt").write_text("".join(f"images/{i}.jpg\n" for i in range(3)))
    (d / "calibration.txt").write_text("".join(f"calibration/calibration_{i}.h5\n" for i in range(3)))
    (d / "visibility.txt").write_text("".join(f"vis_{i}.txt\n" for i in range(3)))
    (root / "pairs").mkdir(exist_ok=True)
    with open(root / "pairs" / "fox-te-1000-pairs.pkl", "wb") as fh:
        pickle.dump([(0, 1)], fh)


@pytest.mark.realdata
def test_raw_oanet_release_equals_the_same_pair_from_a_pairs_file(data_dir, tmp_path):
    fox = data_dir / "nerf_fox_a"
    raw = tmp_path / "raw"
    _fake_oanet_raw(raw, fox)
    out = tmp_path / "raw.h5"
    assert prepare(_cfg(source="oanet_raw", root=raw, output=out))["written"] == 1
    ref = tmp_path / "ref.h5"
    pairs_file = fox / "pairs_with_gt.txt"
    prepare(_cfg(source="pairs", pairs_file=pairs_file, image_dir=fox, output=ref, max_pairs=1))
    a, b = _contents(out), _contents(ref)
    (ka,), (kb,) = {k.split("/")[0] for k in a}, {k.split("/")[0] for k in b}
    assert ka == "fox_00000_00001"
    for key in ("pixels", "labels", "K0", "K1", "R", "t", "image_feats"):
        np.testing.assert_allclose(a[f"{ka}/{key}"], b[f"{kb}/{key}"], atol=1e-5, err_msg=key)
    assert PreparedDataModule(test=str(out)).normalization == "intrinsics"
    # train/val splits: pairs from the co-visibility rows above vis_threshold
    _fake_oanet_raw(raw, fox, split="train")
    src = OANetRawSource(str(raw), split="train", vis_threshold=50)
    assert [j["names"][0] for j in src.jobs()] == ["fox_00000_00001", "fox_00001_00002"]
    (raw / "fox" / "train" / "visibility.txt").write_text("vis_0.txt\n")
    with pytest.raises(ValueError, match=r"visibility.txt \(1\) must list one entry per image"):
        list(src.jobs())
