"""Reliability: empty pairs, resumed and terminated runs, odd inputs (issue #15)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from lmc_kornia import LMCNet, LMCRefiner, laplacian_motion_fitting
from lmc_kornia.data import SyntheticConfig, pad_collate, sample_pair
from lmc_kornia.training.module import LMCLightningModule


def _batch(items):
    return pad_collate(items)


def _empty_like(item):
    """A 0-match pair of the same kind as ``item`` (what blank images give)."""
    out = dict(item)
    for key in ("xs", "labels", "pixels"):
        out[key] = item[key][:0]
    return out


def test_an_empty_pair_in_a_training_batch_changes_nothing():
    torch.manual_seed(0)
    cfg = SyntheticConfig(n_range=(150, 250))
    a, c = sample_pair(1, cfg), sample_pair(2, cfg)
    module = LMCLightningModule(model=dict(channels=16, clusters=8, num_blocks=1, k_e=8), geom_loss_start=0)
    net = module.net.double().train()
    with_empty, without = _batch([a, _empty_like(a), c]), _batch([a, c])
    for b in (with_empty, without):  # float64: the two batches differ by rounding only
        b.update({k: v.double() for k, v in b.items() if v.is_floating_point()})
    state = {k: v.clone() for k, v in net.state_dict().items()}
    losses, grads = [], []
    for batch in (with_empty, without):
        net.load_state_dict(state)
        net.zero_grad()
        loss = module.model_step(batch, "train")
        assert torch.isfinite(loss)
        loss.backward()
        grads.append(torch.cat([p.grad.flatten() for p in net.parameters() if p.grad is not None]))
        losses.append(loss.detach())
        for k, v in net.state_dict().items():
            assert torch.isfinite(v.float()).all(), k
        logits = net(batch["xs"], mask=batch["mask"])
        assert torch.isfinite(logits).all() and (logits[~batch["mask"]] == 0).all()
    torch.testing.assert_close(losses[0], losses[1], atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(grads[0], grads[1], atol=1e-9, rtol=1e-7)
    net.eval()
    with torch.no_grad():
        out = net(with_empty["xs"], mask=with_empty["mask"])
        alone = net(without["xs"][:1, : len(a["xs"])])
    assert torch.isfinite(out).all() and (out[1] == 0).all()
    torch.testing.assert_close(out[0, : len(a["xs"])], alone[0], atol=1e-8, rtol=1e-8)


def test_a_batch_of_empty_pairs_makes_no_step():
    item = _empty_like(sample_pair(0, SyntheticConfig(n_range=(50, 60))))
    module = LMCLightningModule(model=dict(channels=8, clusters=4, num_blocks=1, k_e=4))
    assert module.training_step(_batch([item, item]), 0) is None


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16, torch.bfloat16])
def test_inputs_of_any_floating_dtype_are_cast_at_the_edge(dtype):
    torch.manual_seed(0)
    net = LMCNet(channels=16, clusters=8, num_blocks=1, k_e=8).eval()
    xs = torch.rand(1, 300, 4) * 2 - 1
    with torch.no_grad():
        ref = net(xs)
        out = net(xs.to(dtype))
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    tol = 1e-5 if dtype == torch.float64 else 0.5  # a 16-bit input is a slightly different input
    torch.testing.assert_close(out, ref, atol=tol, rtol=tol)
    lmf = laplacian_motion_fitting(xs.to(dtype), k_e=16)
    assert torch.isfinite(lmf["score"].float()).all()


def test_refiner_threshold_is_the_checkpoints_unless_given():
    assert LMCRefiner("pose-v1").threshold == LMCRefiner.from_pretrained("pose-v1").threshold
    assert LMCRefiner("pose-v1", threshold=0.9).threshold == 0.9
    assert LMCRefiner().threshold == 0.95
    with pytest.raises(ValueError, match="threshold"):
        LMCRefiner(threshold=1.5)


def test_refiner_inference_builds_no_autograd_graph():
    refiner = LMCRefiner(channels=16, clusters=8, num_blocks=1, k_e=8, normalization="image")
    data = {"keypoints0": torch.rand(200, 2) * 100, "keypoints1": torch.rand(200, 2) * 100, "hw0": (120, 160)}
    data["hw1"] = (120, 160)
    out = refiner(data)
    assert out["inlier_logits"].grad_fn is None and not out["inlier_logits"].requires_grad
    refiner.train()
    assert refiner(data)["inlier_logits"].requires_grad  # training still gets gradients


def test_model_options_and_refiner_inputs_are_checked():
    for bad in ({"knn": 0}, {"channels": 0}, {"k_e": 0}, {"sigma": 0.0}, {"laplacian": "x"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            LMCNet(**bad)
    refiner = LMCRefiner(channels=8, clusters=4, num_blocks=1, k_e=4)
    kp = torch.rand(50, 2) * 100
    base = {"keypoints0": kp, "keypoints1": kp + 1}
    K = torch.eye(3)
    with pytest.raises(ValueError, match="K0 has NaN"):
        refiner({**base, "K0": torch.full((3, 3), float("nan")), "K1": K})
    with pytest.raises(ValueError, match="K1 is singular"):
        refiner({**base, "K0": K, "K1": torch.zeros(3, 3)})
    with pytest.raises(ValueError, match="integer tensor"):
        refiner({**base, "batch_indexes": torch.zeros(50), "K0": K, "K1": K})
    gaps = torch.cat([torch.zeros(25, dtype=torch.long), torch.full((25,), 2)])
    with pytest.raises(ValueError, match=r"items \[1\] have no matches"):
        refiner({**base, "batch_indexes": gaps, "K0": K[None].repeat(2, 1, 1), "K1": K[None].repeat(2, 1, 1)})
    out = refiner({**base, "K0": K[None], "K1": K[None]})  # a (1, 3, 3) K is broadcast like a (3, 3) one
    assert out["inliers"].shape == (50,)
    xs = torch.rand(1, 30, 4)
    vals, vecs = torch.zeros(1, 4), torch.full((1, 30, 4), float("nan"))
    with pytest.raises(ValueError, match="eigvals/eigvecs hold NaN"):
        refiner.net(xs, eigvals=vals, eigvecs=vecs)


def test_checkpoint_files_that_cannot_be_read_name_the_file_and_say_why(tmp_path):
    good = LMCRefiner(channels=8, clusters=4, num_blocks=1).save_pretrained(tmp_path / "w.pt")
    data = good.read_bytes()
    cases = {
        "trunc.pt": (data[: len(data) // 2], "truncated or corrupt"),
        "empty.pt": (b"", "empty file"),
        "text.pt": (b"hello, not a checkpoint\n", "not a PyTorch checkpoint"),
        "random.pt": (bytes(range(256)) * 8, "not a PyTorch checkpoint"),
    }
    for name, (content, why) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ValueError, match=why) as err:
            LMCRefiner.from_pretrained(tmp_path / name)
        assert name in str(err.value)
    import lightning as L

    ckpt = {"pytorch-lightning_version": L.__version__, "state_dict": {}}
    torch.save(ckpt, tmp_path / "last.ckpt")
    with pytest.raises(ValueError, match="lmc_refiner.pt"):
        LMCRefiner.from_pretrained(tmp_path / "last.ckpt")


def test_official_layout_mismatch_is_summarised_not_dumped(reference_dir):
    ck = torch.load(reference_dir / "official_geom_only_random_checkpoint.pth", weights_only=True)
    ck["network_state_dict"]["lmcblock_list.0.cr0.eta"] = torch.zeros(5)
    with pytest.raises(ValueError) as err:
        LMCRefiner.from_checkpoint_dict(ck, source="model_best.pth")
    msg = str(err.value)
    assert "model_best.pth" in msg and "1 of another size" in msg and len(msg) < 1000


def test_a_corrupt_cache_gives_a_clear_error(tmp_path):
    from lmc_kornia.data import PreparedPairs
    from lmc_kornia.data.pipeline.cache import open_cache, write_pair

    path = tmp_path / "c.h5"
    with open_cache(path, "pairs") as f:
        write_pair(f, "a", {"pixels": torch.zeros(3, 4).numpy()})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError, match=r"c.h5: not a readable HDF5 cache .*prepare it again"):
        PreparedPairs(path)


def test_a_truncated_jpeg_is_refused(tmp_path, data_dir):
    from lmc_kornia.twoview.io import read_gray

    src = sorted((data_dir / "nerf_fox_a" / "images").glob("*.jpg"))[0].read_bytes()
    (tmp_path / "cut.jpg").write_bytes(src[: len(src) // 2])
    with pytest.raises(ValueError, match="truncated JPEG"):
        read_gray(tmp_path / "cut.jpg")
    (tmp_path / "junk.png").write_bytes(b"no image here")
    with pytest.raises(ValueError, match="cannot read image"):
        read_gray(tmp_path / "junk.png")


def test_a_fully_masked_item_gives_zero_rows_in_eval_and_train():
    torch.manual_seed(0)
    net = LMCNet(channels=16, clusters=8, num_blocks=1, k_e=8)
    xs = torch.rand(2, 300, 4) * 2 - 1
    m = torch.ones(2, 300, dtype=torch.bool)
    m[1] = False
    for mode in (True, False):
        out = net.train(mode)(xs, mask=m)
        assert torch.isfinite(out).all() and (out[1] == 0).all()
    assert all(torch.isfinite(v.float()).all() for v in net.state_dict().values())
    with torch.no_grad():
        assert torch.isfinite(net.eval()(xs[:1])).all()


def _two_folders_with_equal_stems(data_dir, tmp_path):
    """A pairs file whose two pairs have the same file names in two folders (different images)."""
    import shutil

    fox = data_dir / "nerf_fox_a"
    lines = (fox / "pairs_with_gt.txt").read_text().splitlines()
    out = []
    for folder, line in (("a", lines[0]), ("b", lines[5])):
        parts = line.split()
        (tmp_path / folder).mkdir()
        shutil.copy(fox / parts[0], tmp_path / folder / "0001.jpg")
        shutil.copy(fox / parts[1], tmp_path / folder / "0006.jpg")
        out.append(" ".join([f"{folder}/0001.jpg", f"{folder}/0006.jpg", *parts[2:]]))
    (tmp_path / "pairs.txt").write_text("\n".join(out) + "\n")
    return tmp_path / "pairs.txt"


@pytest.mark.realdata
def test_pairs_with_equal_stems_in_two_folders_are_two_pairs(data_dir, tmp_path):
    import h5py

    from lmc_kornia.cli.evaluate import evaluate
    from lmc_kornia.cli.prepare import prepare
    from tests.helpers import eval_cfg, prepare_cfg

    pairs = _two_folders_with_equal_stems(data_dir, tmp_path)
    out = tmp_path / "c.h5"
    assert prepare(prepare_cfg(source="pairs", pairs_file=pairs, output=out))["written"] == 2
    with h5py.File(out) as f:
        names = sorted(f["pairs"])
        assert names == ["a|0001.jpg__a|0006.jpg", "b|0001.jpg__b|0006.jpg"]
        assert not np.array_equal(f["pairs"][names[0]]["pixels"], f["pairs"][names[1]]["pixels"])
    evaluate(
        eval_cfg(
            [
                f"pairs_file={pairs}",
                "pruners=[none]",
                f"cache_dir={tmp_path / 'cache'}",
            ]
            + [f"output_dir={tmp_path / 'ev'}", "progress=false", "plots=false", "visualize=0"]
        )
    )
    res = json.loads((tmp_path / "ev" / "results.json").read_text())
    counts = [p["n"] for p in res["results"]["none"]["per_pair"]]
    keys = [p["name"] for p in res["results"]["none"]["per_pair"]]
    assert keys == ["a|0001.jpg__a|0006.jpg", "b|0001.jpg__b|0006.jpg"]
    errs = [p["pose_err"] for p in res["results"]["none"]["per_pair"]]
    assert res["stages"]["matches"]["computed"] == 2 and errs[0] != errs[1] and min(counts) > 0


@pytest.mark.realdata
def test_resuming_a_cache_with_other_settings_is_refused(data_dir, tmp_path):
    from lmc_kornia.cli.prepare import prepare
    from tests.helpers import prepare_cfg

    pairs = data_dir / "nerf_fox_a" / "pairs_with_gt.txt"
    out = tmp_path / "c.h5"
    prepare(prepare_cfg(source="pairs", pairs_file=pairs, output=out, max_pairs=1))
    stamp = out.read_bytes()
    for override, what in (
        ({"features.num_features": "500"}, "features.num_features: 2000 in the cache, 500 now"),
        ({"label_threshold_px": "2.0"}, "source.label_threshold_px"),
    ):
        with pytest.raises(ValueError, match=what):
            prepare(prepare_cfg(source="pairs", pairs_file=pairs, output=out, max_pairs=2, **override))
    assert out.read_bytes() == stamp  # never touched


def test_evaluate_checks_its_config_before_any_work(tmp_path):
    from lmc_kornia.cli.evaluate import evaluate
    from tests.helpers import eval_cfg

    blocked = tmp_path / "file"
    blocked.write_text("")
    for overrides, what in (
        (["estimator.method=ransca"], "estimator.method must be one of"),
        (["estimator.preset=kitti"], "estimator.preset"),
        ([f"output_dir={blocked / 'sub'}"], "not writable"),
        (["pruners=[none,lmff]"], "unknown pruners"),
        (["+eval_experiment=robustness", "shard=0/2"], "does not shard"),
        (["shard=2/2"], "shard must be i/n"),
        (["device=tpu9"], "device must be 'auto', 'cpu'"),
        *([(["device=cuda"], "no CUDA device")] if not torch.cuda.is_available() else []),
        (["+eval_experiment=ablations", f"sweep_dir={tmp_path / 'none'}"], "sweep_dir=.* is not a folder"),
    ):
        cfg = eval_cfg([f"output_dir={tmp_path / 'o'}", "progress=false", *overrides])
        with pytest.raises(ValueError, match=what):
            evaluate(cfg)


def test_bare_evaluate_runs_and_empty_pairs_are_counted_apart(tmp_path):
    from lmc_kornia.evaluation.report import score_pruners, summarize
    from lmc_kornia.twoview.pruners import KeepAll
    from tests.helpers import eval_cfg

    cfg = eval_cfg([f"output_dir={tmp_path}", "progress=false", "max_pairs=2", "plots=false"])
    from lmc_kornia.cli.evaluate import evaluate

    out = evaluate(cfg)  # the defaults work as they are: synthetic pairs, none / lmf / lmcnet (pose-v2)
    assert set(out) == {"none", "lmf", "lmcnet"}
    empty = {"name": "empty", "norm": "intrinsics", "xs": np.zeros((0, 4)), "labels": np.zeros(0)}
    full = {
        "name": "full",
        "norm": "intrinsics",
        "xs": np.random.default_rng(0).random((20, 4)),
        "labels": -np.ones(20),
    }
    res = score_pruners([empty, full], {"none": KeepAll()})
    row = summarize(res["none"]["per_pair"])
    assert row["empty_pairs"] == 1 and row["f1"] == 0.0  # the empty pair is not scored as 1.0


@pytest.mark.slow
@pytest.mark.realdata
def test_evaluate_killed_mid_run_keeps_its_stage_cache_and_the_rerun_equals_a_fresh_run(data_dir, tmp_path):
    """data/README.md: evaluate under SIGKILL keeps every complete feature/match entry; a group an
    interrupted write left (``.partial``) is dropped on the next run; the rerun reuses the rest and
    gives the numbers of a run from scratch."""
    import signal
    import subprocess
    import sys

    import h5py

    from lmc_kornia.cli.evaluate import evaluate
    from tests.helpers import ROOT, eval_cfg, sigkill_driver

    folder = data_dir / "nerf_fox_a"
    common = [
        f"pairs_file={folder / 'pairs_with_gt.txt'}",
        f"image_dir={folder}",
        "max_pairs=4",
        "pruners=[none,ratio]",
        "progress=false",
        "plots=false",
        "visualize=0",
    ]
    cache = tmp_path / "cache"
    # SIGKILL right after the third image's features are on disk (deterministic: an outside kill
    # timed by polling the file could land inside a write, which HDF5 does not survive)
    driver = sigkill_driver("lmc_kornia.evaluate", "lmc_kornia.evaluation.stage_cache", 3, "features-")
    proc = subprocess.run(
        [sys.executable, "-c", driver, *common, f"cache_dir={cache}", f"output_dir={tmp_path / 'k'}"],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        timeout=300,
    )
    assert proc.returncode == -signal.SIGKILL
    (feat_path,) = cache.glob("features-*.h5")
    with h5py.File(feat_path, "a") as f:  # what a kill during a write leaves
        f.create_group("deadbeef.partial").create_dataset("xy", data=np.zeros((3, 2)))
    rerun = evaluate(eval_cfg([*common, f"cache_dir={cache}", f"output_dir={tmp_path / 'r'}"]))
    doc = json.loads((tmp_path / "r" / "results.json").read_text())
    # the 4 pairs have 5 images: the 3 on disk are read, only the other 2 are computed again
    assert doc["stages"]["features"]["computed"] == 2 and doc["stages"]["features"]["cached"] >= 3
    with h5py.File(feat_path, "r") as f:
        assert not any(k.endswith(".partial") for k in f)
    fresh = evaluate(eval_cfg([*common, f"cache_dir={tmp_path / 'fresh'}", f"output_dir={tmp_path / 'f'}"]))
    for name in ("none", "ratio"):
        for key in ("auc@10", "f1", "kept"):
            assert rerun[name][key] == pytest.approx(fresh[name][key]), (name, key)


_HOLD_LOCK = """
import sys, time, h5py
f = h5py.File(sys.argv[1], "a")
print("held", flush=True)
time.sleep(float(sys.argv[2]))
f.close()
"""


def test_a_cache_file_another_process_holds_is_waited_for_then_opened(tmp_path):
    """Shards of evaluate share a cache_dir: HDF5's lock of one must make the others wait, not fail."""
    import subprocess
    import sys
    import time

    import h5py

    from lmc_kornia.evaluation.stage_cache import open_locked

    path = tmp_path / "features-x.h5"
    h5py.File(path, "w").close()
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD_LOCK, str(path), "1.0"], stdout=subprocess.PIPE, text=True
    )
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(OSError):  # what plain h5py does meanwhile
        h5py.File(path, "a")
    t0 = time.monotonic()
    with open_locked(path, "a") as f:
        f.create_group("written")
    waited = time.monotonic() - t0
    assert holder.wait(timeout=30) == 0
    assert waited > 0.3, waited  # it waited for the holder's close ...
    with h5py.File(path, "r") as f:
        assert "written" in f  # ... and then wrote


