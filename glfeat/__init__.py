"""GLFeat: a real-time local feature with global visual information enhancement (Miao et al.).

import glfeat, cv2
model = glfeat.GLFeat.from_pretrained()
image = cv2.cvtColor(cv2.imread("a.jpg"), cv2.COLOR_BGR2RGB)
feats = model.extract(image, max_keypoints=5000).numpy()
other = model.extract(cv2.cvtColor(cv2.imread("b.jpg"), cv2.COLOR_BGR2RGB)).numpy()
feats.keypoints, feats.scores, feats.descriptors   # (N, 2) x/y pixels, (N,), (N, 128) unit norm
matches, similarity = glfeat.match.mutual_nn_match(feats.descriptors, other.descriptors)

The names below are imported on first use (``lazy_loader``), so ``import glfeat`` and the commands that do not run
the network (``glfeat keys``) do not load torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import lazy_loader

__version__ = "0.1.0"

__getattr__, __dir__, _ = lazy_loader.attach(
    __name__,
    submodules=["match"],
    submod_attrs={
        "config": ["PRESETS", "ExtractConfig", "GLFeatConfig", "preset"],
        "features": ["Features"],
        "model": ["GLFeat", "WeightsNotFoundError"],
        "network": ["GLFeatNet", "count_parameters"],
    },
)

__all__ = [
    "PRESETS",
    "ExtractConfig",
    "Features",
    "GLFeat",
    "GLFeatConfig",
    "GLFeatNet",
    "WeightsNotFoundError",
    "__version__",
    "count_parameters",
    "match",
    "preset",
]

if TYPE_CHECKING:  # what the names above are, for type checkers and editors
    from . import match
    from .config import PRESETS, ExtractConfig, GLFeatConfig, preset
    from .features import Features
    from .model import GLFeat, WeightsNotFoundError
    from .network import GLFeatNet, count_parameters
