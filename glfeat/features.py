"""The per-image result container."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch


@dataclass(frozen=True)
class Features:
    """Local features of one image.

    Coordinates follow one convention everywhere in GLFeat: pixel centres at integer coordinates, ``(x, y)`` in
    pixels of the *original* image the caller passed (whatever resizing happened inside). COLMAP's +0.5 is added only
    when writing COLMAP files.

    Attributes:
        keypoints: (N, 2) float32, ``(x, y)``.
        scores: (N,) float32 detection scores in [0, 1], best first.
        descriptors: (N, D) float32, unit L2 norm.
        image_size: ``(width, height)`` of the original image.

    The arrays are torch tensors on the model's device as returned by ``GLFeat.extract``; :meth:`numpy` gives numpy
    arrays. Zero keypoints is a normal result with typed empty arrays.
    """

    keypoints: Any
    scores: Any
    descriptors: Any
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    def numpy(self) -> Features:
        """The same features as numpy arrays (float32) on the host."""

        def conv(a):
            if isinstance(a, torch.Tensor):
                return a.detach().to("cpu", torch.float32).numpy()
            return np.asarray(a, dtype=np.float32)

        return Features(conv(self.keypoints), conv(self.scores), conv(self.descriptors), tuple(self.image_size))

    def to(self, device: str | torch.device) -> Features:
        """The same features as torch tensors on ``device``."""

        def conv(a):
            return torch.as_tensor(a).to(device)

        return Features(conv(self.keypoints), conv(self.scores), conv(self.descriptors), tuple(self.image_size))

    @staticmethod
    def empty(image_size: tuple[int, int], dim: int = 128) -> Features:
        """Zero keypoints, typed numpy arrays."""
        return Features(
            np.zeros((0, 2), np.float32), np.zeros((0,), np.float32), np.zeros((0, dim), np.float32), image_size
        )
