"""Images on the client side: what is uploaded, the size as displayed (EXIF orientation), EXIF focal lengths,
image folders, and the optional client-side downscale whose keypoints are mapped back.

Coordinates follow one convention: ``(x, y)`` pixels with pixel centres at integer coordinates, so a rescale by
``s`` maps ``x`` to ``(x + 0.5) * s - 0.5``. COLMAP's +0.5 is added only when writing COLMAP files.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

#: File suffixes taken as images when a folder is listed (case-insensitive).
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".tif", ".tiff", ".bmp", ".ppm", ".pgm")
CONTENT_TYPES = {
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
    ".png": "image/png",
    ".webp": "image/webp",
    ".tif": "image/tiff",
    ".tiff": "image/tiff",
    ".bmp": "image/bmp",
}
OCTET_STREAM = "application/octet-stream"  # the service sniffs the format
EXIF_ORIENTATION = 0x0112
EXIF_MAKE = 0x010F
EXIF_MODEL = 0x0110
EXIF_IFD = 0x8769
FOCAL_LENGTH = 0x920A
FOCAL_LENGTH_35MM = 0xA405
FOCAL_PLANE_X_RESOLUTION = 0xA20E
FOCAL_PLANE_RESOLUTION_UNIT = 0xA210
MM_PER_UNIT = {2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}  # inch, cm, mm, um

ImageSource = str | os.PathLike | bytes | bytearray | memoryview | np.ndarray


@dataclass(frozen=True)
class Upload:
    """An encoded image ready to send, and how to map its keypoints back to the original image.

    Attributes:
        data: the encoded file (JPEG, PNG, ...).
        content_type: its MIME type (``application/octet-stream`` lets the service sniff it).
        name: a display name (the file name, or ``"<bytes>"`` / ``"<array>"``).
        scale: ``(sx, sy)`` from the uploaded image's pixels to the original's, or None (uploaded as is).
        original_size: ``(width, height)`` of the original image as displayed, when ``scale`` is set.
    """

    data: bytes
    content_type: str
    name: str
    scale: tuple[float, float] | None = None
    original_size: tuple[int, int] | None = None


def content_type_for(path: str | os.PathLike) -> str:
    return CONTENT_TYPES.get(Path(path).suffix.lower(), OCTET_STREAM)


def encode_array(image: np.ndarray) -> bytes:
    """A (H, W) or (H, W, 3|4) uint8 array as a lossless PNG."""
    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)):
        raise ValueError(f"an image array must be (H, W) or (H, W, 1|3|4) uint8, got {a.shape} {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def to_upload(source: ImageSource) -> Upload:
    """The bytes to send for a path, encoded bytes or a uint8 array, unchanged (the service applies EXIF)."""
    if isinstance(source, np.ndarray):
        return Upload(encode_array(source), "image/png", "<array>")
    if isinstance(source, bytes | bytearray | memoryview):
        return Upload(bytes(source), OCTET_STREAM, "<bytes>")
    if isinstance(source, str | os.PathLike):
        path = Path(source)
        return Upload(path.read_bytes(), content_type_for(path), path.name)
    raise TypeError(f"an image is a path, encoded bytes or a uint8 numpy array, got {type(source).__name__}")


def downscaled_upload(source: ImageSource, long_edge: int, quality: int = 95) -> Upload:
    """The image after its EXIF orientation, downscaled so its long edge is exactly ``long_edge`` (as the service's
    ``resize`` would), re-encoded as JPEG of ``quality``; ``scale`` maps its pixels back to the original's.

    An image whose long edge is already at most ``long_edge`` is sent unchanged (the service's ``resize`` then
    applies to it as usual).
    """
    upload = to_upload(source)
    with Image.open(io.BytesIO(upload.data)) as im:
        oriented = ImageOps.exif_transpose(im)
        width, height = oriented.size
        if max(width, height) <= long_edge:
            return upload
        s = long_edge / max(width, height)
        size = (max(1, round(width * s)), max(1, round(height * s)))
        small = oriented.convert("RGB" if oriented.mode not in ("L", "RGB") else oriented.mode)
        small = small.resize(size, Image.Resampling.LANCZOS, reducing_gap=3.0)
    buf = io.BytesIO()
    small.save(buf, format="JPEG", quality=quality)
    return Upload(buf.getvalue(), "image/jpeg", upload.name, (width / size[0], height / size[1]), (width, height))


def map_back(keypoints: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    """Keypoints (N, 2) of a rescaled image to the original's pixels: ``(kp + 0.5) * s - 0.5``."""
    s = np.asarray(scale, np.float32)
    return ((np.asarray(keypoints, np.float32) + 0.5) * s - 0.5).astype(np.float32)


