"""GLFeat: a real-time local feature with global visual information enhancement (Miao et al.).

import glfeat, cv2
model = glfeat.GLFeat.from_pretrained()
image = cv2.cvtColor(cv2.imread("a.jpg"), cv2.COLOR_BGR2RGB)
feats = model.extract(image, max_keypoints=5000).numpy()
other = model.extract(cv2.cvtColor(cv2.imread("b.jpg"), cv2.COLOR_BGR2RGB)).numpy()
feats.keypoints, feats.scores, feats.descriptors   # (N, 2) x/y pixels, (N,), (N, 128) unit norm
matches, similarity = glfeat.match.mutual_nn_match(feats.descriptors, other.descriptors)

The names below are imported on first use (PEP 562), so ``import glfeat`` and the commands that do not run the
network (``glfeat --help``, ``glfeat keys``) do not load torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

#: public name -> the module that defines it (``match`` is the module itself)
_SOURCES = {
    "PRESETS": ".config",
    "ExtractConfig": ".config",
    "GLFeatConfig": ".config",
    "preset": ".config",
    "Features": ".features",
    "GLFeat": ".model",
    "WeightsNotFoundError": ".model",
    "GLFeatNet": ".network",
    "count_parameters": ".network",
    "match": ".match",
}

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

if TYPE_CHECKING:
    from . import match
    from .config import PRESETS, ExtractConfig, GLFeatConfig, preset
    from .features import Features
    from .model import GLFeat, WeightsNotFoundError
    from .network import GLFeatNet, count_parameters


def __getattr__(name: str):
    try:
        source = _SOURCES[name]
    except KeyError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    module = importlib.import_module(source, __name__)
    value = module if name == "match" else getattr(module, name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_SOURCES})
