"""Exporting LMCNet: ``torch.export`` and ONNX of :meth:`~lmc_kornia.LMCNet.forward_graph`, with the kNN
graph and the eigenpairs (which no exporter traces) as inputs from :func:`graph_inputs`; dynamic B, N.

Example::

    net = LMCRefiner.from_pretrained("pose-v2").net
    knn_idx, vals, vecs = graph_inputs(net, xs)
    export_onnx(net, "lmcnet.onnx", (xs, knn_idx, vals, vecs))
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from lmc_kornia.model.network import LMCNet
from lmc_kornia.model.side import SIDE_CHANNELS, side_tensor


class GraphInputNet(nn.Module):
    """An eval-mode :class:`LMCNet` whose inputs are the correspondences and their graph."""

    def __init__(self, net: LMCNet) -> None:
        super().__init__()
        if net.conf["spectral"] != "eig":
            raise ValueError(
                "only spectral='eig' models take eigenpairs as inputs (this one solves (I + ηL))"
            )
        self.net = net.eval()

    def forward(
        self,
        xs: Tensor,
        knn_idx: Tensor,
        eigvals: Tensor,
        eigvecs: Tensor,
        extra0: Tensor | None = None,
        extra1: Tensor | None = None,
        extra2: Tensor | None = None,
    ) -> Tensor:
        # extra0, 1, 2: the inputs of extra_inputs(net), in that order (named positions, not
        # *args: torch.export takes a varargs tuple as one input)
        extra = [t for t in (extra0, extra1, extra2) if t is not None]
        given = dict(zip(extra_inputs(self.net), extra, strict=True))
        return self.net.forward_graph(xs, knn_idx, eigvals, eigvecs, **given)


def extra_inputs(net: LMCNet) -> list[str]:
    """The exported program's inputs after ``xs, knn_idx, eigvals, eigvecs``, in order:
    ``image_feats``, ``geom_feats`` (LMCNet-F), ``side`` (weights with side information)."""
    c = net.conf
    names = [
        n for n, dim in (("image_feats", c["image_feats_dim"]), ("geom_feats", c["geom_feats_dim"])) if dim
    ]
    return names + (["side"] if c["side_info"] else [])


def graph_inputs(net: LMCNet, xs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``knn_idx`` :math:`(B, N, k)`, ``eigvals``, ``eigvecs`` of ``xs`` with ``net``'s graph settings.

    Raises:
        ValueError: an item with at most ``knn`` correspondences (its neighbour slots would be
            padding, which the exported program does not take).
    """
    c = net.conf
    if xs.shape[1] <= c["knn"]:
        raise ValueError(
            f"the exported network needs more than knn = {c['knn']} correspondences, got {xs.shape[1]}"
        )
    lap, vals, vecs = net.graph(xs)
    dtype = net.predictor.weight.dtype
    return lap.knn_idx, vals.to(dtype), vecs.to(dtype)


def _dynamic(n_inputs: int) -> tuple:
    batch, n = torch.export.Dim("batch", min=1), torch.export.Dim("n", min=16)
    shapes: list = [{0: batch, 1: n}, {0: batch, 1: n}, {0: batch}, {0: batch, 1: n}]
    shapes += [{0: batch, 1: n}] * (n_inputs - 4)
    return tuple(shapes)


def _traceable(example: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
    """The example with a batch of two: the exporter specialises a size-1 dimension to a constant."""
    return tuple(torch.cat([t, t]) for t in example) if example[0].shape[0] == 1 else example


def export_program(net: LMCNet, example: tuple[Tensor, ...]) -> torch.export.ExportedProgram:
    """``torch.export`` of :class:`GraphInputNet` with a dynamic batch and number of matches."""
    module = GraphInputNet(net)
    with torch.no_grad():
        return torch.export.export(module, _traceable(example), dynamic_shapes=_dynamic(len(example)))


def export_onnx(net: LMCNet, path: str | Path, example: tuple[Tensor, ...], opset: int = 18) -> Path:
    """The network as an ONNX file (inputs ``xs, knn_idx, eigvals, eigvecs`` and
    :func:`extra_inputs`, output ``logits``), through ``torch.onnx.export(dynamo=True)``."""
    names = ["xs", "knn_idx", "eigvals", "eigvecs", *extra_inputs(net)]
    if len(example) != len(names):
        raise ValueError(
            f"this network's exported inputs are {names}; the example has {len(example)} tensors"
        )
    path = Path(path)
    with torch.no_grad():
        torch.onnx.export(
            GraphInputNet(net),
            _traceable(example),
            str(path),
            input_names=names,
            output_names=["logits"],
            dynamic_shapes=_dynamic(len(example)),
            opset_version=opset,
            dynamo=True,
        )
    return path


def export_inputs_of(refiner: Any, data: Mapping[str, Any]) -> tuple[Tensor, ...]:
    """Every input of the exported network for one pair of :meth:`LMCRefiner.forward`'s dict.

    Args:
        refiner: an :class:`~lmc_kornia.LMCRefiner` (its ``normalize`` and ``net``).
        data: ``keypoints0/1`` :math:`(N, 2)`, ``K0/K1`` or ``hw0/hw1``, and the weight's
            LMCNet-F features and side information; no ``batch_indexes`` beyond 0.

    Returns:
        ``(xs, knn_idx, eigvals, eigvecs, *extra)`` with batch 1, in the order of
        :func:`extra_inputs`. The normalisation, the kNN query and the eigen-solve run here;
        every row is given (with ``prefilter="mutual"``, drop the rows with ``mutual`` 0 first).

    Raises:
        ValueError: more than one pair, at most ``knn`` matches, or a bad input.
    """
    bidx = data.get("batch_indexes")
    if isinstance(bidx, Tensor) and bidx.numel() and bool((bidx != 0).any()):
        raise ValueError("export_inputs takes one pair: batch_indexes must be all 0")
    k0, k1 = data.get("keypoints0"), data.get("keypoints1")
    if not isinstance(k0, Tensor) or not isinstance(k1, Tensor) or k0.dim() != 2 or k0.shape != k1.shape:
        raise ValueError("export_inputs needs keypoints0 and keypoints1 of one shape (N, 2)")
    m = torch.ones(1, k0.shape[0], dtype=torch.bool, device=k0.device)
    xs = refiner.normalize(
        k0[None], k1[None], data.get("K0"), data.get("K1"), data.get("hw0"), data.get("hw1")
    )
    xs = xs.to(refiner.net.predictor.weight.dtype)
    given = {k: data[k][None] if isinstance(data.get(k), Tensor) else None for k in SIDE_CHANNELS}
    extra = {"side": side_tensor(refiner.net.conf["side_info"], given, xs, m)}
    for key in ("image_feats", "geom_feats"):
        if isinstance(data.get(key), Tensor):
            extra[key] = data[key][None].to(xs.dtype)
    missing = [k for k in extra_inputs(refiner.net) if extra.get(k) is None]
    if missing:
        raise ValueError(f"this weight's exported network also takes {missing}; give them in the dict")
    return (xs, *graph_inputs(refiner.net, xs), *(extra[k] for k in extra_inputs(refiner.net)))