def _open(source: str | os.PathLike | bytes | bytearray | memoryview) -> Image.Image:
    """The image of a path or of encoded bytes, opened lazily (only its header is read until pixels are asked for)."""
    return Image.open(io.BytesIO(bytes(source)) if isinstance(source, bytes | bytearray | memoryview) else source)


def _exif(im: Image.Image):
    try:
        return im.getexif()
    except Exception:  # broken EXIF blocks are common; they must not stop a run
        return {}


def oriented_size(source: ImageSource) -> tuple[int, int]:
    """``(width, height)`` of the image as displayed (EXIF orientations 5-8 swap the stored sides).

    Reads only the header of a file.
    """
    if isinstance(source, np.ndarray):
        return int(source.shape[1]), int(source.shape[0])
    with _open(source) as im:
        width, height = im.size
        if _exif(im).get(EXIF_ORIENTATION, 1) in (5, 6, 7, 8):
            width, height = height, width
    return int(width), int(height)


def exif_focal_px(source: ImageSource) -> float | None:
    """The focal length in pixels of the image as displayed, from its EXIF, or None when EXIF does not say.

    From the 35 mm equivalent focal length (``f35 / 36 mm * long side``), else from the focal length in mm and the
    focal plane resolution. A downscaled copy whose EXIF was kept still gives the right value only via f35.
    """
    if isinstance(source, np.ndarray):
        return None
    with _open(source) as im:
        exif = _exif(im)
        if not exif:
            return None
        sub = exif.get_ifd(EXIF_IFD) if hasattr(exif, "get_ifd") else {}
        width, height = im.size

        def num(key):
            value = sub.get(key, exif.get(key))
            try:
                value = float(value)
            except (TypeError, ValueError, ZeroDivisionError):
                return None
            return value if np.isfinite(value) and value > 0 else None

        f35 = num(FOCAL_LENGTH_35MM)
        if f35:
            return f35 / 36.0 * max(width, height)
        f_mm, xres = num(FOCAL_LENGTH), num(FOCAL_PLANE_X_RESOLUTION)
        unit = MM_PER_UNIT.get(int(sub.get(FOCAL_PLANE_RESOLUTION_UNIT, 2) or 2))
        if f_mm and xres and unit:
            focal = f_mm * xres / unit  # pixels per mm on the sensor times mm
            # the resolution is of the stored (unrotated) sensor's x axis; focal length in pixels is isotropic
            return focal if 0.1 * max(width, height) < focal < 100 * max(width, height) else None
    return None


def exif_make_model(source: ImageSource) -> str | None:
    """``"Make Model"`` of the camera from EXIF, or None."""
    if isinstance(source, np.ndarray):
        return None
    with _open(source) as im:
        exif = _exif(im)
        parts = [str(exif.get(tag, "")).strip("\x00 ") for tag in (EXIF_MAKE, EXIF_MODEL)]
    return " ".join(p for p in parts if p) or None


def list_images(root: str | os.PathLike, suffixes: Iterable[str] = IMAGE_SUFFIXES) -> list[str]:
    """Image files under ``root`` (recursively) as sorted POSIX paths relative to it: the names used in h5 files.

    Raises:
        ValueError: ``root`` is not a folder or holds no image.
    """
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"{root} is not a folder")
    wanted = {s.lower() for s in suffixes}
    names = sorted(
        p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file() and p.suffix.lower() in wanted
    )
    if not names:
        raise ValueError(f"no images ({', '.join(sorted(wanted))}) under {root}")
    return names
