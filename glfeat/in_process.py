"""GLFeat behind the wire contract, in the caller's process: an encoded image and
:class:`glfeat_contract.options.ExtractOptions` in, a :class:`glfeat_contract.wire.ExtractResult` out, as the service
would answer it (the same decoding, options, descriptor dtype and ``model`` record).

This is what the in-process mode of ``glfeat_client.ray_extract`` runs in each Ray actor. The client names
:class:`InProcessExtractor` by its import path (``glfeat.in_process:InProcessExtractor``) and imports it only inside
the actor, so that the client package never imports the library (imports run one way: the library knows the
contract, the client knows the contract, neither knows the other).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import torch

from glfeat_contract import wire
from glfeat_contract.options import ExtractOptions

from . import __version__
from .config import ExtractConfig
from .features import Features
from .model import GLFeat

#: The side of the blank image extracted once at construction, so that a bad precision or device fails there.
WARMUP_SIDE = 64


#: OpenCV's decoding straight to RGB (4.10 and later; ``None`` before): no separate BGR -> RGB pass, which OpenCV
#: splits over threads of its own that busy-wait beside the inference threads.
IMREAD_RGB: int | None = getattr(cv2, "IMREAD_COLOR_RGB", None)


def imdecode_rgb(data) -> np.ndarray | None:
    """Encoded image bytes -> H x W x 3 uint8 RGB as ``cv2.imdecode(..., IMREAD_COLOR)`` then BGR -> RGB gives them
    (EXIF orientation applied, alpha dropped, gray replicated, 16 bits scaled to 8); ``None`` when OpenCV cannot
    decode them (empty bytes included)."""
    if len(data) == 0:  # OpenCV asserts on an empty buffer instead of failing to decode
        return None
    pixels = cv2.imdecode(np.frombuffer(data, np.uint8), IMREAD_RGB or cv2.IMREAD_COLOR)
    if pixels is None or IMREAD_RGB or pixels.ndim != 3:
        return pixels
    return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB, dst=pixels)  # in place: no second full-size copy


def decode(source) -> np.ndarray:
    """An image file, encoded bytes or an array -> what the service decodes: H x W x 3 uint8 RGB with the EXIF
    orientation applied (OpenCV's ``IMREAD_COLOR``). An array is returned as it is.

    Raises:
        ValueError: bytes that OpenCV cannot decode.
        OSError: a file that cannot be read.
    """
    if isinstance(source, np.ndarray):
        return source
    if isinstance(source, str | os.PathLike):
        source = Path(source).read_bytes()
    rgb = imdecode_rgb(bytes(source))
    if rgb is None or rgb.size == 0:
        raise ValueError("cannot decode the image (corrupt, truncated or not an image format OpenCV reads)")
    return rgb


def to_float16(array: np.ndarray) -> np.ndarray:
    """``array.astype(np.float16)``, bit for bit (round to nearest even), through torch's vectorised cast: numpy's
    float32 -> float16 cast goes element by element, an order of magnitude slower on a 5000 x 128 descriptor matrix."""
    source = np.ascontiguousarray(array, np.float32)
    if not source.flags.writeable:  # torch.from_numpy wants a writable buffer; the cast does not write to it
        source = source.copy()
    return torch.from_numpy(source).to(torch.float16).numpy()


def wire_result(
    features: Features, descriptor_dtype: str | None, model: dict, timings: dict[str, float] | None = None
) -> wire.ExtractResult:
    """Numpy features as the service answers them: float32 keypoints and scores, descriptors in
    ``descriptor_dtype`` (``float16``, else float32)."""
    descriptors = np.asarray(features.descriptors, np.float32)
    return wire.ExtractResult(
        keypoints=np.asarray(features.keypoints, np.float32),
        scores=np.asarray(features.scores, np.float32),
        descriptors=to_float16(descriptors) if descriptor_dtype == "float16" else descriptors,
        image_size=tuple(features.image_size),
        model=model,
        timings=timings or {},
    )


class InProcessExtractor:
    """The model loaded once, extracting one image per call.

    Args:
        weights: a shipped weights name or a checkpoint path (:meth:`GLFeat.from_pretrained`).
        device: ``cpu``, ``cuda``, ``cuda:1``...; None: CUDA when this process sees a GPU, else the CPU.
        precision: the compute precision (an :class:`ExtractConfig` value); None: the library's default.
        threads: torch's intra-op CPU threads for this process (None: torch's default). It is process-wide
            state: set it only where this object owns its process, as a Ray actor does.

    Raises:
        WeightsNotFoundError, RuntimeError: as :meth:`GLFeat.from_pretrained`.
        ValueError: a precision the device cannot run (found by extracting a blank image here).
    """

    def __init__(
        self,
        weights: str | os.PathLike = "default",
        device: str | None = None,
        precision: str | None = None,
        threads: int | None = None,
    ) -> None:
        if threads:
            torch.set_num_threads(int(threads))
        self.model = GLFeat.from_pretrained(weights, device=device)
        self.library = {} if precision is None else {"precision": precision}
        self.model_info = {"name": "glfeat", "weights": self.model.weights_name, "version": __version__}
        blank = np.zeros((WARMUP_SIDE, WARMUP_SIDE, 3), np.uint8)
        self.model.extract(blank, config=ExtractConfig().replace(**self.library))

    def config(self, options: ExtractOptions) -> ExtractConfig:
        """The library configuration of ``options`` (preset, then the options set) at this extractor's precision."""
        return ExtractConfig.from_options(options, **self.library)

    def extract(self, source, options: ExtractOptions) -> wire.ExtractResult:
        """Features of one image (a path, encoded bytes or an RGB array), descriptors in ``descriptor_dtype``.

        Raises:
            ValueError, OSError: this image cannot be read or decoded (the others are not concerned).
        """
        image = decode(source)
        features = self.model.extract(image, config=self.config(options)).numpy()
        return wire_result(features, options.descriptor_dtype, dict(self.model_info))
