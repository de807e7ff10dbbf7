"""Frozen configuration objects for the network and for keypoint extraction.

Change a setting with :func:`dataclasses.replace`; an unknown field raises ``TypeError`` and an out-of-range value
raises ``ValueError`` from ``__post_init__``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

PRECISIONS = ("float32", "float16", "bfloat16")


@dataclass(frozen=True)
class GLFeatConfig:
    """Architecture of the network (Section II-A of the paper).

    Attributes:
        gem: include the global enhancement module (positional embedding + non-local block) on F4.
            ``False`` gives the paper's "w.o. GEM" ablation, which is ALIKE-N layer for layer.
        channels: widths of F1..F4 (ALIKE-N: 16, 32, 64, 128).
        fusion_channels: width of each level after its 1x1 conv in the fusion module.
        descriptor_dim: descriptor length; the head outputs ``descriptor_dim + 1`` channels (the last is the score).
    """

    gem: bool = True
    channels: tuple[int, int, int, int] = (16, 32, 64, 128)
    fusion_channels: int = 32
    descriptor_dim: int = 128

    def __post_init__(self) -> None:
        if len(self.channels) != 4 or any(int(c) <= 0 for c in self.channels):
            raise ValueError(f"channels must be four positive ints, got {self.channels!r}")
        if self.gem and (self.channels[3] % 4 != 0 or self.channels[3] < 8):
            raise ValueError(
                f"with gem=True channels[3] must be a multiple of 4 (the 2-D positional embedding uses "
                f"4 channels per frequency), got {self.channels[3]}"
            )
        if self.fusion_channels <= 0 or self.descriptor_dim <= 0:
            raise ValueError("fusion_channels and descriptor_dim must be positive")


@dataclass(frozen=True)
class ExtractConfig:
    """How keypoints are detected and described at inference time.

    Attributes:
        max_keypoints: keep at most this many keypoints, best score first; ``None`` keeps all NMS peaks.
        detection_threshold: minimum score (after the sigmoid, in [0, 1]) of a kept keypoint.
        nms_radius: a keypoint is the maximum of its ``(2r+1) x (2r+1)`` window (ALIKE-N: 2).
        remove_borders: discard peaks closer than this many pixels to the image border.
        subpixel: refine each peak by a soft-argmax over its NMS window (ALIKE's DKD).
        subpixel_temperature: temperature of that soft-argmax, on the score scale.
        precision: ``float32`` (default), ``float16`` (CUDA only) or ``bfloat16`` (CPU or CUDA).
        resize: if set, the image is resized so that its long edge is this many pixels before the network;
            keypoints are always returned in pixels of the original image.
        scales: image scales to detect at, relative to the (resized) image, e.g. ``(1.0, 0.7071, 0.5)``: each scale
            is detected and described on its own (up to ``max_keypoints`` each), then all keypoints are merged and
            the best ``max_keypoints`` by score kept. ``(1.0,)`` (default) is the paper's single-scale extraction;
            more scales cost their pixels (``(1, 0.71, 0.5)``: 1.75x) and help under large scale changes.
    """

    max_keypoints: int | None = 5000
    detection_threshold: float = 0.0
    nms_radius: int = 2
    remove_borders: int = 4
    subpixel: bool = True
    subpixel_temperature: float = 0.1
    precision: str = "float32"
    resize: int | None = None
    scales: tuple[float, ...] = (1.0,)

    def __post_init__(self) -> None:
        if self.max_keypoints is not None and (
            isinstance(self.max_keypoints, bool) or not isinstance(self.max_keypoints, int) or self.max_keypoints < 0
        ):
            raise ValueError(f"max_keypoints must be a non-negative int or None, got {self.max_keypoints!r}")
        if not 0.0 <= float(self.detection_threshold) <= 1.0:
            raise ValueError(f"detection_threshold must lie in [0, 1], got {self.detection_threshold!r}")
        if not isinstance(self.nms_radius, int) or self.nms_radius < 0:
            raise ValueError(f"nms_radius must be a non-negative int, got {self.nms_radius!r}")
        if not isinstance(self.remove_borders, int) or self.remove_borders < 0:
            raise ValueError(f"remove_borders must be a non-negative int, got {self.remove_borders!r}")
        if self.subpixel_temperature <= 0:
            raise ValueError(f"subpixel_temperature must be positive, got {self.subpixel_temperature!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.resize is not None and (not isinstance(self.resize, int) or self.resize < 32):
            raise ValueError(f"resize must be None or an int >= 32 (long edge in pixels), got {self.resize!r}")
        object.__setattr__(self, "scales", _check_scales(self.scales))

    def replace(self, **changes) -> ExtractConfig:
        """A copy with ``changes`` applied; unknown names raise ``TypeError``."""
        return dataclasses.replace(self, **changes)


#: the largest image scale :attr:`ExtractConfig.scales` accepts (upsampling beyond it only costs time)
MAX_SCALE = 4.0


def _check_scales(scales) -> tuple[float, ...]:
    if isinstance(scales, (str, bytes)) or not hasattr(scales, "__iter__"):
        raise ValueError(f"scales must be a sequence of numbers, got {scales!r}")
    values = tuple(scales)
    if not values:
        raise ValueError("scales must hold at least one scale, e.g. (1.0,)")
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 < float(v) <= MAX_SCALE:
            raise ValueError(f"each scale must be a number in (0, {MAX_SCALE}], got {v!r} in {scales!r}")
    values = tuple(float(v) for v in values)
    if len(set(values)) != len(values):
        raise ValueError(f"scales must be distinct, got {scales!r}")
    return values


#: Named presets shared by the library, the CLI, the service and the client. The name says the settings.
PRESETS: dict[str, ExtractConfig] = {
    "glfeat-n5000": ExtractConfig(max_keypoints=5000),
    "glfeat-n2048": ExtractConfig(max_keypoints=2048),
    "glfeat-n1024-r640": ExtractConfig(max_keypoints=1024, resize=640),
    "glfeat-n5000-r1024": ExtractConfig(max_keypoints=5000, resize=1024),
    "glfeat-all-t0.2": ExtractConfig(max_keypoints=None, detection_threshold=0.2),
    # multi-scale, for large scale changes (wide-baseline matching, zoom): half- and quarter-octave pyramids over one
    # octave and one and a half; 1.75x, 2.8x and 3.1x the pixels of single scale
    "glfeat-ms3-n5000": ExtractConfig(max_keypoints=5000, scales=(1.0, 0.7071, 0.5)),
    "glfeat-ms5-n5000": ExtractConfig(max_keypoints=5000, scales=(1.0, 0.8409, 0.7071, 0.5946, 0.5)),
    "glfeat-ms7-n5000": ExtractConfig(max_keypoints=5000, scales=(1.0, 0.8409, 0.7071, 0.5946, 0.5, 0.4204, 0.3536)),
}


def preset(name: str) -> ExtractConfig:
    """The :class:`ExtractConfig` registered under ``name``."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
