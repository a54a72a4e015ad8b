"""Property test: odd inputs to the refiner, the network and LMF give a clear error or a finite answer.

A seeded generator of a few hundred cases: random shapes (empty included), dtypes (16-, 32-,
64-bit floats, integers), masks (all false included), duplicated rows, degenerate geometry
(identical points, a line, no motion), extreme coordinates and NaN/Inf in real or padding rows.
Every call must either raise ``ValueError``/``TypeError`` or return finite outputs of the right
shape whose padding rows are exactly 0 (and, for the refiner, keep every input key).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lmc_kornia import LMCNet, LMCRefiner, laplacian_motion_fitting

DTYPES = [torch.float32, torch.float64, torch.float16, torch.bfloat16, torch.int64]


def _case(rng: np.random.Generator) -> dict:
    b = int(rng.integers(1, 4))
    n = int(rng.choice([0, 1, 2, 5, 9, 17, 40]))
    xs = rng.normal(size=(b, n, 4)) * 10 ** rng.uniform(-6, 6)
    kind = rng.choice(["plain", "duplicate", "same", "line", "static", "huge", "nan_pad", "nan_real", "inf"])
    if n and kind == "duplicate":
        xs[:, n // 2 :] = xs[:, : n - n // 2]
    elif kind == "same":
        xs[:] = xs[:, :1]
    elif kind == "line":
        t = rng.normal(size=(b, n, 1))
        xs = t * rng.normal(size=(1, 1, 4))
    elif kind == "static":
        xs[..., 2:] = xs[..., :2]
    elif kind == "huge":
        xs = xs * 1e30
    mask = rng.random((b, n)) > rng.choice([0.0, 0.3, 1.0])
    if n and kind == "nan_pad":
        xs[~mask] = np.nan
    if n and kind == "nan_real":
        xs[0, 0, 0] = np.nan
        mask[0, 0] = True
    if n and kind == "inf":
        xs[..., 1] = np.inf
    dtype = DTYPES[int(rng.integers(len(DTYPES)))]
    t = torch.from_numpy(xs)
    t = t.to(dtype) if dtype.is_floating_point else t.round().clamp(-1e6, 1e6).to(dtype)
    return {"xs": t, "mask": torch.from_numpy(mask), "use_mask": bool(rng.random() < 0.7), "kind": kind}


def _check_rows(out: torch.Tensor, shape: tuple, mask: torch.Tensor | None) -> None:
    assert out.shape == shape
    assert torch.isfinite(out.float()).all()
    if mask is not None and out.numel():
        assert (out[~mask] == 0).all()


NET = LMCNet(channels=8, clusters=4, num_blocks=1, k_e=4).eval()
REFINER = LMCRefiner(channels=8, clusters=4, num_blocks=1, k_e=4, normalization="image").eval()


@pytest.mark.parametrize("seed", range(10))
def test_network_and_lmf_give_clear_errors_or_finite_outputs(seed):
    rng = np.random.default_rng(seed)
    for _ in range(15):
        case = _case(rng)
        xs, mask = case["xs"], case["mask"] if case["use_mask"] else None
        for fn in (NET, lambda x, mask: laplacian_motion_fitting(x, k_e=8, mask=mask)["score"]):
            try:
                with torch.no_grad():
                    out = fn(xs, mask=mask)
            except (ValueError, TypeError) as err:
                assert str(err)  # a message, not a bare exception
                continue
            _check_rows(out, tuple(xs.shape[:2]), mask)


@pytest.mark.parametrize("seed", range(10))
def test_refiner_gives_clear_errors_or_finite_outputs_and_keeps_every_key(seed):
    rng = np.random.default_rng(100 + seed)
    for _ in range(15):
        case = _case(rng)
        xs = case["xs"]
        b, n = xs.shape[:2]
        flat = xs.reshape(b * n, 4)
        bidx = torch.arange(b).repeat_interleave(n)
        hw = rng.choice([(480, 640), (1, 1), (0, 100)])
        data = {
            "keypoints0": flat[:, :2],
            "keypoints1": flat[:, 2:],
            "batch_indexes": bidx,
            "hw0": tuple(int(v) for v in hw),
            "hw1": (480, 640),
            "confidence": torch.rand(b * n),
        }
        try:
            out = REFINER(data)
        except (ValueError, TypeError) as err:
            assert str(err)
            continue
        assert set(data) <= set(out) and out["confidence"] is data["confidence"]
        for key in ("inlier_logits", "inlier_probs"):
            _check_rows(out[key], (b * n,), None)
        assert out["inliers"].dtype == torch.bool and out["inliers"].shape == (b * n,)


def _matcher_case(rng: np.random.Generator) -> tuple:
    n1, n2 = (int(rng.choice([0, 1, 2, 9, 40])) for _ in range(2))
    d = int(rng.choice([8, 128]))
    desc1 = torch.from_numpy(rng.normal(size=(n1, d)))
    desc2 = torch.from_numpy(rng.normal(size=(n2, d if rng.random() < 0.9 else d + 1)))
    lafs1 = torch.cat(
        [torch.eye(2).repeat(1, n1, 1, 1), torch.from_numpy(rng.random((1, n1, 2, 1)) * 400)], -1
    )
    lafs2 = torch.cat(
        [torch.eye(2).repeat(1, n2, 1, 1), torch.from_numpy(rng.random((1, n2, 2, 1)) * 400)], -1
    )
    kind = rng.choice(
        ["plain", "nan_desc", "inf_laf", "int_desc", "flat_laf", "wrong_count", "no_size", "zero_size"]
    )
    hw: dict = {"hw1": (480, 640), "hw2": (480, 640)}
    if kind == "nan_desc" and n1:
        desc1[0, 0] = float("nan")
    elif kind == "inf_laf" and n2:
        lafs2[0, 0, 0, 2] = float("inf")
    elif kind == "int_desc":
        desc1 = desc1.long()
    elif kind == "flat_laf":
        lafs1 = lafs1.reshape(-1)
    elif kind == "wrong_count":
        lafs1 = lafs1[:, : max(n1 - 1, 0)]
    elif kind == "no_size":
        hw = {}
    elif kind == "zero_size":
        hw = {"hw1": (0, 0), "hw2": (480, 640)}
    return (
        desc1.float() if desc1.is_floating_point() else desc1,
        desc2.float(),
        lafs1.float(),
        lafs2.float(),
        hw,
    )


@pytest.mark.parametrize("seed", range(10))
def test_lmc_matcher_gives_clear_errors_or_valid_matches(seed):
    from lmc_kornia import LMCMatcher

    matcher = LMCMatcher(LMCRefiner(channels=8, clusters=4, num_blocks=1, k_e=4))
    rng = np.random.default_rng(200 + seed)
    for _ in range(20):
        desc1, desc2, lafs1, lafs2, hw = _matcher_case(rng)
        try:
            scores, idxs = matcher(desc1, desc2, lafs1, lafs2, **hw)
        except ValueError as err:
            assert str(err)
            continue
        assert scores.shape[1] == 1 and idxs.shape[1] == 2 and len(scores) == len(idxs)
        assert torch.isfinite(scores).all() and ((scores >= 0) & (scores <= 1)).all()
        if len(idxs):
            assert int(idxs[:, 0].max()) < len(desc1) and int(idxs[:, 1].max()) < len(desc2)


#: a bad setting per command line tool, and what its error must name
CLI_CASES = [
    ("train", ["trainer.val_check_interval=0"], "val_check_interval"),
    ("train", ["ckpt_path=/nonexistent/last.ckpt"], "/nonexistent/last.ckpt"),
    ("evaluate", ["pruners=[none,bogus]"], "bogus"),
    ("prepare", ["merge=[]", "output=x.h5"], "at least one input"),
    (
        "prepare",
        ["source=pairs", "pairs_file=/nonexistent/pairs.txt", "output=x.h5"],
        "/nonexistent/pairs.txt",
    ),
    (
        "hloc_filter",
        ["features=/nonexistent/f.h5", "matches=m.h5", "pairs=p.txt", "output=o.h5"],
        "/nonexistent/f.h5",
    ),
]


@pytest.mark.slow
@pytest.mark.parametrize(("command", "args", "named"), CLI_CASES)
def test_command_line_tools_exit_2_with_a_message_naming_the_bad_input(command, args, named, tmp_path):
    import subprocess
    import sys

    cmd = [sys.executable, "-m", f"lmc_kornia.{command}", *args, f"hydra.run.dir={tmp_path / 'h'}"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert res.returncode == 2, res.stderr[-2000:]
    assert f"lmc_kornia {command}: error:" in res.stderr and named in res.stderr
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "o.h5").exists()


def _hloc_case(rng: np.random.Generator, folder) -> tuple:
    import h5py

    n0, n1 = int(rng.integers(0, 40)), int(rng.integers(1, 40))
    feats, matches, pairs = folder / "features.h5", folder / "matches.h5", folder / "pairs.txt"
    kind = rng.choice(
        [
            "plain",
            "no_keypoints",
            "no_size",
            "nan_kpts",
            "bad_index",
            "short_matches",
            "float_matches",
            "no_scores",
            "missing_image",
            "missing_pair",
            "bad_pairs_line",
            "no_descriptors",
        ]
    )
    with h5py.File(feats, "w") as f:
        for name, n in (("a.jpg", n0), ("b.jpg", n1)):
            if kind == "missing_image" and name == "b.jpg":
                continue
            g = f.create_group(name)
            if kind != "no_keypoints":
                k = rng.random((n, 2)) * 400
                if kind == "nan_kpts" and n:
                    k[0, 0] = np.nan
                g["keypoints"] = k.astype(np.float32)
            if kind != "no_descriptors":
                g["descriptors"] = rng.random((16, n)).astype(np.float32)
            if kind != "no_size":
                g["image_size"] = np.array([640, 480])
    with h5py.File(matches, "w") as f:
        if kind != "missing_pair":
            m = np.where(rng.random(n0) < 0.7, rng.integers(0, n1, n0), -1).astype(np.int32)
            if kind == "bad_index" and n0:
                m[0] = n1 + 5
            if kind == "short_matches":
                m = m[: max(n0 - 1, 0)]
            if kind == "float_matches":
                m = m.astype(np.float32) + 0.5
            g = f.create_group("a.jpg/b.jpg")
            g["matches0"] = m
            if kind != "no_scores":
                g["matching_scores0"] = rng.random(len(m)).astype(np.float16)
    pairs.write_text("a.jpg\n" if kind == "bad_pairs_line" else "a.jpg b.jpg\n")
    return feats, matches, pairs, kind


@pytest.mark.parametrize("seed", range(4))
def test_hloc_filter_gives_clear_errors_or_a_complete_output(seed, tmp_path):
    # #26: malformed hloc files give a ValueError naming the file, image or pair, never a raw
    # KeyError/IndexError, and never a partial output
    from lmc_kornia.hloc import filter_matches

    refiner = LMCRefiner(channels=8, clusters=4, num_blocks=1, k_e=4).eval()
    rng = np.random.default_rng(300 + seed)
    for i in range(25):
        folder = tmp_path / f"c{i}"
        folder.mkdir()
        feats, matches, pairs, kind = _hloc_case(rng, folder)
        out = folder / "out.h5"
        try:
            counts = filter_matches(feats, matches, pairs, out, refiner)
        except (ValueError, FileNotFoundError) as err:
            assert str(err), kind
            named = ("a.jpg", "b.jpg", str(feats), str(matches), str(pairs))
            assert any(n in str(err) for n in named), (kind, str(err))
            assert not out.exists() and not [p for p in folder.iterdir() if p.name.startswith(".")], kind
            continue
        assert out.is_file() and counts["pairs"] + counts["missing"] == 1, kind
