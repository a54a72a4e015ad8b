"""The LMCNet network (:class:`LMCNet`), its layers, fast operations, input features and weights.

- :mod:`~lmc_kornia.model.network`: :class:`LMCNet` / LMCNet-F (Fig. 3 of the paper);
- :mod:`~lmc_kornia.model.layers`: ContextNorm, LC-Layer (Eq. 7), CR-Layer (Eq. 6), clustering,
  LMCBlock; :mod:`~lmc_kornia.model.ops`: 1x1 convolutions as GEMMs;
  :mod:`~lmc_kornia.model.norms`: the (masked, fused) instance and batch norms;
- :mod:`~lmc_kornia.model.features`: LMCNet-F features from SIFT keypoints and descriptors;
- :mod:`~lmc_kornia.model.normalization`: pixel coordinates to the network's;
- :mod:`~lmc_kornia.model.official`: the authors' checkpoint layout;
  :mod:`~lmc_kornia.model.weights`: shipped weights and checkpoint files;
- :mod:`~lmc_kornia.model.side`: side information and the mutual pre-filter;
- :mod:`~lmc_kornia.model.export`: ``torch.export``/ONNX; :mod:`~lmc_kornia.model.onnx_backend`:
  the network in onnxruntime.
"""

from lmc_kornia.model.network import LMCNet

__all__ = ["LMCNet"]