def test_a_cache_file_locked_for_too_long_names_the_file(tmp_path):
    import subprocess
    import sys

    import h5py

    from lmc_kornia.evaluation.stage_cache import open_locked

    path = tmp_path / "matches-x.h5"
    h5py.File(path, "w").close()
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD_LOCK, str(path), "5.0"], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(
            OSError, match="matches-x.h5: another process has held .* lock for more than 0.3 s"
        ):
            open_locked(path, "r", timeout_s=0.3)
    finally:
        holder.kill()
        holder.wait()


def test_two_processes_computing_the_same_cache_entry_keep_the_first(tmp_path):
    """Shards sharing a cache_dir can both miss an image and compute it: the second write must
    neither crash (the group exists) nor replace what the first wrote."""
    import h5py

    from lmc_kornia.evaluation.stage_cache import StageCache

    conf = ({"detector": "sift"}, {"matcher": "nn"})
    first, second = StageCache(tmp_path, *conf), StageCache(tmp_path, *conf)
    assert first.feat_path == second.feat_path

    def compute_while_the_other_writes():
        second._cached(second.feat_path, "img", "features", lambda: {"xy": np.ones((2, 2))})
        return {"xy": np.zeros((2, 2))}

    got = first._cached(first.feat_path, "img", "features", compute_while_the_other_writes)
    assert np.array_equal(got["xy"], np.zeros((2, 2)))  # the caller gets what it computed
    with h5py.File(first.feat_path, "r") as f:
        assert list(f) == ["img"] and np.array_equal(f["img"]["xy"][()], np.ones((2, 2)))


