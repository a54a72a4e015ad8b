"""Side information (ratio, mutual, match_scores) as network inputs: issue #25."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lmc_kornia import LMCNet, LMCRefiner
from lmc_kornia.model.side import descriptor_cues, side_tensor
from tests.helpers import coherent_motion

SMALL = {"channels": 16, "clusters": 8, "num_blocks": 1, "k_e": 8}
K = torch.tensor([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def _pair(n=150, seed=0):
    xs, _ = coherent_motion(n, 0.5, seed)
    return xs[..., :2] * 300 + 320, xs[..., 2:] * 300 + 320


def test_a_side_information_weight_names_what_is_missing():
    r = LMCRefiner(side_info=["ratio", "mutual", "match_scores"], **SMALL).eval()
    k0, k1 = _pair()
    ratio, mutual = torch.rand(1, 150), (torch.rand(1, 150) > 0.5).float()
    with pytest.raises(ValueError, match=r"ratio and mutual \(descriptor matching\) or match_scores") as err:
        r.score(k0, k1, K0=K, K1=K)
    assert "got none" in str(err.value)
    with pytest.raises(ValueError, match=r"missing: mutual= \(B, N\)"):
        r.score(k0, k1, K0=K, K1=K, ratio=ratio)
    with pytest.raises(ValueError, match="not given together"):
        r.score(k0, k1, K0=K, K1=K, ratio=ratio, mutual=mutual, match_scores=ratio)
    assert r.score(k0, k1, K0=K, K1=K, ratio=ratio, mutual=mutual).shape == (1, 150)
    assert r.score(k0, k1, K0=K, K1=K, match_scores=ratio).shape == (1, 150)
    with pytest.raises(ValueError, match=r"ratio must hold values in \[0, 1\]"):
        r.score(k0, k1, K0=K, K1=K, ratio=ratio + 1, mutual=mutual)
    with pytest.raises(ValueError, match=r"ratio must hold values .*NaN"):
        r.score(k0, k1, K0=K, K1=K, ratio=ratio.masked_fill(ratio > 0.5, float("nan")), mutual=mutual)
    with pytest.raises(ValueError, match=r"mutual must have shape \(B, N\) = \(1, 150\)"):
        r.score(k0, k1, K0=K, K1=K, ratio=ratio, mutual=mutual[0])
    with pytest.raises(ValueError, match="unknown side_info channels"):
        LMCNet(side_info=["lowe"])


def test_coordinates_only_weights_ignore_side_information():
    r = LMCRefiner(**SMALL).eval()
    k0, k1 = _pair()
    a = r.score(k0, k1, K0=K, K1=K)
    b = r.score(k0, k1, K0=K, K1=K, ratio=torch.rand(1, 150), mutual=torch.ones(1, 150))
    assert torch.equal(a, b)
    assert side_tensor([], {"ratio": torch.rand(1, 3)}, torch.zeros(1, 3, 4)) is None


def test_absent_channels_change_nothing_and_a_weight_widened_from_zero_is_its_source():
    # the encoding's decision (model/side.py): value and "present" flag per channel; a channel
    # not given (both 0) adds exactly nothing, a constant flag shifts the residual features
    torch.manual_seed(0)
    base = LMCNet(**SMALL).double().eval()
    side = LMCNet(side_info=["ratio", "mutual", "match_scores"], **SMALL).double().eval()
    sd = base.state_dict()
    w = sd["geom_embed.weight"]
    sd["geom_embed.weight"] = torch.cat([w, w.new_zeros(w.shape[0], 6, *w.shape[2:])], 1)
    side.load_state_dict(sd)
    xs, _ = coherent_motion(200, 0.4, 1, torch.float64)
    ref = base(xs)
    given = {
        "ratio": torch.rand(1, 200, dtype=torch.float64),
        "mutual": torch.ones(1, 200, dtype=torch.float64),
    }
    s = side_tensor(side.conf["side_info"], given, xs)
    assert s.shape == (1, 200, 6) and torch.equal(
        s[..., 3:], torch.tensor([1.0, 1.0, 0.0]).expand(1, 200, 3).double()
    )
    assert torch.allclose(side(xs, side=s), ref, atol=1e-10)  # zero columns: the source weight
    with torch.no_grad():
        side.geom_embed.weight[:, 6:] = torch.randn_like(side.geom_embed.weight[:, 6:])
    assert torch.allclose(side(xs, side=torch.zeros(1, 200, 6, dtype=torch.float64)), ref, atol=1e-10)
    flags_only = torch.cat([torch.zeros(1, 200, 3), torch.ones(1, 200, 3)], -1).double()
    assert not torch.allclose(side(xs, side=flags_only), ref, atol=1e-3)  # the flags are read
    assert not torch.allclose(side(xs, side=s), side(xs, side=flags_only), atol=1e-3)  # the values too


def test_the_dict_api_takes_side_information_per_match_and_batches_equal_single_calls():
    r = LMCRefiner(side_info=["ratio", "mutual"], **SMALL).eval()
    pairs = [_pair(120, 0), _pair(90, 1)]
    g = torch.Generator().manual_seed(0)
    cues = [(torch.rand(n, generator=g), (torch.rand(n, generator=g) > 0.5).float()) for n in (120, 90)]
    singles = []
    for (k0, k1), (ra, mu) in zip(pairs, cues):
        d = {
            "keypoints0": k0[0],
            "keypoints1": k1[0],
            "K0": K[None],
            "K1": K[None],
            "ratio": ra,
            "mutual": mu,
        }
        singles.append(r(d)["inlier_logits"])
    batch = {
        "keypoints0": torch.cat([p[0][0] for p in pairs]),
        "keypoints1": torch.cat([p[1][0] for p in pairs]),
        "batch_indexes": torch.cat([torch.zeros(120), torch.ones(90)]).long(),
        "K0": K[None],
        "K1": K[None],
        "ratio": torch.cat([c[0] for c in cues]),
        "mutual": torch.cat([c[1] for c in cues]),
    }
    out = r(batch)["inlier_logits"]
    assert torch.allclose(out, torch.cat(singles), atol=1e-4)
    with pytest.raises(ValueError, match="ratio must have 210 rows"):
        r({**batch, "ratio": batch["ratio"][:5]})


def test_descriptor_cues_are_those_the_training_caches_store():
    from lmc_kornia.twoview.matching import match_attributes

    g = torch.Generator().manual_seed(0)
    d0, d1 = torch.rand(300, 32, generator=g), torch.rand(250, 32, generator=g)
    m = match_attributes({"desc": d0}, {"desc": d1}, "nn")
    ratio, mutual = descriptor_cues(d0, d1, torch.from_numpy(m["idx"]))
    assert np.allclose(ratio.numpy(), m["ratio"], atol=1e-5)
    assert np.array_equal(mutual.numpy() > 0, m["mutual"])


def test_lmc_matcher_feeds_the_descriptors_cues_to_a_side_information_weight(tmp_path):
    from lmc_kornia import LMCMatcher

    r = LMCRefiner(side_info=["ratio", "mutual"], threshold=0.0, **SMALL)
    path = r.save_pretrained(tmp_path / "w.pt") or tmp_path / "w.pt"
    loaded = LMCRefiner.from_pretrained(path)
    assert loaded.net.conf["side_info"] == ["ratio", "mutual"]  # recorded in the weight
    g = torch.Generator().manual_seed(0)
    d1, d2 = torch.rand(100, 128, generator=g), torch.rand(120, 128, generator=g)
    lafs1 = torch.cat([torch.eye(2).repeat(1, 100, 1, 1), torch.rand(1, 100, 2, 1, generator=g) * 400], -1)
    lafs2 = torch.cat([torch.eye(2).repeat(1, 120, 1, 1), torch.rand(1, 120, 2, 1, generator=g) * 400], -1)
    scores, idxs = LMCMatcher(loaded, threshold=0.0)(d1, d2, lafs1, lafs2, hw1=(480, 640), hw2=(480, 640))
    assert idxs.shape == (100, 2) and scores.shape == (100, 1)


def test_training_batches_carry_the_side_channels_the_model_reads(tmp_path):
    from lmc_kornia.data import pad_collate
    from lmc_kornia.training.module import LMCLightningModule

    items = []
    for n in (50, 30):
        xs, labels = coherent_motion(n, 0.5, n)
        items.append(
            {
                "xs": xs[0].numpy(),
                "labels": labels[0].numpy() * 2.0 - 1,
                "ratio": np.full(n, 0.5),
                "mutual": np.ones(n),
            }
        )
    batch = pad_collate(items)
    assert batch["ratio"].shape == (2, 50) and float(batch["ratio"][1, 30:].abs().sum()) == 0
    module = LMCLightningModule(model={**SMALL, "side_info": ["ratio", "mutual"]}, lmf=None)
    assert module(batch).shape == (2, 50)
    with pytest.raises(ValueError, match="missing: mutual"):
        module({k: v for k, v in batch.items() if k != "mutual"})


def test_the_mutual_prefilter_scores_the_mutual_subset_as_if_given_alone():
    from lmc_kornia.model.side import PREFILTERED_LOGIT

    torch.manual_seed(0)
    r = LMCRefiner(side_info=["ratio", "mutual"], **SMALL).eval()
    assert r.prefilter == "mutual"  # "auto" for a weight that reads the mutual flag
    k0, k1 = _pair(200)
    g = torch.Generator().manual_seed(1)
    ratio, mutual = torch.rand(1, 200, generator=g), (torch.rand(1, 200, generator=g) > 0.4).float()
    full = r.score(k0, k1, K0=K, K1=K, ratio=ratio, mutual=mutual)
    keep = mutual[0] > 0.5
    alone = r.score(k0[:, keep], k1[:, keep], K0=K, K1=K, ratio=ratio[:, keep], mutual=mutual[:, keep])
    torch.testing.assert_close(full[0, keep], alone[0], atol=1e-4, rtol=1e-4)
    assert (full[0, ~keep] == PREFILTERED_LOGIT).all()
    # the dict API and a padded batch give the same
    d = {"keypoints0": k0[0], "keypoints1": k1[0], "K0": K, "K1": K, "ratio": ratio[0], "mutual": mutual[0]}
    out = r(d)
    torch.testing.assert_close(out["inlier_logits"], full[0], atol=1e-4, rtol=1e-4)
    assert not out["inliers"][~keep].any()
    # "none": every match is scored, as before the pre-filter
    r.prefilter = "none"
    assert not torch.allclose(r.score(k0, k1, K0=K, K1=K, ratio=ratio, mutual=mutual)[0, keep], alone[0])
    # no mutual match: every row dropped, no NaN; a learned matcher's input is not filtered
    r.prefilter = "mutual"
    none_kept = r.score(k0, k1, K0=K, K1=K, ratio=ratio, mutual=torch.zeros_like(mutual))
    assert (none_kept == PREFILTERED_LOGIT).all()
    learned = LMCRefiner(side_info=["ratio", "mutual", "match_scores"], **SMALL).eval()
    assert learned.prefilter == "mutual"
    scored = learned.score(k0, k1, K0=K, K1=K, match_scores=ratio)
    assert torch.isfinite(scored).all() and not (scored == PREFILTERED_LOGIT).any()
    # descriptor cues of a learned matcher's matches (match_scores given too): not filtered either
    with_scores = r.score(k0, k1, K0=K, K1=K, ratio=ratio, mutual=mutual, match_scores=ratio)
    r.prefilter = "none"
    assert torch.equal(with_scores, r.score(k0, k1, K0=K, K1=K, ratio=ratio, mutual=mutual))


def test_the_prefilter_setting_is_checked_against_the_weight():
    assert LMCRefiner(**SMALL).prefilter == "none"  # coordinates only: nothing to filter on
    with pytest.raises(ValueError, match="prefilter='mutual' needs a weight that reads the mutual flag"):
        LMCRefiner(prefilter="mutual", **SMALL)
    with pytest.raises(ValueError, match="prefilter must be one of"):
        LMCRefiner(prefilter="ratio", side_info=["ratio", "mutual"], **SMALL)
    assert LMCRefiner.from_pretrained("pose-v3").prefilter == "mutual"
    assert LMCRefiner.from_pretrained("pose-v3", prefilter="none").prefilter == "none"
    assert LMCRefiner.from_pretrained("pose-v2").prefilter == "none"


def test_the_evaluation_pruner_applies_the_refiners_prefilter(tmp_path):
    from lmc_kornia.twoview.geometry import normalize_matches
    from lmc_kornia.twoview.pruners import LMCNetPruner

    torch.manual_seed(0)
    path = LMCRefiner(side_info=["ratio", "mutual"], threshold=0.5, **SMALL).save_pretrained(
        tmp_path / "w.pt"
    )
    k0, k1 = _pair(200)
    g = torch.Generator().manual_seed(1)
    ratio, mutual = torch.rand(200, generator=g), (torch.rand(200, generator=g) > 0.4).float()
    px = torch.cat([k0[0], k1[0]], -1).double().numpy()
    rec = {"xs": normalize_matches(px, K.double().numpy(), K.double().numpy()), "norm": "intrinsics"}
    rec |= {"ratio": ratio.numpy(), "mutual": mutual.numpy() > 0}
    for pre in ("auto", "none"):
        pruner = LMCNetPruner(str(path), prefilter=pre)
        want = pruner.refiner(
            {"keypoints0": k0[0], "keypoints1": k1[0], "K0": K, "K1": K, "ratio": ratio, "mutual": mutual}
        )["inliers"]
        got = pruner(rec)
        assert np.array_equal(got, want.numpy()), pre
    assert not LMCNetPruner(str(path))(rec)[mutual.numpy() == 0].any()


@pytest.mark.parametrize("mode", ["nn", "mnn", "snn", "smnn"])
def test_lmc_matcher_matches_as_kornia_with_one_distance_matrix_for_matching_and_cues(mode):
    # a side-information weight: the distance matrix is computed once and handed to kornia's
    # match function and to descriptor_cues; the matches are kornia's DescriptorMatcher's
    import kornia.feature as KF

    from lmc_kornia import LMCMatcher

    g = torch.Generator().manual_seed(1)
    d1, d2 = torch.rand(300, 128, generator=g), torch.rand(320, 128, generator=g)
    lafs1 = torch.cat([torch.eye(2).repeat(1, 300, 1, 1), torch.rand(1, 300, 2, 1, generator=g) * 400], -1)
    lafs2 = torch.cat([torch.eye(2).repeat(1, 320, 1, 1), torch.rand(1, 320, 2, 1, generator=g) * 400], -1)
    r = LMCRefiner(side_info=["ratio", "mutual"], **SMALL)
    matcher = LMCMatcher(r, match_mode=mode, th=0.95, threshold=0.0)
    _, idxs = matcher(d1, d2, lafs1, lafs2, hw1=(480, 640), hw2=(480, 640))
    _, ref = KF.DescriptorMatcher(mode, 0.95)(d1, d2)
    assert len(ref) > 0 and torch.equal(idxs, ref)


def _item(n, seed, **cues):
    xs, labels = coherent_motion(n, 0.5, seed)
    return {"xs": xs[0].numpy(), "labels": labels[0].numpy() * 2.0 - 1, **cues}


def test_a_batch_mixing_descriptor_and_learned_matches_feeds_each_pair_its_own_channels():
    from lmc_kornia.data import pad_collate
    from lmc_kornia.model.side import batch_side

    sift = _item(40, 1, ratio=np.full(40, 0.5), mutual=np.ones(40))
    # LightGlue's matches: its scores, and the DISK descriptors' ratio and mutual flag too
    lg = _item(30, 2, ratio=np.full(30, 0.7), mutual=np.zeros(30), match_scores=np.full(30, 0.9))
    batch = pad_collate([sift, lg])
    assert batch["match_scores_given"].tolist() == [False, True] and batch["ratio_given"].all()
    s = batch_side(["ratio", "mutual", "match_scores"], batch)  # values then present flags
    assert s[0, :40, 3:].tolist() == [[1.0, 1.0, 0.0]] * 40 and float(s[0, 40:].abs().sum()) == 0
    assert s[1, :30, 3:].tolist() == [[0.0, 0.0, 1.0]] * 30  # the learned matcher's scores alone
    assert torch.allclose(s[1, :30, :3], torch.tensor([0.0, 0.0, 0.9]))
    assert float(s[1, 30:].abs().sum()) == 0
    d = batch_side(["ratio", "mutual"], batch)  # a descriptor-cue weight reads LightGlue's cues
    assert torch.allclose(d[1, :30], torch.tensor([0.7, 0.0, 1.0, 1.0]))
    # a pair that carries none of a weight's channels is refused, naming them
    with pytest.raises(ValueError, match="needs match_scores .* got none"):
        batch_side(["match_scores"], batch)


def test_side_tensor_rows_check_every_pair_of_the_batch():
    like = torch.zeros(2, 5, 4)
    given = {"ratio": torch.rand(2, 5), "mutual": torch.ones(2, 5)}
    rows = {"ratio": torch.tensor([True, False]), "mutual": torch.tensor([True, True])}
    with pytest.raises(ValueError, match="missing: ratio="):
        side_tensor(["ratio", "mutual"], given, like, rows=rows)
    full = side_tensor(["ratio", "mutual"], given, like)
    assert torch.equal(side_tensor(["ratio", "mutual"], given, like, rows={}), full)


def test_the_lightglue_regime_keeps_what_lightglue_keeps_at_a_drawn_filter_threshold():
    from lmc_kornia.data.pipeline.mix import InlierMix

    scores = np.linspace(0.0, 1.0, 101)
    labels = np.where(scores > 0.3, 1.0, -1.0)
    keep, mode = InlierMix(lightglue_range=(0.1, 0.1)).select(
        np.random.default_rng(0), labels, np.full(101, 0.5), np.ones(101), scores
    )
    assert mode == "lightglue" and np.array_equal(keep, np.flatnonzero(scores > 0.1))
    drawn = {
        len(InlierMix().select(np.random.default_rng(s), labels, None, None, scores)[0]) for s in range(20)
    }
    assert len(drawn) > 5 and max(drawn) <= 99 and min(drawn) >= 49  # thresholds in [0.01, 0.5]
    with pytest.raises(ValueError, match=r"lightglue_range must be \[lo, hi\] with 0 <= lo <= hi < 1"):
        InlierMix(lightglue_range=(0.5, 0.2))
    with pytest.raises(ValueError, match="ratio_range must be .* 0 < lo"):
        InlierMix(ratio_range=(0.0, 0.5))


def test_the_evaluation_pruner_gives_a_learned_matcher_weight_the_scores_alone(tmp_path):
    from lmc_kornia.twoview.pruners import LMCNetPruner

    torch.manual_seed(0)
    path = LMCRefiner(side_info=["ratio", "mutual", "match_scores"], **SMALL).save_pretrained(
        tmp_path / "w.pt"
    )
    pruner = LMCNetPruner(str(path), threshold=0.5, prefilter="none")
    xs, _ = coherent_motion(120, 0.5, 3, torch.float64)
    rng = np.random.default_rng(0)
    scores, ratio = rng.uniform(0, 1, 120), rng.uniform(0, 1, 120)
    rec = {"xs": xs[0].numpy(), "norm": "intrinsics", "ratio": ratio, "mutual": np.ones(120, bool)}
    both = pruner({**rec, "match_scores": scores})  # LightGlue's records carry all three
    with torch.no_grad():
        want = pruner.refiner.score_normalized(
            xs.float(), match_scores=torch.from_numpy(scores).float()[None]
        )
    assert np.array_equal(both, (pruner.refiner.probabilities(want) > 0.5)[0].numpy())
    assert pruner(rec).shape == (120,)  # descriptor matches: ratio and mutual


def test_init_from_maps_the_side_channels_by_name(tmp_path):
    from lmc_kornia.training.module import LMCLightningModule
    from lmc_kornia.training.warm_start import init_from

    torch.manual_seed(0)
    src = LMCRefiner(side_info=["ratio", "mutual"], **SMALL).eval()
    with torch.no_grad():  # side columns that matter: a copy by position would mix them up
        src.net.geom_embed.weight[:, 6:] = torch.randn_like(src.net.geom_embed.weight[:, 6:])
    path = src.save_pretrained(tmp_path / "src.pt")
    module = LMCLightningModule(model={**SMALL, "side_info": ["ratio", "mutual", "match_scores"]}, lmf=None)
    init_from(module, str(path))
    net = module.net.eval()
    xs, _ = coherent_motion(120, 0.5, 4)
    given = {"ratio": torch.rand(1, 120), "mutual": (torch.rand(1, 120) > 0.5).float()}
    with torch.no_grad():
        a = src.net(xs, side=side_tensor(src.net.conf["side_info"], given, xs))
        b = net(xs, side=side_tensor(net.conf["side_info"], given, xs))
    assert torch.allclose(a, b, atol=1e-5)  # the source on its own inputs
    w = net.geom_embed.weight.detach()
    assert float(w[:, [8, 11]].abs().sum()) == 0  # match_scores and its flag start at zero


def test_validation_takes_several_caches_each_read_as_alone(tmp_path):
    from lmc_kornia.data import PreparedDataModule
    from lmc_kornia.data.pipeline.mix import InlierMix
    from lmc_kornia.data.pipeline.prepared import PreparedPairs
    from tests.helpers import tiny_cache

    a, b = tiny_cache(tmp_path / "a.h5", "pairs", 3), tiny_cache(tmp_path / "b.h5", "pairs", 2)
    dm = PreparedDataModule(train=str(a), val=[str(a), str(b)], mix={}, num_workers=0)
    val = dm.dataset("val")
    assert len(val) == 5 and len(dm.dataset("test")) == 5
    alone = PreparedPairs(b, mix=InlierMix(), mix_seed=0)[1]  # the regimes of a cache validated alone
    assert val[4]["regime"] == alone["regime"] and np.array_equal(val[4]["pixels"], alone["pixels"])
