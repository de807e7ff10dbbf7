"""Request options as frozen dataclasses: the one source of defaults for the Python API and the CLI.

``None`` everywhere means "the server's default" (the preset's, or the library's); it is not sent.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

DESCRIPTOR_DTYPES = ("float32", "float16")
GEOMETRIES = ("homography", "fundamental")


def _check_int(name: str, value, low: int, high: int | None = None) -> None:
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < low or (high is not None and value > high):
        bounds = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be None or an int {bounds}, got {value!r}")


def _check_float(name: str, value, low: float, high: float, low_open: bool = False) -> None:
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"{name} must be None or a number, got {type(value).__name__}")
    if not (low < value <= high if low_open else low <= value <= high):
        raise ValueError(f"{name} must be None or in {'(' if low_open else '['}{low}, {high}], got {value!r}")


#: most image scales one request may ask for (the server's pixel budget bounds their cost as well)
MAX_SCALES = 8


def parse_scales(value) -> tuple[float, ...]:
    """Image scales from ``"1,0.71,0.5"`` or a sequence of numbers: each in (0, 4], distinct, at most
    :data:`MAX_SCALES`."""
    items = value.split(",") if isinstance(value, str) else value
    try:
        scales = tuple(float(v) for v in items if not isinstance(v, bool) and (not isinstance(v, str) or v.strip()))
    except (TypeError, ValueError):
        raise ValueError(f"scales must be numbers like '1,0.71,0.5', got {value!r}") from None
    if isinstance(value, (list, tuple)) and len(scales) != len(value):
        raise ValueError(f"scales must be numbers, got {value!r}")
    if not 1 <= len(scales) <= MAX_SCALES:
        raise ValueError(f"scales must hold 1 to {MAX_SCALES} scales, got {value!r}")
    if any(not 0.0 < v <= 4.0 for v in scales) or len(set(scales)) != len(scales):
        raise ValueError(f"scales must be distinct numbers in (0, 4], got {value!r}")
    return scales


def _query(obj) -> dict[str, str]:
    out = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if value is None or not f.metadata.get("query", True):
            continue
        if isinstance(value, bool):
            out[f.name] = "true" if value else "false"
        elif isinstance(value, tuple):
            out[f.name] = ",".join(repr(v) for v in value)
        else:
            out[f.name] = str(value)
    return out


@dataclass(frozen=True)
class ExtractOptions:
    """Options of ``/extract`` and ``/extract/batch`` (and of ``/match`` with images).

    Attributes:
        preset: a preset name of the server (``GET /info`` lists them); the other options override it.
        max_keypoints: at most this many keypoints, best first (server default 5000).
        detection_threshold: minimum detection score in [0, 1].
        nms_radius: non-maximum-suppression radius in pixels.
        remove_borders: drop detections this close to the border (pixels).
        subpixel: sub-pixel refinement.
        resize: long edge in pixels of the network input; keypoints still come back in original pixels.
        scales: multi-scale extraction, e.g. ``(1.0, 0.71, 0.5)`` or ``"1,0.71,0.5"``: each scale detected and
            described, merged by score (the presets ``glfeat-ms3-n5000`` / ``-ms5-`` / ``-ms7-`` hold tested sets).
        descriptor_dtype: ``"float32"`` or ``"float16"`` on the wire (half the bytes); results (and h5 files) keep it.
        downscale_upload: with ``resize``, downscale the image on the client (after its EXIF orientation) and send
            the smaller image, then map keypoints back to original pixels: less upload for large photos, features
            of the same downscaled image (not bit-identical to a server-side resize). Not sent to the server.
    """

    preset: str | None = None
    max_keypoints: int | None = None
    detection_threshold: float | None = None
    nms_radius: int | None = None
    remove_borders: int | None = None
    subpixel: bool | None = None
    resize: int | None = None
    scales: tuple[float, ...] | None = None
    descriptor_dtype: str | None = None
    downscale_upload: bool = dataclasses.field(default=False, metadata={"query": False})

    def __post_init__(self):
        if self.preset is not None and not isinstance(self.preset, str):
            raise TypeError(f"preset must be None or a preset name, got {type(self.preset).__name__}")
        _check_int("max_keypoints", self.max_keypoints, 0)
        _check_float("detection_threshold", self.detection_threshold, 0.0, 1.0)
        _check_int("nms_radius", self.nms_radius, 0, 16)
        _check_int("remove_borders", self.remove_borders, 0, 512)
        if self.subpixel is not None and not isinstance(self.subpixel, bool):
            raise TypeError(f"subpixel must be None, True or False, got {self.subpixel!r}")
        _check_int("resize", self.resize, 32)
        if self.scales is not None:
            object.__setattr__(self, "scales", parse_scales(self.scales))
        if self.descriptor_dtype is not None and self.descriptor_dtype not in DESCRIPTOR_DTYPES:
            raise ValueError(
                f"descriptor_dtype must be None or one of {DESCRIPTOR_DTYPES}, got {self.descriptor_dtype!r}"
            )
        if self.downscale_upload and self.resize is None:
            raise ValueError("downscale_upload needs resize (the long edge to downscale to)")

    def replace(self, **changes: Any) -> ExtractOptions:
        return dataclasses.replace(self, **changes)

    def query(self) -> dict[str, str]:
        """The query parameters to send (unset options omitted)."""
        return _query(self)


@dataclass(frozen=True)
class MatchOptions:
    """Options of ``/match`` (and of the local mutual-NN matcher, which follows the same rules).

    Attributes:
        ratio: Lowe's ratio test on descriptor distances, both directions, in (0, 1].
        min_similarity: drop matches whose cosine similarity is below this, in [-1, 1].
        geometry: ``"homography"`` or ``"fundamental"``: RANSAC verification on the server (MAGSAC++).
        ransac_threshold: inlier threshold in pixels (server default 3).
    """

    ratio: float | None = None
    min_similarity: float | None = None
    geometry: str | None = None
    ransac_threshold: float | None = None

    def __post_init__(self):
        _check_float("ratio", self.ratio, 0.0, 1.0, low_open=True)
        _check_float("min_similarity", self.min_similarity, -1.0, 1.0)
        if self.geometry is not None and self.geometry not in GEOMETRIES:
            raise ValueError(f"geometry must be None or one of {GEOMETRIES}, got {self.geometry!r}")
        _check_float("ransac_threshold", self.ransac_threshold, 0.0, 1000.0, low_open=True)

    def replace(self, **changes: Any) -> MatchOptions:
        return dataclasses.replace(self, **changes)

    def query(self) -> dict[str, str]:
        return _query(self)


def split_options(options: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Keyword options split into ExtractOptions and MatchOptions fields; an unknown name raises TypeError."""
    extract_names = {f.name for f in dataclasses.fields(ExtractOptions)}
    match_names = {f.name for f in dataclasses.fields(MatchOptions)}
    unknown = sorted(set(options) - extract_names - match_names)
    if unknown:
        raise TypeError(f"unknown option(s) {unknown}; valid: {sorted(extract_names | match_names)}")
    return (
        {k: v for k, v in options.items() if k in extract_names},
        {k: v for k, v in options.items() if k in match_names},
    )