_MERGE_DRIVER = """
import os, signal, sys
import h5py
copy, done = h5py.Group.copy, [0]
def copy_then_signal(self, *args, **kwargs):  # the signal right after the n-th pair is copied
    copy(self, *args, **kwargs)
    done[0] += 1
    if done[0] == {n}:
        os.kill(os.getpid(), {sig})
h5py.Group.copy = copy_then_signal
from lmc_kornia.cli.prepare import main
sys.argv = ["lmc_kornia.prepare", *sys.argv[1:]]
main()
"""


def _named_cache(path, prefix, n=3):
    from lmc_kornia.data.pipeline.cache import open_cache, write_pair

    with open_cache(path, "pairs", {"kind": "test"}) as f:
        for i in range(n):
            pix = np.random.default_rng(hash(prefix) % 2**32 + i).random((50, 4))
            write_pair(f, f"{prefix}{i}", {"pixels": pix, "labels": np.ones(50)})
    return path


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGKILL"])
def test_an_interrupted_merge_leaves_the_output_as_it_was_and_the_rerun_completes(tmp_path, sig):
    # R2: the merge copied groups into the output in place, without SIGTERM handling: killed, the
    # output (one that already held pairs too) became unreadable ("bad heap free list")
    import signal
    import subprocess
    import sys

    from tests.helpers import ROOT, cache_contents

    a, b = _named_cache(tmp_path / "a.h5", "a"), _named_cache(tmp_path / "b.h5", "b")
    out = _named_cache(tmp_path / "out.h5", "o")
    before = out.read_bytes()
    cmd = [sys.executable, "-c", _MERGE_DRIVER.format(n=4, sig=int(getattr(signal, sig)))]
    cmd += [f"merge=[{a},{b}]", f"output={out}", f"hydra.run.dir={tmp_path / 'h'}"]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == (128 + signal.SIGTERM if sig == "SIGTERM" else -signal.SIGKILL), res.stderr
    assert out.read_bytes() == before  # untouched, readable
    from lmc_kornia.cli.prepare import prepare
    from tests.helpers import prepare_cfg

    counts = prepare(prepare_cfg(merge=f"[{a},{b}]", output=out))
    assert counts == {"pairs": 6, "rejected": 0}
    got = cache_contents(out)
    want = {**cache_contents(a), **cache_contents(b), **cache_contents(tmp_path / "out.h5")}
    assert got.keys() == want.keys() and all(np.array_equal(got[k], want[k]) for k in want)
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == ["a.h5", "b.h5", "out.h5"]


