"""Adaptive width (#30): pruning heads, which rows they drop, and the later blocks on the rest."""

from __future__ import annotations

import pytest
import torch

from lmc_kornia import LMCRefiner
from lmc_kornia.data import SyntheticDataModule
from lmc_kornia.model import LMCNet
from lmc_kornia.model.pruning import PRUNE_MIN_KEEP, survivors
from lmc_kornia.training.module import LMCLightningModule
from tests.helpers import quiet_trainer

SMALL = {"channels": 16, "clusters": 8, "num_blocks": 3, "k_e": 8}


def _xs(b=1, n=200, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, n, 4, generator=g) * 2 - 1


def _net(**conf) -> LMCNet:
    torch.manual_seed(0)
    return LMCNet(**{**SMALL, "prune_heads": [1, 2], **conf}).eval()


def _constant_head(net: LMCNet, block: int, logit: float) -> None:
    """Make the head after ``block`` give every row the same logit."""
    head = net.prune_heads[str(block)]
    head.conv.weight.data.zero_()
    head.conv.bias.data.fill_(logit)


def test_heads_leave_the_network_unchanged_without_pruning():
    plain = LMCNet(**SMALL).eval()
    net = _net()
    missing, unexpected = net.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("prune_heads.") for k in missing)
    xs = _xs(2)
    with torch.no_grad():
        ref = plain(xs)
        logits, heads = net(xs, return_heads=True)
        assert torch.equal(net(xs), ref) and torch.equal(logits, ref)
        assert sorted(heads) == [1, 2] and all(h.shape == (2, 200) for h in heads.values())
        # a threshold of 0 drops nothing, and training mode never prunes
        _constant_head(net, 1, -8.0)
        net.set_pruning(after=1, threshold=0.0)
        assert torch.equal(net(xs), ref)
        net.set_pruning(threshold=0.05).train()
        plain.train()
        assert torch.allclose(net(xs), plain(xs), atol=1e-6)


def test_pruned_rows_keep_their_head_logit_and_the_rest_run_the_later_blocks_on_their_own_graph():
    net = _net()
    _constant_head(net, 1, -5.0)  # every row below 0.05: only the floor of 64 rows stays
    net.set_pruning(after=1, threshold=0.05)
    xs = _xs(n=200)
    with torch.no_grad():
        out = net(xs)
        # by hand: the first block on the whole graph, then blocks 2-3 on the first 64 rows
        # (equal head logits: the stable ranking keeps the lowest indices) with their own graph
        m = torch.ones(1, 200, dtype=torch.bool)
        knn, smoother, mask = net._graph_parts(xs, m)
        f = net.blocks[0](net._embed(xs, smoother, mask, None, None, None), knn, smoother, mask)
        sub = xs[:, :PRUNE_MIN_KEEP]
        knn2, smoother2, mask2 = net._graph_parts(sub, torch.ones(1, PRUNE_MIN_KEEP, dtype=torch.bool))
        g = f[:, :, :PRUNE_MIN_KEEP]
        for block in net.blocks[1:]:
            g = block(g, knn2, smoother2, mask2)
        expected = net._predict(g, mask2)
    assert torch.allclose(out[:, :PRUNE_MIN_KEEP], expected, atol=1e-5)
    assert torch.equal(out[:, PRUNE_MIN_KEEP:], torch.full((1, 200 - PRUNE_MIN_KEEP), -5.0))
    assert not torch.allclose(out[:, :PRUNE_MIN_KEEP], _net()(xs)[:, :PRUNE_MIN_KEEP], atol=1e-3)


def test_a_padded_pruned_item_gets_what_it_gets_alone():
    net = _net()
    head = net.prune_heads["2"]
    with torch.no_grad():
        head.conv.bias.data -= float(net(_xs(), return_heads=True)[1][2].median())  # half below 0.5
    net.set_pruning(after=2, threshold=0.5)
    xs = _xs(2, 300, seed=1)
    mask = torch.ones(2, 300, dtype=torch.bool)
    mask[1, 180:] = False
    with torch.no_grad():
        both = net(xs, mask=mask)
        alone = net(xs[1:, :180])
        first = net(xs[:1])
    assert torch.allclose(both[1, :180], alone[0], atol=1e-4) and torch.equal(both[1, 180:], torch.zeros(120))
    assert torch.allclose(both[0], first[0], atol=1e-4)
    assert torch.isfinite(both).all()


