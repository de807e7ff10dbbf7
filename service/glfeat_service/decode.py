"""Request bytes -> RGB pixels: content-type check, format sniffing, header-only size check, decoding.

Every function here is synchronous and runs in the service's worker pool, never on the event loop or the inference
thread. The size check reads only the image header (Pillow parses dimensions without decoding pixels), so a
decompression bomb is refused before any pixel memory is allocated.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

#: Media types the service decodes, and Pillow's name of each format.
SUPPORTED: dict[str, str] = {
    "image/jpeg": "JPEG",
    "image/png": "PNG",
    "image/webp": "WEBP",
    "image/tiff": "TIFF",
    "image/bmp": "BMP",
}
#: Other spellings clients send for the same types; ``application/octet-stream`` means "sniff it".
ALIASES: dict[str, str] = {"image/jpg": "image/jpeg", "image/pjpeg": "image/jpeg", "image/x-ms-bmp": "image/bmp"}
OCTET_STREAM = "application/octet-stream"


class ImageError(Exception):
    """A request image the service refuses; ``status`` is the HTTP status to answer with."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail


@dataclass(frozen=True)
class Limits:
    """Per-image limits, checked on the header before decoding."""

    max_bytes: int
    max_pixels: int
    max_side: int


def media_type(content_type: str | None) -> str | None:
    """The bare, lower-case media type of a Content-Type header, aliases resolved (None when absent)."""
    if not content_type:
        return None
    base = content_type.split(";", 1)[0].strip().lower()
    return ALIASES.get(base, base)


def check_declared_type(content_type: str | None) -> None:
    """Raise 415 unless the declared type is a supported image type, octet-stream or absent (sniffed)."""
    base = media_type(content_type)
    if base is None or base == OCTET_STREAM or base in SUPPORTED:
        return
    raise ImageError(415, f"unsupported media type {base!r}; send one of {sorted(SUPPORTED)}")


def sniff(data: bytes) -> str | None:
    """The media type from the first bytes (magic numbers), or None when it is no known image format."""
    if data[:3] == b"\xff\xd8\xff":
        return "image/jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "image/png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "image/webp"
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return "image/tiff"
    if data[:2] == b"BM":
        return "image/bmp"
    if data[:6] in (b"GIF87a", b"GIF89a"):
        return "image/gif"
    if data[4:12] in (b"ftypavif", b"ftypheic", b"ftypheix", b"ftypmif1"):
        return "image/heif"
    return None


def read_header(data: bytes, limits: Limits) -> tuple[str, int, int]:
    """Check an encoded image without decoding its pixels.

    Returns:
        ``(media_type, width, height)`` as stored (before EXIF orientation).

    Raises:
        ImageError: 400 empty / undecodable, 413 too many bytes or pixels, 415 a known but unsupported format.
    """
    if not data:
        raise ImageError(400, "empty image: the body has no bytes")
    if len(data) > limits.max_bytes:
        raise ImageError(413, f"image of {len(data)} bytes exceeds the limit of {limits.max_bytes} bytes")
    kind = sniff(data)
    if kind is None:
        raise ImageError(400, f"cannot decode the image: unknown format; send one of {sorted(SUPPORTED)}")
    if kind not in SUPPORTED:
        raise ImageError(415, f"unsupported image format {kind!r}; send one of {sorted(SUPPORTED)}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # our own limits decide below
            with Image.open(io.BytesIO(data), formats=[SUPPORTED[kind]]) as img:
                width, height = img.size
    except Image.DecompressionBombError:
        raise ImageError(413, "image refused as a decompression bomb: its header claims too many pixels") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError, EOFError):  # their text names internals
        raise ImageError(400, f"cannot decode the {kind} header: corrupt, truncated or unsupported") from None
    if width <= 0 or height <= 0:
        raise ImageError(400, f"empty image: {width} x {height} pixels")
    if max(width, height) > limits.max_side:
        raise ImageError(413, f"image of {width} x {height} pixels exceeds the side limit of {limits.max_side}")
    if width * height > limits.max_pixels:
        raise ImageError(
            413, f"image of {width} x {height} = {width * height} pixels exceeds the limit of {limits.max_pixels}"
        )
    return kind, width, height


def decode_pixels(data: bytes, kind: str, width: int, height: int) -> np.ndarray:
    """Decode to an H x W x 3 uint8 RGB array with the EXIF orientation applied (OpenCV does it for IMREAD_COLOR).

    Alpha is dropped, grayscale is replicated to three channels, 16-bit images are scaled to 8 bits.
    """
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None or bgr.ndim != 3 or bgr.shape[0] == 0 or bgr.shape[1] == 0:
        raise ImageError(400, f"cannot decode the {kind} image data (corrupt or truncated)")
    h, w = bgr.shape[:2]
    if {w, h} != {width, height}:  # the header said otherwise: refuse rather than trust either
        raise ImageError(400, f"decoded {w} x {h} pixels but the header says {width} x {height}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def decode_image(data: bytes, content_type: str | None, limits: Limits) -> np.ndarray:
    """The whole step: declared type -> sniffed format -> header limits -> pixels (H x W x 3 uint8 RGB)."""
    check_declared_type(content_type)
    kind, width, height = read_header(data, limits)
    return decode_pixels(data, kind, width, height)