def test_merges_that_cannot_be_done_say_why(tmp_path):
    from lmc_kornia.cli.prepare import prepare
    from lmc_kornia.data.pipeline.cache import merge_caches, open_cache, write_pair
    from tests.helpers import prepare_cfg

    a = _named_cache(tmp_path / "a.h5", "a")
    with pytest.raises(ValueError, match="is one of the inputs"):
        merge_caches([a], a)
    with pytest.raises(ValueError, match="at least one input"):  # merge=[] built a default source
        prepare(prepare_cfg(merge="[]", output=tmp_path / "o.h5"))
    other = tmp_path / "other.h5"
    with open_cache(other, "pairs", {"kind": "other"}) as f:
        write_pair(f, "x", {"pixels": np.zeros((3, 4))})
    with pytest.raises(ValueError, match=r"other.h5: settings kind: 'test' in the first, 'other' now"):
        merge_caches([a, other], tmp_path / "o.h5")
    assert not (tmp_path / "o.h5").exists()


def test_a_few_large_batch_ids_pad_only_the_items_that_have_matches():
    # R8: 10 matches at id 10000 made 10001 padded items (108 s, 3.8 GB); id 100000 ran out of memory
    import time

    r = LMCRefiner(channels=8, clusters=4, num_blocks=1, k_e=4, normalization="image").eval()
    g = torch.Generator().manual_seed(0)
    k = torch.rand(20, 2, generator=g) * 400
    start = time.perf_counter()
    far = r(
        {
            "keypoints0": k,
            "keypoints1": k + 1,
            "batch_indexes": torch.full((20,), 100000),
            "hw0": (480, 640),
            "hw1": (480, 640),
        }
    )
    assert time.perf_counter() - start < 30  # was out of memory
    near = r({"keypoints0": k, "keypoints1": k + 1, "hw0": (480, 640), "hw1": (480, 640)})
    assert torch.allclose(far["inlier_logits"], near["inlier_logits"], atol=1e-6)
    # per-item K rows follow their ids when ids are skipped
    K = torch.tensor([[500.0, 0, 200], [0, 500, 200], [0, 0, 1]]).repeat(3, 1, 1)
    K[2, 0, 0] = K[2, 1, 1] = 900.0
    rk = LMCRefiner(channels=8, clusters=4, num_blocks=1, k_e=4).eval()
    bi = torch.tensor([0] * 10 + [2] * 10)
    both = rk({"keypoints0": k, "keypoints1": k + 1, "batch_indexes": bi, "K0": K, "K1": K})["inlier_logits"]
    second = rk({"keypoints0": k[10:], "keypoints1": k[10:] + 1, "K0": K[2:], "K1": K[2:]})["inlier_logits"]
    assert torch.allclose(both[10:], second, atol=1e-5)


