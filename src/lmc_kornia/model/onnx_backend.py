"""LMCNet's network in onnxruntime: the ``backend="onnxruntime"`` of :class:`~lmc_kornia.LMCRefiner`.

The kNN graph and the eigen-solve stay in torch (:func:`~lmc_kornia.model.export.graph_inputs`);
only :meth:`~lmc_kornia.LMCNet.forward_graph`, exported to ONNX once, runs in onnxruntime's CPU
kernels, which fuse what eager PyTorch runs op by op (docs/speed.md has the times). The export
takes tens of seconds, so the file is cached, named by a hash of the configuration, the weights
and the torch, onnxruntime and package versions. Written here because neither torch nor
onnxruntime keeps an exported module in step with a changing ``nn.Module`` or falls back to eager
for inputs the exported graph does not take (padding masks, ``N <= k_e``, float64, CUDA).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lmc_kornia.files import atomic_path
from lmc_kornia.model.export import GraphInputNet, _dynamic, _traceable, extra_inputs, graph_inputs
from lmc_kornia.model.network import LMCNet

OPSET = 18


#: submodule assignments anywhere in the process (a global torch hook that changes nothing): an
#: OnnxNetwork lists its network's tensors again when the count moves
_SUBMODULES_SET = [0]


def _count_submodule(module: torch.nn.Module, name: str, submodule: torch.nn.Module | None) -> None:
    _SUBMODULES_SET[0] += 1


torch.nn.modules.module.register_module_module_registration_hook(_count_submodule)


def onnx_cache_dir() -> Path:
    """``$LMC_KORNIA_CACHE/onnx``, else ``$XDG_CACHE_HOME/lmc_kornia/onnx`` (``~/.cache`` by default)."""
    root = os.environ.get("LMC_KORNIA_CACHE")
    if root:
        return Path(root) / "onnx"
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "lmc_kornia" / "onnx"


def _import_onnxruntime():
    try:
        import onnxruntime
        import onnxscript  # noqa: F401  (torch's ONNX exporter needs it)
    except ImportError as err:
        raise ImportError(
            f"backend='onnxruntime' needs onnxruntime and onnxscript ({err.name} is missing): "
            "pip install 'lmc_kornia[export]'"
        ) from err
    return onnxruntime


def weights_fingerprint(net: LMCNet) -> str:
    """A sha256 of ``net``'s configuration, its weights and the exporter's versions (hex, 16 digits)."""
    import onnxruntime

    from lmc_kornia._version import __version__

    h = hashlib.sha256()
    head = {"conf": net.conf, "torch": torch.__version__, "ort": onnxruntime.__version__, "lmc": __version__}
    h.update(json.dumps(head, sort_keys=True, default=str).encode())
    h.update(str(OPSET).encode())
    for name, t in net.state_dict().items():
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


def _export_bytes(net: LMCNet) -> bytes:
    """The ONNX model of :class:`~lmc_kornia.model.export.GraphInputNet` (dynamic B and N) as bytes."""
    n = max(64, net.conf["k_e"] + 1, net.conf["knn"] + 1)
    gen = torch.Generator().manual_seed(0)
    xs = torch.rand(1, n, 4, generator=gen, dtype=net.predictor.weight.dtype) * 2 - 1
    extra = []
    for name in extra_inputs(net):
        width = {"image_feats": net.conf["image_feats_dim"], "geom_feats": net.conf["geom_feats_dim"]}
        extra.append(torch.rand(1, n, width.get(name, 2 * len(net.conf["side_info"])), generator=gen))
    example = (xs, *graph_inputs(net, xs), *extra)
    names = ["xs", "knn_idx", "eigvals", "eigvecs", *extra_inputs(net)]
    quiet, log = io.StringIO(), logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)  # e.g. "torchvision is not installed. Skipping torchvision::nms"
    with warnings.catch_warnings(), contextlib.redirect_stdout(quiet), torch.no_grad():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            GraphInputNet(net),
            _traceable(example),
            None,
            input_names=names,
            output_names=["logits"],
            dynamic_shapes=_dynamic(len(example)),
            opset_version=OPSET,
            dynamo=True,
        )
    log.setLevel(level)
    return program.model_proto.SerializeToString()


class OnnxNetwork:
    """``net``'s exported network in onnxruntime, kept equal to ``net``'s current weights.

    Args:
        net: an eval-mode ``spectral="eig"`` :class:`~lmc_kornia.LMCNet` (float32).
        cache_dir: where the exported file is kept (default :func:`onnx_cache_dir`); an
            unwritable folder keeps the model in memory.

    Call it with what :meth:`LMCNet.forward` takes; :meth:`supports` says whether the inputs
    fit the exported graph (else the caller runs ``net`` eagerly). Sessions are made per torch
    thread count (``torch.get_num_threads()`` at the call), with spinning threads off, since the
    torch graph and eigen-solve run on the same cores right before.

    Raises:
        ImportError: onnxruntime or onnxscript is not installed.
        ValueError: a ``spectral="solve"`` model (no eigenpairs to give the exported graph).
    """

    def __init__(self, net: LMCNet, cache_dir: str | os.PathLike | None = None) -> None:
        self._ort = _import_onnxruntime()
        GraphInputNet(net)  # refuses spectral="solve" models with a clear message
        self.net = net
        self.cache_dir = Path(cache_dir) if cache_dir is not None else onnx_cache_dir()
        self._model: bytes | Path | None = None
        self._stamp: tuple = ()
        self._listed = -1
        self._dicts: list[dict] = []
        self._sessions: dict[int, object] = {}
        self.path: Path | None = None
        self._refresh()

    def __getstate__(self) -> dict:  # sessions do not pickle or deepcopy; made again on use
        state = dict(self.__dict__)
        state["_sessions"], state["_ort"] = {}, None
        state["_listed"], state["_dicts"] = -1, []  # listed again from the copy's own modules
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._ort = _import_onnxruntime()

    def _weights_stamp(self) -> tuple:
        # in-place updates (load_state_dict, an optimizer step) bump a tensor's version counter, a
        # replaced tensor changes its id. Read from the modules' own parameter and buffer dicts,
        # listed again after any submodule assignment in the process (_SUBMODULES_SET): walking
        # state_dict() on every call took 9 % of a call at N = 600
        if self._listed != _SUBMODULES_SET[0] or not self._dicts:
            self._listed = _SUBMODULES_SET[0]
            self._dicts = [d for m in self.net.modules() for d in (m._parameters, m._buffers)]
        return tuple((id(t), t._version) for d in self._dicts for t in d.values() if t is not None)

    def _refresh(self) -> None:
        stamp = self._weights_stamp()
        if stamp == self._stamp:
            return
        key = weights_fingerprint(self.net)
        path = self.cache_dir / f"lmcnet-{key}.onnx"
        if self.path != path:
            self._sessions = {}
            if path.is_file():
                self._model, self.path = path, path
            else:
                data = _export_bytes(self.net)
                try:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    with atomic_path(path) as tmp:
                        tmp.write_bytes(data)
                    self._model = path
                except OSError:  # a read-only home: keep the model in memory
                    self._model = data
                self.path = path
        self._stamp = stamp

    def _session(self):
        threads = torch.get_num_threads()
        if threads not in self._sessions:
            opts = self._ort.SessionOptions()
            opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
            model = str(self._model) if isinstance(self._model, Path) else self._model
            self._sessions[threads] = self._ort.InferenceSession(
                model, opts, providers=["CPUExecutionProvider"]
            )
        return self._sessions[threads]

    def supports(self, xs: Tensor) -> bool:
        """Whether items of ``xs`` :math:`(B, N, 4)` can run exported: float32 on the CPU, an
        eval-mode network (items of at most ``max(knn, k_e)`` rows run eagerly in :meth:`__call__`)
        that does not prune (the exported graph runs every block on every row)."""
        return (
            not self.net.conf["prune_after"]
            and xs.device.type == "cpu"
            and xs.dtype == torch.float32
            and self.net.predictor.weight.dtype == torch.float32
            and self.net.predictor.weight.device.type == "cpu"
            and not self.net.training
        )

    def _run(self, xs: Tensor, extra: dict[str, Tensor], graph: tuple[Tensor, ...] | None = None) -> Tensor:
        self._refresh()
        graph = graph_inputs(self.net, xs) if graph is None else graph
        feeds = dict(zip(("xs", "knn_idx", "eigvals", "eigvecs"), (xs, *graph)))
        feeds.update(extra)
        sess = self._session()
        arrays = {i.name: np.ascontiguousarray(feeds[i.name].numpy()) for i in sess.get_inputs()}
        return torch.from_numpy(sess.run(None, arrays)[0])

    def __call__(
        self,
        xs: Tensor,
        mask: Tensor | None = None,
        image_feats: Tensor | None = None,
        geom_feats: Tensor | None = None,
        side: Tensor | None = None,
        shared: int = 1,
    ) -> Tensor:
        """Logits :math:`(B, N)` (0 on padding) as ``net(xs, ..., mask=mask, side=side)``.

        Items whose real rows number at most ``max(knn, k_e)`` run in ``net`` eagerly; a padded
        batch runs item by item on its real rows (the exported graph has no mask). ``shared``:
        the batch is that many turned copies of its first ``B / shared`` items, whose graph
        (neighbours, eigenpairs) they share (:func:`~lmc_kornia.model.turns.search_turns`).
        """
        given = {"image_feats": image_feats, "geom_feats": geom_feats, "side": side}
        names = extra_inputs(self.net)
        small = max(self.net.conf["knn"], self.net.conf["k_e"])
        b, n = xs.shape[:2]
        first = b // max(shared, 1)
        if mask is None or bool(mask.all()):
            if n > small:
                graph = graph_inputs(self.net, xs[:first])
                if shared > 1:
                    graph = tuple(t.repeat(shared, *[1] * (t.dim() - 1)) for t in graph)
                return self._run(xs, {k: given[k].to(xs.dtype) for k in names}, graph)
            return self.net(xs, image_feats=image_feats, geom_feats=geom_feats, side=side)
        out = xs.new_zeros(b, n)
        graphs: dict[int, tuple[Tensor, ...]] = {}
        for i in range(b):
            rows = mask[i]
            if int(rows.sum()) > small:
                item = {k: given[k][i : i + 1, rows].to(xs.dtype) for k in names}
                if i < first:
                    graphs[i] = graph_inputs(self.net, xs[i : i + 1, rows])
                out[i, rows] = self._run(xs[i : i + 1, rows], item, graphs[i % first])[0]
            elif bool(rows.any()):
                one = {k: (v[i : i + 1, rows] if v is not None else None) for k, v in given.items()}
                out[i, rows] = self.net(xs[i : i + 1, rows], **one)[0]
        return out
