"""Pictures (:mod:`glfeat_client.viz`, ``glfeat-client plot``, ``sfm --plot-dir``) of real images and real service
results, rendered headless: the file's pixel size, that it is not blank, the drawn counts against the results, zero
matches, images of different sizes, grey and EXIF-rotated images; and the benchmarks' figures
(:mod:`glfeat.evaluation.plots`)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("matplotlib")

from glfeat_client import GLFeatClient, hloc, viz, wire

SMALL = {"max_keypoints": 512, "resize": 640}


@pytest.fixture(scope="module")
def herz(data):
    """Views 0 and 1 of Herz-Jesus-P8 (1024x683)."""
    folder = data / "posed" / "strecha" / "Herz-Jesus-P8" / "images"
    return folder / "0000.jpg", folder / "0001.jpg"


@pytest.fixture(scope="module")
def pair(url, herz):
    """Features of both views from the service and their verified matches."""
    with GLFeatClient(url) as client:
        f0, f1 = (client.extract(p, **SMALL) for p in herz)
        return f0, f1, client.match(f0, f1, geometry="fundamental")


def drawn(fig, gid: str) -> int:
    """How many segments (lines) or offsets (points) the collections with ``gid`` hold."""
    total = 0
    for c in fig.axes[0].collections:
        if c.get_gid() == gid:
            total += len(c.get_segments()) if hasattr(c, "get_segments") else len(c.get_offsets())
    return total


def picture(path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def assert_not_blank(pixels: np.ndarray) -> None:
    assert pixels.std() > 20, f"a blank picture (std {pixels.std():.1f})"


# ------------------------------------------------------------------------------------------------------ drawing
def test_keypoints_of_a_real_image(herz, pair, tmp_path):
    f0, _, _ = pair
    out = tmp_path / "kp.png"
    fig = viz.plot_keypoints(herz[0], f0, out=out, width=600)
    pixels = picture(out)
    assert pixels.shape[1] == 600 and pixels.shape[:2][::-1] == fig.canvas.get_width_height()
    assert 600 * 683 / 1024 < pixels.shape[0] < 600 * 683 / 1024 + 100  # the image and a title band
    assert_not_blank(pixels)
    assert drawn(fig, "keypoints") == len(f0.keypoints) > 100
    assert f"{len(f0.keypoints)} keypoints" in fig.get_suptitle()


def test_matches_inliers_and_outliers_are_all_drawn(herz, pair, tmp_path):
    result = pair[2]
    assert result.inliers is not None and 0 < result.inliers.sum() < len(result.matches)
    out = tmp_path / "matches.png"
    fig = viz.plot_matches(*herz, result, out=out, width=800)
    n_in = int(result.inliers.sum())
    assert drawn(fig, "inliers") == n_in and drawn(fig, "outliers") == len(result.matches) - n_in
    assert f"{len(result.matches)} matches, {n_in} inliers" in fig.get_suptitle()
    pixels = picture(out)
    assert pixels.shape[1] == 800 and 800 * 683 / 2062 < pixels.shape[0] < 800 * 683 / 2062 + 100
    assert_not_blank(pixels)

    few = viz.plot_matches(*herz, result, max_lines=40, width=400)  # a subset, the same one each time
    assert drawn(few, "inliers") + drawn(few, "outliers") == 40 and "40 drawn" in few.get_suptitle()
    again = viz.plot_matches(*herz, result, max_lines=40, width=400)
    assert drawn(again, "inliers") == drawn(few, "inliers")


def test_zero_matches_zero_keypoints_and_different_sizes(data, herz, pair, tmp_path):
    """A 1024x683 colour photo beside an 850x680 grey one, nothing matched; and an image without keypoints."""
    f0 = pair[0]
    grey = data / "homography" / "v_boat" / "1.png"
    assert Image.open(grey).mode == "L"
    none = wire.MatchResult(f0.keypoints, np.zeros((0, 2), np.float32), np.zeros((0, 2), np.int64),
                            np.zeros(0, np.float32), f0.image_size, (850, 680))  # fmt: skip
    fig = viz.plot_matches(herz[0], grey, none, out=tmp_path / "none.svg")
    assert drawn(fig, "matches") == 0 and fig.get_suptitle().startswith("0 matches")
    assert (tmp_path / "none.svg").read_text().lstrip().startswith("<?xml")

    empty = wire.ExtractResult(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 128), np.float32),
                               (850, 680))  # fmt: skip
    fig = viz.plot_keypoints([herz[0], grey], [f0, empty], out=tmp_path / "two.png", width=500)
    assert drawn(fig, "keypoints") == len(f0.keypoints)
    assert_not_blank(picture(tmp_path / "two.png"))


def test_grey_image_through_the_service(client, data, tmp_path):
    grey = data / "homography" / "v_boat" / "1.png"
    f = client.extract(grey, max_keypoints=300)
    fig = viz.plot_keypoints(grey, f, out=tmp_path / "grey.png", width=400)
    assert drawn(fig, "keypoints") == len(f.keypoints) > 0
    assert fig.axes[0].images[0].get_array().ndim == 2  # drawn as grey, not as a colour image
    assert_not_blank(picture(tmp_path / "grey.png"))


def test_exif_rotated_photo_is_drawn_as_displayed(client, photos, tmp_path):
    stored = Image.open(photos[0])
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90° clockwise for display
    rotated = tmp_path / "rotated.jpg"
    stored.save(rotated, quality=95, exif=exif.tobytes())
    width, height = stored.size
    f = client.extract(rotated, max_keypoints=200)
    assert f.image_size == (height, width)

    shown = viz.load_image(rotated)
    want = np.asarray(stored.transpose(Image.Transpose.ROTATE_270))
    assert shown.shape == want.shape and np.abs(shown.astype(int) - want).mean() < 6  # JPEG noise only
    fig = viz.plot_keypoints(rotated, f, out=tmp_path / "rotated.png", width=300)
    pixels = picture(tmp_path / "rotated.png")
    assert pixels.shape[1] == 300 and pixels.shape[0] > 300 * width / height  # portrait, as displayed
    assert drawn(fig, "keypoints") == len(f.keypoints)
    with pytest.raises(ValueError, match=f"{height}x{width} image, the image given is {width}x{height}"):
        viz.plot_keypoints(photos[0], f)  # the same file without its EXIF rotation


def test_pixel_centres_are_at_integer_coordinates():
    """Keypoint (x, y) of an image shown at one output pixel per image pixel lands at the centre of pixel (x, y)."""
    image = np.random.default_rng(0).integers(0, 255, (100, 200), dtype=np.uint8)
    kp = np.array([[0, 0], [199, 99], [50.5, 20]], np.float32)
    f = wire.ExtractResult(kp, np.ones(3, np.float32), np.zeros((3, 8), np.float32), (200, 100))
    fig = viz.plot_keypoints(image, f, width=200)
    (w, _), ax = fig.canvas.get_width_height(), fig.axes[0]
    got = ax.transData.transform(np.asarray(ax.collections[0].get_offsets()))
    top = ax.bbox.height  # display y counts up from the bottom of the image
    np.testing.assert_allclose(got, np.c_[kp[:, 0] + 0.5, top - (kp[:, 1] + 0.5)], atol=1e-6)
    assert w == 200


def test_bad_input_is_refused_with_the_reason(herz, pair):
    f0, f1, result = pair
    with pytest.raises(ValueError, match="one feature set per image"):
        viz.plot_keypoints(list(herz), [f0])
    with pytest.raises(ValueError, match=r"ends with one of \.png"):
        viz.check_output("out.gif")
    with pytest.raises(ValueError, match="PNG files only"):
        viz.check_output("out.svg", colors=64)
    with pytest.raises(ValueError, match="max_lines"):
        viz.plot_matches(*herz, result, max_lines=-1)
    with pytest.raises(ValueError, match="out of range"):
        viz.plot_matches(*herz, wire.MatchResult(f0.keypoints, f1.keypoints, np.array([[0, 10**6]]), np.ones(1)))


def test_a_missing_matplotlib_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    with pytest.raises(ImportError, match=r'pip install "glfeat-client\[viz\]"'):
        viz.check_output("out.png")


def test_no_matplotlib_on_import_and_no_pyplot_after_drawing():
    code = (
        "import sys, numpy as np; import glfeat_client.viz as viz; assert 'matplotlib' not in sys.modules;"
        "f = viz.wire.ExtractResult(np.zeros((1, 2), 'f4'), np.ones(1, 'f4'), np.zeros((1, 4), 'f4'), (8, 8));"
        "viz.plot_keypoints(np.zeros((8, 8), np.uint8), f); assert 'matplotlib.pyplot' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_palette_png_is_smaller(herz, pair, tmp_path):
    fig = viz.plot_matches(*herz, pair[2], max_lines=100, width=600)
    full, small = viz.save(fig, tmp_path / "full.png"), viz.save(fig, tmp_path / "small.png", colors=64)
    assert small.stat().st_size < full.stat().st_size / 2
    assert picture(small).shape == picture(full).shape


# --------------------------------------------------------------------------------------------------------- SfM
class _Point2D:
    def __init__(self, xy, triangulated: bool):
        self.xy, self._triangulated = np.asarray(xy, np.float64), triangulated

    def has_point3D(self) -> bool:
        return self._triangulated


class _Image:
    def __init__(self, name: str, keypoints: np.ndarray, triangulated: np.ndarray):
        self.name, self.has_pose = name, True
        self.points2D = [_Point2D(xy + 0.5, t) for xy, t in zip(keypoints, triangulated, strict=True)]  # COLMAP +0.5


class _Reconstruction:
    """What plot_sfm_images reads of a pycolmap.Reconstruction."""

    def __init__(self, images):
        self.images = dict(enumerate(images))


def test_sfm_pictures_of_the_weakest_images(herz, pair, tmp_path):
    """The unregistered image first (keypoints from features.h5), then the registered one with fewer 3-D points."""
    f0, f1, _ = pair
    folder = tmp_path / "images"
    (folder / "sub").mkdir(parents=True)
    names = ["a.jpg", "b.jpg", "sub/c.jpg"]
    for name, source in zip(names, [herz[0], herz[1], herz[0]], strict=True):
        shutil.copyfile(source, folder / name)
    with hloc.FeaturesWriter(tmp_path / "features.h5") as writer:
        writer.write("sub/c.jpg", f0)
    rng = np.random.default_rng(0)
    rec = _Reconstruction([_Image("a.jpg", f0.keypoints, rng.random(len(f0.keypoints)) < 0.5),
                           _Image("b.jpg", f1.keypoints, rng.random(len(f1.keypoints)) < 0.1)])  # fmt: skip
    written = viz.plot_sfm_images(rec, folder, tmp_path / "pictures", names, features=tmp_path / "features.h5",
                                  count=2, width=400)  # fmt: skip
    assert [p.name for p in written] == ["sub-c.jpg.png", "b.jpg.png"]
    assert all(p.is_file() for p in written)
    assert_not_blank(picture(written[0]))

    observations = viz.sfm_observations(rec, names, tmp_path / "features.h5")
    kp, mask, registered = observations["a.jpg"]
    np.testing.assert_allclose(kp, f0.keypoints, atol=1e-4)  # COLMAP's +0.5 taken off
    fig = viz.plot_observations(folder / "a.jpg", kp, mask, registered=registered, width=400)
    assert drawn(fig, "triangulated") == mask.sum() and drawn(fig, "untriangulated") == (~mask).sum()
    kp, mask, registered = observations["sub/c.jpg"]
    assert not registered and len(kp) == len(f0.keypoints) and not mask.any()
    fig = viz.plot_observations(folder / "sub" / "c.jpg", kp, mask, registered=False)
    assert "not registered" in fig.get_suptitle()


@pytest.mark.slow
def test_sfm_cli_writes_pictures(cli, url, herz, tmp_path):
    folder = tmp_path / "images"
    folder.mkdir()
    for k in range(4):
        shutil.copyfile(herz[0].parent / f"{k:04d}.jpg", folder / f"{k:04d}.jpg")
    run = cli("sfm", folder, "--out", tmp_path / "sfm", "--url", url, "--max-keypoints", "1024", "--resize", "640",
              "--threads", "1", "--no-progress", "--plot-dir", tmp_path / "pictures")  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert len(list((tmp_path / "pictures").glob("*.png"))) == 4


# --------------------------------------------------------------------------------------------------------- CLI
def test_plot_command_through_the_service(cli, url, herz, tmp_path):
    out = tmp_path / "ab.png"
    run = cli("plot", *herz, "--out", out, "--url", url, "--geometry", "fundamental", "--max-lines", "50",
              "--width", "700", *(f"--{k.replace('_', '-')}={v}" for k, v in SMALL.items()))  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "inliers" in run.stdout and "50 drawn" in run.stdout
    assert picture(out).shape[1] == 700
    run = cli("plot", herz[0], "--out", tmp_path / "a.png", "--url", url, "--max-keypoints", "100")
    assert run.returncode == 0, run.stderr
    assert "100 keypoints" in run.stdout
    assert_not_blank(picture(tmp_path / "a.png"))


def test_plot_command_from_hloc_files(cli, client, herz, tmp_path):
    folder = tmp_path / "images"
    folder.mkdir()
    for p in herz:
        shutil.copyfile(p, folder / p.name)
    features, matches = tmp_path / "features.h5", tmp_path / "matches.h5"
    client.extract_many(folder, features, progress=False, **SMALL)
    hloc.match_pairs(features, [("0000.jpg", "0001.jpg")], matches, progress=False)
    expected = len(hloc.read_matches(matches, "0000.jpg", "0001.jpg")[0])

    out = tmp_path / "files.png"
    run = cli("plot", "0000.jpg", "0001.jpg", "--features", features, "--matches", matches, "--image-dir", folder,
              "--out", out, "--colors", "64")  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == f"{out}: {expected} matches"
    assert Image.open(out).mode == "P"
    run = cli("plot", "0000.jpg", "nope.jpg", "--features", features, "--image-dir", folder, "--out", out)
    assert run.returncode == 2 and "no image 'nope.jpg'" in run.stderr and "'0000.jpg'" in run.stderr


# ------------------------------------------------------------------------------------------ benchmark figures
def test_hpatches_command_draws_the_mma_curves(data, tmp_path):
    from glfeat.evaluation.__main__ import main

    path = tmp_path / "hp.json"
    argv = ["hpatches", "--root", str(data / "homography"), "--sequences", "v_graffiti", "--methods", "sift,orb",
            "--max-keypoints", "300", "--json", str(path), "--plot", "--quiet"]  # fmt: skip
    assert main(argv) == 0
    pixels = picture(tmp_path / "hp.png")
    assert pixels.shape[1] > 300 and pixels.std() > 10
    from glfeat.evaluation.plots import plot_mma

    fig_path = plot_mma(json.loads(path.read_text()), tmp_path / "again.svg")  # from the JSON file as well
    assert fig_path.read_text().lstrip().startswith("<?xml")
    speed = picture(tmp_path / "hp-speed.png")  # MMA@3 against the run's own extraction speed
    assert speed.shape[1] > 300 and speed.std() > 10
    from glfeat.evaluation.plots import plot_speed_accuracy

    svg = plot_speed_accuracy(json.loads(path.read_text()), tmp_path / "speed.svg").read_text()
    assert "sift" in svg and "orb" in svg and "MMA@3" in svg  # a labelled point per method, the axis


def test_speed_chart_of_every_method(tmp_path):
    from glfeat.evaluation.plots import plot_speed

    tables = {"latency": {"glfeat fast float32": 17.7, "opencv sift": 15.3}, "throughput": {"opencv sift": 21.1}}
    out = plot_speed(tables, tmp_path / "speed.png", title="cpu, 2 threads")
    assert picture(out).std() > 10
    with pytest.raises(ValueError, match="ends with one of"):
        plot_speed(tables, tmp_path / "speed.gif")