def test_lmc_matcher_checks_its_threshold_and_leaves_the_callers_refiner_alone():
    # R17
    from lmc_kornia import LMCMatcher

    r = LMCRefiner(channels=8, clusters=4, num_blocks=1, k_e=4)
    m = LMCMatcher(r, threshold=0.1)
    assert m.refiner.threshold == 0.1 and r.threshold == 0.95
    for bad in (5, -1):
        with pytest.raises(ValueError, match="must be in \\[0, 1\\]"):
            LMCMatcher(r, threshold=bad)


def test_weights_with_nan_values_or_a_bad_config_are_refused_by_name(tmp_path):
    # R19: NaN weights loaded and kept 0 matches silently; R18: a config that is not a dict
    r = LMCRefiner(channels=8, clusters=4, num_blocks=1, k_e=4)
    ck = r.checkpoint_dict()
    ck["state_dict"]["predictor.weight"] = torch.full_like(ck["state_dict"]["predictor.weight"], float("nan"))
    with pytest.raises(ValueError, match=r"w.pt: 1 weight tensor\(s\) hold NaN .*predictor.weight"):
        LMCRefiner.from_checkpoint_dict(ck, source="w.pt")
    with pytest.raises(ValueError, match="'config' must be a dict"):
        LMCRefiner.from_checkpoint_dict({"config": [1], "state_dict": {}}, source="w.pt")


