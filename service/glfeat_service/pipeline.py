"""The service's model steps, LitServe-style: prepare -> (batch) -> predict -> (unbatch) -> to_result.

``prepare`` runs in the worker pool, ``predict`` on the inference thread; ``predict`` gives each image exactly what
``GLFeat.extract`` gives it alone: images are batched only with images of the same padded network-input size (the
network sees the same zero padding as alone), and detection, description and the mapping back to original pixels
run per image with that image's own options.
"""

from __future__ import annotations

import time

import numpy as np

import glfeat
from glfeat import inference as inf
from glfeat.config import ExtractConfig
from glfeat.features import Features
from glfeat.in_process import wire_result as to_result  # noqa: F401 (the lifecycle's last step)
from glfeat.model import PreparedImage

from .decode import ImageError, decode_pixels, prepare_image

#: The warm-up image (height, width): small, since a warm-up only has to load kernels and allocate once.
WARMUP_SIZE = (192, 256)

#: One image validated, resized and on the model's device (``key``: its padded size, ``pixels``: padded pixels).
Prepared = PreparedImage


def warmup_image() -> np.ndarray:
    """The random RGB image (seed 0) that warms up the server's model and each inference process."""
    return np.random.default_rng(0).integers(0, 256, (*WARMUP_SIZE, 3), dtype=np.uint8)


def network_input_size(width: int, height: int, resize: int | None) -> tuple[int, int]:
    """``(width, height)`` of the padded network input for an image, as :func:`glfeat.inference` computes it."""
    ph, pw = inf.padded_size(*inf.resized_size(height, width, resize))
    return pw, ph


def prepare(model: glfeat.GLFeat, image: np.ndarray, config: ExtractConfig) -> Prepared:
    """RGB pixels -> network input, the same steps as ``GLFeat.extract`` (validate, resize, to device); uint8 RGB
    images take :func:`glfeat_service.decode.prepare_image` (no full-size float copy)."""
    if isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3:
        return prepare_image(model.device, image, config)
    return model.prepare(image, config)


def predict(
    model: glfeat.GLFeat, items: list[Prepared], workers: int = 1, network_batch_size: int | None = None
) -> list[Features]:
    """Features (numpy) of a batch; each equals ``model.extract`` of that image alone with its own options.

    The batch runs as network calls of at most ``network_batch_size`` images, ``workers`` of them at once.
    """
    out = model.extract_prepared(items, workers=workers, batch_size=network_batch_size, output_device="cpu")
    return [f.numpy() for f in out]


def decode_and_prepare(
    model: glfeat.GLFeat, data: bytes, header: tuple[str, int, int, int], config: ExtractConfig
) -> Prepared:
    """Encoded bytes -> pixels -> padded network input; ``header``: what ``Runtime.check_header`` returned for
    ``data``. Raises :class:`~glfeat_service.decode.ImageError` for data the decoder refuses."""
    kind, width, height, _ = header
    return prepare(model, decode_pixels(data, kind, width, height), config)


def decode_and_predict(
    model: glfeat.GLFeat, data: bytes, header: tuple[str, int, int, int], config: ExtractConfig
) -> tuple[Features, float] | ImageError:
    """One encoded image on this thread: :func:`decode_and_prepare`, then extract. Returns its features and the
    seconds decoding and preparing took, or the :class:`~glfeat_service.decode.ImageError` that refuses it."""
    start = time.monotonic()
    try:
        prepared = decode_and_prepare(model, data, header, config)
    except ImageError as err:
        return err
    decode_s = time.monotonic() - start
    return predict(model, [prepared], 1, 1)[0], decode_s
