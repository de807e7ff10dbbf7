"""``glfeat.in_process.imdecode_rgb``, the decoder of the service and of the in-process extractor, gives exactly the
pixels of OpenCV's ``IMREAD_COLOR`` turned to RGB, for every format and pixel layout the service takes."""

from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
from PIL import Image

from glfeat.in_process import decode, imdecode_rgb


def reference(data: bytes) -> np.ndarray:
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _pixels(channels: int, dtype=np.uint8) -> np.ndarray:
    rng = np.random.default_rng(channels)
    top = np.iinfo(dtype).max
    small = rng.integers(0, top, (12, 16, channels), dtype=np.int64).astype(dtype)
    return cv2.resize(small, (64, 48), interpolation=cv2.INTER_LINEAR).reshape(48, 64, channels)


CASES = {
    "jpeg color": (".jpg", _pixels(3)),
    "jpeg gray": (".jpg", _pixels(1)),
    "png rgba": (".png", _pixels(4)),
    "png gray": (".png", _pixels(1)),
    "png 16-bit": (".png", _pixels(3, np.uint16)),
    "tiff": (".tiff", _pixels(3)),
    "webp": (".webp", _pixels(3)),
    "bmp": (".bmp", _pixels(3)),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_imdecode_rgb_equals_opencv_color_in_rgb_order(name):
    ext, pixels = CASES[name]
    ok, buf = cv2.imencode(ext, pixels)
    assert ok
    data = buf.tobytes()
    rgb = imdecode_rgb(data)
    assert rgb.dtype == np.uint8 and rgb.shape == (48, 64, 3)
    np.testing.assert_array_equal(rgb, reference(data))
    np.testing.assert_array_equal(decode(data), rgb)


def test_exif_orientation_is_applied_as_opencv_applies_it():
    buf = io.BytesIO()
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise on display
    Image.fromarray(_pixels(3)).save(buf, "JPEG", quality=95, exif=exif)
    rgb = imdecode_rgb(buf.getvalue())
    assert rgb.shape == (64, 48, 3)
    np.testing.assert_array_equal(rgb, reference(buf.getvalue()))


def test_real_photos(data_dir):
    for photo in sorted((data_dir / "photos").rglob("*.jpg"))[:5]:
        data = photo.read_bytes()
        np.testing.assert_array_equal(imdecode_rgb(data), reference(data))


@pytest.mark.parametrize("data", [b"\xff\xd8\xff not a jpeg", b""])
def test_undecodable_bytes(data):
    assert imdecode_rgb(data) is None
    with pytest.raises(ValueError, match="cannot decode"):
        decode(data)


def test_glfeat_extract_command_reads_files_as_the_library_decodes_them(tmp_path, capsys):
    """``glfeat extract``: the features of a file equal ``extract`` of its decoded pixels; a file that is not an
    image, or none at all, is refused with exit status 2 and a line naming it."""
    import glfeat
    from glfeat import cli

    path = tmp_path / "photo.jpg"
    ok, buf = cv2.imencode(".jpg", _pixels(3))
    assert ok
    path.write_bytes(buf.tobytes())
    out = tmp_path / "photo.npz"
    assert cli.main(["extract", str(path), "--out", str(out), "--max-keypoints", "64", "--device", "cpu"]) == 0
    saved = np.load(out)
    expected = glfeat.GLFeat.from_pretrained(device="cpu").extract(reference(path.read_bytes()), max_keypoints=64)
    np.testing.assert_array_equal(saved["keypoints"], expected.numpy().keypoints)
    np.testing.assert_array_equal(saved["descriptors"], expected.numpy().descriptors)
    capsys.readouterr()
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8\xff not a jpeg")
    for bad in (tmp_path / "broken.jpg", tmp_path / "missing.jpg", tmp_path):
        assert cli.main(["extract", str(bad), "--device", "cpu"]) == 2
        assert f"cannot read an image from {bad}" in capsys.readouterr().err