def test_training_settings_that_fail_late_are_refused_up_front(tmp_path):
    # R16: rerunning into a finished run's folder overwrote its last.ckpt; R18: val_check_interval=0
    # ended in a ZeroDivisionError, max_steps=0 wrote a refiner that never trained
    from lmc_kornia.cli.train import run
    from tests.helpers import TINY, train_cfg

    (tmp_path / "done" / "checkpoints").mkdir(parents=True)
    (tmp_path / "done" / "checkpoints" / "last.ckpt").write_bytes(b"a finished run")
    with pytest.raises(ValueError, match=r"holds a training run .*resume it with ckpt_path="):
        run(train_cfg([*TINY, "trainer.max_steps=2"], tmp_path / "done"))
    assert (tmp_path / "done" / "checkpoints" / "last.ckpt").read_bytes() == b"a finished run"
    for bad, msg in (
        ("trainer.val_check_interval=0", "val_check_interval must be > 0"),
        ("trainer.max_steps=0", "max_steps must be a positive int"),
    ):
        with pytest.raises(ValueError, match=msg):
            run(train_cfg([*TINY, bad], tmp_path / "new"))


def test_the_two_image_numberings_cannot_be_mixed_up():
    # #27 item 4: LMCMatcher (kornia's slot) counts images from 1, the refiner's dict from 0
    from lmc_kornia import LMCMatcher

    r = LMCRefiner(channels=8, clusters=4, num_blocks=1, k_e=4)
    kp = torch.rand(30, 2) * 100
    with pytest.raises(ValueError, match=r"got \['K2'\], the spelling of kornia's matcher slot"):
        r({"keypoints0": kp, "keypoints1": kp, "K1": torch.eye(3), "K2": torch.eye(3)})
    m = LMCMatcher(r)
    d = torch.rand(30, 128)
    lafs = torch.cat([torch.eye(2).repeat(1, 30, 1, 1), torch.rand(1, 30, 2, 1) * 400], -1)
    with pytest.raises(TypeError):
        m(d, d, lafs, lafs, (480, 640), (480, 640))  # sizes are keyword-only: hw1=, hw2=
    with pytest.raises(ValueError, match="from_lightglue"):
        r({"keypoints0": kp[None], "keypoints1": kp[None], "hw0": (480, 640), "hw1": (480, 640)})


