"""The service's model steps, LitServe-style: prepare -> (batch) -> predict -> (unbatch) -> to_result.

``prepare`` runs in the worker pool, ``predict`` on the inference thread; ``predict`` gives each image exactly what
``GLFeat.extract`` gives it alone: images are batched only with images of the same padded network-input size (the
network sees the same zero padding as alone), and detection, description and the mapping back to original pixels
run per image with that image's own options.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from glfeat_client import wire

import glfeat
from glfeat import inference as inf
from glfeat.config import ExtractConfig
from glfeat.features import Features


@dataclass(frozen=True, eq=False)
class Prepared:
    """One image ready for the network.

    Attributes:
        tensor: (3, PH, PW) float32 in [0, 1] on the model's device, zero-padded (bottom, right) to multiples of 32.
        height, width: the network-input size before padding (after ``resize``).
        scale: ``(sx, sy)`` from network-input pixels to original pixels.
        image_size: ``(width, height)`` of the original image.
        config: this image's extraction options.
    """

    tensor: torch.Tensor
    height: int
    width: int
    scale: tuple[float, float]
    image_size: tuple[int, int]
    config: ExtractConfig

    @property
    def key(self) -> tuple[int, int]:
        """Images with the same key may share one network call: the padded input size."""
        return int(self.tensor.shape[1]), int(self.tensor.shape[2])

    @property
    def pixels(self) -> int:
        return int(self.tensor.shape[1] * self.tensor.shape[2])


def network_input_size(width: int, height: int, resize: int | None) -> tuple[int, int]:
    """``(width, height)`` of the padded network input for an image, as :func:`glfeat.inference` computes it."""
    if resize is not None and max(width, height) != resize:
        s = resize / max(width, height)
        width, height = max(1, round(width * s)), max(1, round(height * s))
    ph, pw = inf.padded_size(height, width)
    return pw, ph


def prepare(image: np.ndarray, config: ExtractConfig, device: torch.device) -> Prepared:
    """RGB pixels -> padded network input, the same steps as ``GLFeat.extract`` (validate, to device, resize, pad)."""
    tensor = inf.image_to_tensor(image).to(device)
    size = (int(tensor.shape[2]), int(tensor.shape[1]))
    tensor, scale = inf.resize_long_edge(tensor, config.resize)
    h, w = int(tensor.shape[1]), int(tensor.shape[2])
    ph, pw = inf.padded_size(h, w)
    padded = F.pad(tensor, (0, pw - w, 0, ph - h))
    return Prepared(padded, h, w, scale, size, config)


def _autocast(device: torch.device, precision: str):
    if precision == "float32":
        return contextlib.nullcontext()
    dtype = torch.float16 if precision == "float16" else torch.bfloat16
    return torch.autocast(device_type=device.type, dtype=dtype)


def predict(model: glfeat.GLFeat, items: list[Prepared], precision: str) -> list[Features]:
    """Features (numpy) of images of one padded size in one network call; each equals ``model.extract`` alone."""
    if len({p.key for p in items}) != 1:
        raise ValueError(f"predict needs images of one padded size, got {sorted({p.key for p in items})}")
    device = model.device
    with torch.inference_mode():
        x = torch.stack([p.tensor for p in items]).contiguous(memory_format=torch.channels_last)
        with _autocast(device, precision):
            levels = model.levels(x)
        scores = inf.fast_scores(model, levels)
        out = []
        for b, p in enumerate(items):
            kp, sc = inf.detect(scores[b, : p.height, : p.width], p.config)
            desc = inf.fast_descriptors(model, levels, b, kp)
            out.append(Features(inf.map_to_original(kp, p.scale), sc, desc, p.image_size).numpy())
    return out


def to_result(
    features: Features, descriptor_dtype: str, model_info: dict, timings: dict[str, float]
) -> wire.ExtractResult:
    """Numpy features -> the wire's result object; descriptors cast to ``float32`` or ``float16``."""
    desc = features.descriptors.astype(np.float16 if descriptor_dtype == "float16" else np.float32, copy=False)
    return wire.ExtractResult(
        keypoints=np.asarray(features.keypoints, np.float32),
        scores=np.asarray(features.scores, np.float32),
        descriptors=desc,
        image_size=tuple(features.image_size),
        model=model_info,
        timings=timings,
    )
