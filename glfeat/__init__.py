"""GLFeat: a real-time local feature with global visual information enhancement (Miao et al.).

import glfeat, cv2
model = glfeat.GLFeat.from_pretrained()
image = cv2.cvtColor(cv2.imread("a.jpg"), cv2.COLOR_BGR2RGB)
feats = model.extract(image, max_keypoints=5000).numpy()
other = model.extract(cv2.cvtColor(cv2.imread("b.jpg"), cv2.COLOR_BGR2RGB)).numpy()
feats.keypoints, feats.scores, feats.descriptors   # (N, 2) x/y pixels, (N,), (N, 128) unit norm
matches, similarity = glfeat.match.mutual_nn_match(feats.descriptors, other.descriptors)
"""

from . import match
from .config import PRESETS, ExtractConfig, GLFeatConfig, preset
from .features import Features
from .model import GLFeat, WeightsNotFoundError
from .network import GLFeatNet, count_parameters

__version__ = "0.1.0"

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