def test_a_prepared_cache_another_process_is_writing_is_not_called_broken(tmp_path):
    # R9: "not a readable HDF5 cache ... move it away and prepare it again" for a cache that a
    # running prepare holds open
    import subprocess
    import sys

    from lmc_kornia.data.pipeline.cache import read_cache

    path = _named_cache(tmp_path / "c.h5", "a")
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD_LOCK, str(path), "3.0"], stdout=subprocess.PIPE, text=True
    )
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(ValueError, match="another process has this cache open for writing") as err:
        read_cache(path)
    assert "move it away" not in str(err.value)
    holder.wait(timeout=30)
    read_cache(path).close()


def test_settings_of_the_wrong_type_or_size_are_refused_by_name(tmp_path):
    # R18: data.batch_size=abc and data.n_range=5 ended in a TypeError, model.clusters=100000 in
    # a 40 GB allocation
    from lmc_kornia.data import SyntheticConfig, SyntheticDataModule

    with pytest.raises(ValueError, match="data.batch_size must be an int >= 1, got 'abc'"):
        SyntheticDataModule(batch_size="abc")
    with pytest.raises(ValueError, match="n_range must be a pair"):
        SyntheticConfig(n_range=5)
    with pytest.raises(ValueError, match="data.val_size must be an int >= 1, got 0"):
        SyntheticDataModule(val_size=0)
    with pytest.raises(ValueError, match=r"clusters must be an int in \[1, 4096\], got 100000"):
        LMCNet(clusters=100000)


