"""Request bytes -> RGB pixels -> network input: content-type check, format sniffing, header-only size checks,
decoding, and a memory-lean resize.

Every function here is synchronous. Decoding runs in the service's worker pool, or on the inference thread where
that thread decodes its own images (the CPU default, see :mod:`glfeat_service.runtime`), never on the event loop;
the header checks run with it, or on the event loop before such an image is queued. The size checks read only the
image header (Pillow parses dimensions without decoding pixels), so a decompression bomb, and an image whose
network input (after ``resize``) would exceed the batch pixel budget, is refused before any pixel memory is
allocated.

Memory: an image is decoded once into H x W x 3 uint8 (converted to RGB in place). :func:`prepare_image` then gives
exactly what ``GLFeat.prepare`` gives, but a downscaling ``resize`` runs on strips of rows: each strip becomes float
only while its rows are resized (horizontally by torch's own antialiased bilinear, vertically by the same filter's
weights as a small matrix product), so the full-size float copy of the image (4 bytes per channel) never exists.
JPEG is decoded at full size (no DCT-domain ``draft`` reduction): a reduced decode is a different image from the
library's resize of the full decode.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, UnidentifiedImageError

from glfeat import inference as inf
from glfeat.config import ExtractConfig
from glfeat.in_process import imdecode_rgb
from glfeat.model import PreparedImage, prepared_at_scales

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
    rgb = imdecode_rgb(data)
    if rgb is None or rgb.ndim != 3 or rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise ImageError(400, f"cannot decode the {kind} image data (corrupt or truncated)")
    h, w = rgb.shape[:2]
    if {w, h} != {width, height}:  # the header said otherwise: refuse rather than trust either
        raise ImageError(400, f"decoded {w} x {h} pixels but the header says {width} x {height}")
    return rgb


def network_input_pixels(width: int, height: int, resize: int | None, scales: tuple[float, ...] = (1.0,)) -> int:
    """Pixels of the padded network inputs of an image at ``scales`` (of its ``resize`` d size), all scales together,
    as :func:`prepare_image` makes them; either orientation gives the same count."""
    height, width = inf.resized_size(height, width, resize)
    total = 0
    for s in scales:
        ph, pw = inf.padded_size(max(1, round(height * s)), max(1, round(width * s)))
        total += ph * pw
    return total


def check_input_budget(width: int, height: int, resize: int | None, max_input_pixels: int) -> None:
    """413 when the network input of a ``width`` x ``height`` image (after ``resize``) exceeds ``max_input_pixels``."""
    ph, pw = inf.padded_size(*inf.resized_size(height, width, resize))
    if ph * pw > max_input_pixels:
        raise ImageError(
            413,
            f"network input of {pw} x {ph} pixels exceeds max_batch_pixels={max_input_pixels}; "
            "ask for a smaller resize",
        )


# ---------------------------------------------------------------------------------------------- lean resizing
#: Output rows resized per step of :func:`resize_long_edge_uint8` (bounds the float working set).
STRIP_ROWS = 64


def aa_weights(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Torch's antialiased bilinear weights for downscaling ``in_size`` -> ``out_size`` (``align_corners=False``).

    Returns:
        ``(first, weights)``: the first input index of each output sample (out_size,) and its normalised weights
        (out_size, K), zero beyond each sample's support.
    """
    scale = in_size / out_size
    support = scale  # bilinear: interp_size 2 -> support = 0.5 * 2 * scale when downscaling
    centers = scale * (np.arange(out_size) + 0.5)
    first = np.maximum((centers - support + 0.5).astype(np.int64), 0)
    last = np.minimum((centers + support + 0.5).astype(np.int64), in_size)
    k = int((last - first).max())
    j = first[:, None] + np.arange(k)[None, :]
    w = np.maximum(0.0, 1.0 - np.abs((j - centers[:, None] + 0.5) / scale))
    w[j >= last[:, None]] = 0.0
    w /= w.sum(axis=1, keepdims=True)
    return first, w.astype(np.float32)


def resize_long_edge_uint8(image: np.ndarray, long_edge: int | None) -> tuple[torch.Tensor, tuple[float, float]]:
    """:func:`glfeat.inference.resize_long_edge` of an H x W x 3 uint8 image, without a full-size float copy.

    Only downscaling (both sides shrink or stay) runs strip by strip; anything else goes through the library.
    Returns the (3, h, w) float32 tensor in [0, 1] and the scale ``(sx, sy)`` from its pixels to the original's.
    """
    h, w = image.shape[:2]
    nh, nw = inf.resized_size(h, w, long_edge)
    if (nh, nw) == (h, w) or nh > h or nw > w:
        return inf.resize_long_edge(inf.image_to_tensor(image), long_edge)
    src = torch.from_numpy(image).permute(2, 0, 1)  # (3, H, W) uint8 view
    out = torch.empty((3, nh, nw), dtype=torch.float32)
    first, weights = aa_weights(h, nh) if nh != h else (np.arange(h), np.ones((h, 1), np.float32))
    k = weights.shape[1]
    for r0 in range(0, nh, STRIP_ROWS):
        r1 = min(r0 + STRIP_ROWS, nh)
        lo, hi = int(first[r0]), min(int(first[r1 - 1]) + k, h)
        rows = src[:, lo:hi].float().div_(255.0)  # (3, rows, W): only the input rows this strip needs
        if nw != w:
            rows = F.interpolate(rows[None], size=(hi - lo, nw), mode="bilinear", align_corners=False, antialias=True)[
                0
            ]
        if nh != h:
            vw = torch.zeros((r1 - r0, hi - lo), dtype=torch.float32)  # vertical weights of this strip's rows
            for i in range(r0, r1):
                off = int(first[i]) - lo
                n = min(k, hi - lo - off)
                vw[i - r0, off : off + n] = torch.from_numpy(weights[i, :n])
            out[:, r0:r1] = torch.matmul(vw, rows)  # (rows_out, rows_in) @ (3, rows_in, nw)
        else:
            out[:, r0:r1] = rows
        del rows
    return out.clamp_(0.0, 1.0), (w / nw, h / nh)


def prepare_image(device: torch.device, image: np.ndarray, config: ExtractConfig) -> PreparedImage:
    """``GLFeat.prepare`` (validate, resize, to ``device``) of an H x W x 3 uint8 RGB image, memory-lean."""
    if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3):
        raise TypeError("prepare_image takes an H x W x 3 uint8 RGB array")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"image is empty: {image.shape[0]} x {image.shape[1]} pixels")
    size = (int(image.shape[1]), int(image.shape[0]))
    tensor, scale = resize_long_edge_uint8(image, config.resize)
    return prepared_at_scales(tensor.to(device), scale, size, config)
