"""torch.hub entry points of lmc_kornia (the shipped weights load from the package; nothing is downloaded).

refiner = torch.hub.load("<path or github repo>", "pose_v2", source="local")
matcher = torch.hub.load("<path>", "lmc_matcher", "pose-v3", source="local")
"""

dependencies = ["torch", "kornia", "numpy", "scipy"]

import sys  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent / "src"))  # a checkout without an install

from lmc_kornia import LMCMatcher, LMCRefiner  # noqa: E402
from lmc_kornia.model.weights import known_weights  # noqa: E402


def lmc_refiner(pretrained: str = "pose-v2", **kwargs) -> LMCRefiner:
    """An :class:`LMCRefiner` with a weight (a shipped name or a path); ``threshold=`` overrides its own."""
    return LMCRefiner(pretrained, **kwargs)


def lmc_matcher(pretrained: str = "pose-v3", **kwargs) -> LMCMatcher:
    """An :class:`LMCMatcher` (descriptor matching + LMCNet, kornia's matcher slot) with a weight."""
    return LMCMatcher(pretrained, **kwargs)


def _entry(name: str):
    def load(**kwargs) -> LMCRefiner:
        return LMCRefiner(name, **kwargs)

    load.__doc__ = f"The shipped weight {name!r} as an LMCRefiner (see src/lmc_kornia/weights/MODEL_CARD.md)."
    return load


for _name in known_weights():
    globals()[_name.replace("-", "_")] = _entry(_name)