def test_a_full_disk_stops_a_cache_write_cleanly_before_hdf5_fails(tmp_path, monkeypatch):
    # R14: a full disk during prepare ended in a segfault (exit 139) inside HDF5's write
    import shutil
    from collections import namedtuple

    from lmc_kornia.data.pipeline import cache

    path = _named_cache(tmp_path / "c.h5", "a", n=2)
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10 << 20, 9 << 20, 1 << 20))
    with cache.open_cache(path, "pairs", {"kind": "test"}) as f, pytest.raises(cache.DiskFullError) as err:
        cache.write_pair(f, "a9", {"pixels": np.zeros((50, 4)), "labels": np.ones(50)})
    assert err.value.errno == 28 and "every entry written so far is kept" in str(err.value)
    monkeypatch.undo()
    with cache.read_cache(path) as f:  # consistent, the pairs before the full disk kept
        assert sorted(f["pairs"]) == ["a0", "a1"]


def test_remaining_unchecked_settings_are_refused_by_name(tmp_path, caplog):
    # R17/R18: model.use_cr=maybe stored as a string, hloc_filter threshold=2 and evaluate
    # lmcnet_threshold=5 accepted, an empty cache's error without its file, init_from another
    # architecture with an INFO line only
    from lmc_kornia.cli.hloc_filter import run as hloc_run
    from lmc_kornia.data import PreparedPairs
    from lmc_kornia.data.pipeline.cache import open_cache
    from lmc_kornia.training.warm_start import init_from
    from lmc_kornia.twoview.pruners import LMCNetPruner
    from tests.helpers import CONF, compose

    with pytest.raises(ValueError, match="use_cr must be true or false, got 'maybe'"):
        LMCNet(use_cr="maybe")
    with pytest.raises(ValueError, match=r"lmcnet_threshold .* in \[0, 1\], got 5"):
        LMCNetPruner("pose-v2", threshold=5)
    cfg = compose(
        "hloc_filter",
        ["features=f.h5", "matches=m.h5", "pairs=p.txt", "output=o.h5", "threshold=2"],
        config_dir=CONF / "hloc",
    )
    with pytest.raises(ValueError, match=r"threshold .* in \[0, 1\], got 2"):
        hloc_run(cfg)
    empty = tmp_path / "empty.h5"
    open_cache(empty, "pairs").close()
    with pytest.raises(ValueError, match="empty.h5: the cache holds no pairs"):
        PreparedPairs(empty)
    module = LMCLightningModule(model={"channels": 16, "clusters": 8, "num_blocks": 1, "k_e": 8}, lmf=None)
    with caplog.at_level("WARNING"):
        init_from(module, "pose-v2")  # another width: few tensors fit
    assert "another architecture?" in caplog.text


def test_a_write_that_fails_midway_leaves_the_previous_file(tmp_path, monkeypatch):
    # R13: save_pretrained wrote in place (a full disk or a kill mid-write destroyed the old weight)
    r = LMCRefiner(channels=8, clusters=4, num_blocks=1, k_e=4)
    path = r.save_pretrained(tmp_path / "w.pt")
    before = path.read_bytes()

    def half_then_fail(obj, f, *a, **k):
        with open(f, "wb") as fh:
            fh.write(before[: len(before) // 2])
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", half_then_fail)
    with pytest.raises(OSError, match="No space left"):
        r.save_pretrained(path)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["w.pt"]


@pytest.mark.realdata
def test_prepare_checks_every_image_of_a_pairs_file_before_any_work(tmp_path, data_dir):
    # R18: prepare aborted mid-run on a missing image instead of checking up front
    from lmc_kornia.cli.prepare import prepare
    from tests.helpers import prepare_cfg

    fox = data_dir / "nerf_fox_a"
    lines = (fox / "pairs_with_gt.txt").read_text().splitlines()[:3]
    lines.append(lines[0].replace("images/0001.jpg", "images/missing.jpg", 1))
    (tmp_path / "pairs.txt").write_text("\n".join(lines) + "\n")
    out = tmp_path / "c.h5"
    with pytest.raises(FileNotFoundError, match=r"1 image\(s\) of its pairs not found.*missing.jpg"):
        prepare(prepare_cfg(source="pairs", pairs_file=tmp_path / "pairs.txt", image_dir=fox, output=out))
    assert not out.exists()