def test_survivors_keep_confident_rows_a_floor_per_item_and_skip_small_drops():
    n = 100
    head = torch.linspace(-6, 6, n)[None].repeat(2, 1)
    mask = torch.ones(2, n, dtype=torch.bool)
    mask[1, 90:] = False
    keep = survivors(head, mask, 0.5)
    assert keep is not None and not keep[1, 90:].any()
    # item 0: its 50 rows above logit 0, raised to the 64 highest; item 1: 64 of its 90 real rows
    assert int(keep[0].sum()) == PRUNE_MIN_KEEP and bool(keep[0, -PRUNE_MIN_KEEP:].all())
    assert int(keep[1].sum()) == PRUNE_MIN_KEEP and bool(keep[1, 90 - PRUNE_MIN_KEEP : 90].all())
    # dropping fewer than a fifth of the rows is not worth a second graph: no pruning
    assert survivors(head, mask, 0.0025) is None
    # items smaller than the floor keep every row
    small = survivors(torch.full((1, 40), -9.0), None, 0.5)
    assert small is None


@pytest.mark.parametrize(
    ("conf", "message"),
    [
        ({"prune_heads": [0]}, "prune_heads must list blocks in"),
        ({"prune_heads": [3]}, "prune_heads must list blocks in"),
        ({"prune_heads": [1, 1]}, "lists a block twice"),
        ({"prune_heads": "1"}, "prune_heads must list"),
        ({"prune_heads": [1], "prune_after": 2}, "prune_after must be 0"),
        ({"prune_heads": [1], "prune_after": True}, "prune_after must be 0"),
        ({"prune_heads": [1], "prune_threshold": 1.0}, "prune_threshold must be a probability"),
        ({"prune_heads": [1], "prune_threshold": -0.1}, "prune_threshold must be a probability"),
    ],
)
def test_bad_pruning_options_are_refused_by_name(conf, message):
    with pytest.raises(ValueError, match=message):
        LMCNet(**{**SMALL, **conf})


def test_set_pruning_checks_and_round_trips_through_a_checkpoint(tmp_path):
    ref = LMCRefiner(**SMALL, prune_heads=[2], normalization="image")
    with pytest.raises(ValueError, match="prune_after must be 0"):
        ref.set_pruning(after=1)
    ref.set_pruning(after=2, threshold=0.1)
    path = ref.save_pretrained(tmp_path / "w.pt")
    loaded = LMCRefiner.from_pretrained(path)
    assert loaded.net.conf["prune_after"] == 2 and loaded.net.conf["prune_threshold"] == 0.1
    k0 = torch.rand(1, 150, 2) * 400
    k1 = k0 + torch.randn(1, 150, 2)
    hw = (400, 400)
    assert torch.equal(ref.score(k0, k1, hw0=hw, hw1=hw), loaded.score(k0, k1, hw0=hw, hw1=hw))


def test_training_only_the_heads_leaves_every_other_tensor_as_it_was():
    torch.manual_seed(0)
    module = LMCLightningModule(
        model={**SMALL, "prune_heads": [1, 2]}, trainable=["prune_heads"], lmf=None, geom_loss_weight=0.0
    )
    before = {k: v.clone() for k, v in module.net.state_dict().items()}
    dm = SyntheticDataModule(batch_size=2, n_range=(80, 120), val_size=2)
    trainer = quiet_trainer(4, 4)
    trainer.fit(module, datamodule=dm)
    after = module.net.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("prune_heads.") for k in changed)
    assert {"prune_heads.1.conv.weight", "prune_heads.2.bn.running_mean"} <= changed
    metrics = trainer.callback_metrics
    assert {"val/loss_prune", "val/prune1_kept", "val/prune2_recall"} <= set(metrics)
    assert 0 <= float(metrics["val/prune1_kept"]) <= 1


def test_an_unknown_trainable_prefix_is_named():
    with pytest.raises(ValueError, match="'heads' names no parameter"):
        LMCLightningModule(model=SMALL, trainable=["heads"])


def test_the_onnxruntime_backend_runs_a_pruning_network_eagerly(tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from lmc_kornia.model.onnx_backend import OnnxNetwork

    net = _net(num_blocks=2, prune_heads=[1])
    onnx = OnnxNetwork(net, tmp_path)
    xs = _xs()
    assert onnx.supports(xs)
    net.set_pruning(after=1)
    assert not onnx.supports(xs)
