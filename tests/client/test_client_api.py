"""GLFeatClient / AsyncGLFeatClient against a real service process: results, sources, EXIF, client-side resize,
matching, errors, retries on real 503s and connection failures, and load spreading over several servers."""

from __future__ import annotations

import asyncio
import io
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

import glfeat
from glfeat_client import (
    NO_RETRY,
    AsyncGLFeatClient,
    BadRequest,
    ExtractOptions,
    GLFeatClient,
    InvalidRequest,
    RetryPolicy,
    ServiceUnavailable,
    TransportError,
    UnsupportedMediaType,
    wire,
)
from glfeat_client.images import oriented_size

from .conftest import WAIT_S


def same(a: wire.ExtractResult, b: wire.ExtractResult) -> bool:
    return (
        np.array_equal(a.keypoints, b.keypoints)
        and np.array_equal(a.descriptors, b.descriptors)
        and np.array_equal(a.scores, b.scores)
        and tuple(a.image_size) == tuple(b.image_size)
    )


def nearest_within(a: np.ndarray, b: np.ndarray, tol: float) -> float:
    """The share of keypoints of ``a`` with a keypoint of ``b`` within ``tol`` pixels."""
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return float((d.min(axis=1) <= tol).mean())


@pytest.fixture(scope="module")
def photo(photos):
    return photos[0]


def test_extract_equals_the_library_on_the_original_pixels(client, photo, weights):
    """The features that come back are the library's on the same pixels: original-image coordinates, unit
    descriptors, the image's size."""
    f = client.extract(photo, max_keypoints=300)
    rgb = cv2.cvtColor(cv2.imread(str(photo), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    model = glfeat.GLFeat.from_pretrained(weights, device="cpu")
    want = model.extract(rgb, max_keypoints=300).numpy()
    assert f.keypoints.shape == (300, 2) and f.keypoints.dtype == np.float32
    assert f.descriptors.shape == (300, 128) and f.scores.shape == (300,)
    assert f.image_size == (rgb.shape[1], rgb.shape[0])
    assert f.model["weights"] == "alike-n"
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-4)
    np.testing.assert_allclose(f.keypoints, want.keypoints, atol=1e-3)
    np.testing.assert_allclose(f.descriptors, want.descriptors, atol=1e-3)
    # the resized network input still gives keypoints in pixels of the original image
    r = client.extract(photo, max_keypoints=300, resize=256)
    assert r.image_size == f.image_size
    assert (r.keypoints >= -0.5).all() and (r.keypoints[:, 0] <= rgb.shape[1] - 0.5).all()
    assert r.keypoints[:, 0].max() > 0.8 * rgb.shape[1]


def test_path_bytes_and_array_give_the_same_features(client, photo, tmp_path):
    by_path = client.extract(photo, **{"max_keypoints": 200})
    assert same(by_path, client.extract(photo.read_bytes(), max_keypoints=200))
    png = tmp_path / "p.png"
    Image.open(photo).save(png)
    array = np.asarray(Image.open(png).convert("RGB"))
    assert same(client.extract(png, max_keypoints=200), client.extract(array, max_keypoints=200))
    assert same(by_path, client.extract(photo, ExtractOptions(max_keypoints=200)))
    half = client.extract(photo, max_keypoints=200, descriptor_dtype="float16")
    assert half.descriptors.dtype == np.float16
    np.testing.assert_allclose(half.descriptors.astype(np.float32), by_path.descriptors, atol=2e-3)


def test_zero_keypoints_is_a_normal_answer(client, photo):
    f = client.extract(photo, detection_threshold=1.0)  # no score exceeds 1
    assert f.keypoints.shape == (0, 2) and f.descriptors.shape == (0, 128) and f.scores.shape == (0,)


def test_exif_orientation_and_client_downscale(client, photo, tmp_path):
    """A JPEG whose EXIF says "rotate 90°": features are those of the displayed image, in its pixels, and the
    client-side downscale (after the same orientation) maps its keypoints back onto them."""
    im = Image.open(photo)
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90° clockwise for display
    rotated = tmp_path / "rotated.jpg"
    im.save(rotated, quality=95, exif=exif.tobytes())
    width, height = im.size
    assert oriented_size(rotated) == (height, width)

    f = client.extract(rotated, max_keypoints=400)
    assert f.image_size == (height, width)
    shown = cv2.cvtColor(cv2.imread(str(rotated), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)  # applies the EXIF rotation
    assert shown.shape[:2] == (width, height)
    assert same(f, client.extract(shown, max_keypoints=400))

    server_side = client.extract(rotated, max_keypoints=400, resize=240)
    client_side = client.extract(rotated, max_keypoints=400, resize=240, downscale_upload=True)
    assert client_side.image_size == (height, width)
    assert nearest_within(client_side.keypoints, server_side.keypoints, 2.0) > 0.8


def test_extract_batch_matches_single_requests(client, photos):
    singles = [client.extract(p, max_keypoints=256) for p in photos[:3]]
    batch = client.extract_batch(photos[:3], max_keypoints=256)
    assert len(batch) == 3 and all(same(a, b) for a, b in zip(singles, batch, strict=True))


def test_match_images_and_feature_sets(client, strecha):
    a, b = (strecha / "Herz-Jesus-P8" / "images" / n for n in ("0003.jpg", "0004.jpg"))
    opts = {"max_keypoints": 1024, "resize": 640}
    fa, fb = client.extract(a, **opts), client.extract(b, **opts)
    by_features = client.match(fa, fb, ratio=0.95)
    by_images = client.match(a, b, ratio=0.95, **opts)
    assert np.array_equal(by_features.matches, by_images.matches)
    assert len(by_features.matches) > 100 and by_features.geometry is None and by_features.inliers is None
    verified = client.match(fa, fb, geometry="fundamental", ratio=0.95)
    assert verified.model_matrix.shape == (3, 3) and verified.inliers.dtype == bool
    assert 0.5 * len(verified.matches) < verified.inliers.sum() <= len(verified.matches)
    # the fundamental matrix holds for the inliers: x1^T F x0 ~ 0, a few pixels from the epipolar lines
    m = verified.matches[verified.inliers]
    x0 = np.c_[fa.keypoints[m[:, 0]], np.ones(len(m))]
    x1 = np.c_[fb.keypoints[m[:, 1]], np.ones(len(m))]
    lines = x0 @ verified.model_matrix.T
    dist = np.abs((x1 * lines).sum(1)) / np.linalg.norm(lines[:, :2], axis=1)
    assert np.median(dist) < 1.5


def test_errors_are_typed_and_not_retried(client, photo):
    with pytest.raises(BadRequest) as err:
        client.extract(b"\xff\xd8\xff\xe0 not really a jpeg")
    assert err.value.status == 400 and err.value.attempts == 1
    with pytest.raises(InvalidRequest) as err:
        client.extract(photo, preset="no-such-preset")
    assert err.value.status == 422
    with pytest.raises(InvalidRequest):
        client.extract(photo, max_keypoints=10**9)
    gif = io.BytesIO()
    Image.new("RGB", (8, 8)).save(gif, format="GIF")
    with pytest.raises(UnsupportedMediaType):
        client.extract(gif.getvalue())
    with pytest.raises(TypeError, match="unknown option"):
        client.extract(photo, max_keypoint=5)
    with pytest.raises(ValueError, match="resize"):
        ExtractOptions(resize=8)
    with pytest.raises(ValueError, match="downscale_upload"):
        ExtractOptions(downscale_upload=True)


def test_connection_errors_are_retried_then_raised(photo, dead_url):
    dead = dead_url
    with GLFeatClient(dead, retry=RetryPolicy(backoff_s=0.01, give_up_unreachable_s=0.3)) as c:
        with pytest.raises(TransportError) as err:
            c.extract(photo)
        assert err.value.attempts >= 3  # refused connections are retried by time, not counted against attempts
        assert c.health() == {dead: "unreachable"}
    with GLFeatClient(dead, retry=NO_RETRY) as c, pytest.raises(TransportError) as err:
        c.extract(photo)
    assert err.value.attempts == 1 and "connection refused" in str(err.value)


def test_retry_on_503_honours_retry_after(url, photo, client, make_proxy):
    """A real loopback server answers 503 + Retry-After twice, then forwards: the client gets the same result."""
    direct = client.extract(photo, max_keypoints=128)
    proxy = make_proxy(url, fail_first=2, retry_after="0.2")
    with GLFeatClient(proxy.url, retry=RetryPolicy(attempts=4, backoff_s=0.01)) as c:
        assert same(c.extract(photo, max_keypoints=128), direct)
    assert [s for _, s in proxy.requests("/extract")] == [503, 503, 200]

    proxy = make_proxy(url, fail_first=1, retry_after="0.2")
    with GLFeatClient(proxy.url, retry=NO_RETRY) as c, pytest.raises(ServiceUnavailable) as err:
        c.extract(photo)
    assert err.value.retry_after == pytest.approx(0.2) and err.value.attempts == 1


def test_a_server_that_says_retry_after_is_left_alone_meanwhile(url, photo, make_proxy):
    """With two servers, the one that answered 503 + Retry-After: 30 gets nothing more; the other takes it all."""
    busy = make_proxy(url, fail_first=1000, retry_after="30")
    free = make_proxy(url)
    with GLFeatClient(busy.url, free.url, retry=RetryPolicy(attempts=3, backoff_s=0.01)) as c:
        for _ in range(4):
            c.extract(photo, max_keypoints=64)
    assert len(busy.requests()) == 1 and len(free.requests("/extract")) == 4


def test_real_overload_503_then_retries_succeed(start_server, photos):
    """A real server admitting one image at a time: concurrent requests meet 503 + Retry-After without retries
    and all succeed with them."""
    small = start_server("--max-queue", "1", "--max-batch-size", "1")
    images = photos[:6]
    with GLFeatClient(small.url, retry=NO_RETRY) as c, ThreadPoolExecutor(6) as pool:
        overloaded = []
        for _ in range(10):  # bounded: a round in which no two requests overlap is possible, ten in a row are not
            outcomes = list(pool.map(lambda p: _outcome(c, p), images))
            overloaded = [o for o in outcomes if isinstance(o, ServiceUnavailable)]
            if overloaded:
                break
        assert overloaded and overloaded[0].retry_after is not None
        assert all(isinstance(o, wire.ExtractResult | ServiceUnavailable) for o in outcomes)
    with GLFeatClient(small.url, retry=RetryPolicy(attempts=20, backoff_s=0.05, max_retry_after_s=0.2)) as c:
        with ThreadPoolExecutor(6) as pool:
            results = list(pool.map(lambda p: c.extract(p, max_keypoints=128), images))
        sequential = [c.extract(p, max_keypoints=128) for p in images]
    assert all(same(a, b) for a, b in zip(results, sequential, strict=True))


def _outcome(c, path):
    try:
        return c.extract(path, max_keypoints=128)
    except ServiceUnavailable as err:
        return err


def test_requests_spread_over_servers_and_skip_a_dead_one(url, photos, make_proxy, dead_url):
    a, b = make_proxy(url), make_proxy(url)
    with GLFeatClient(a.url, b.url) as c:
        got = c.extract_many(photos[:8], max_keypoints=64, concurrency=4, progress=False)
    assert len(got) == 8
    na, nb = len(a.requests("/extract")), len(b.requests("/extract"))
    assert na + nb == 8 and na >= 2 and nb >= 2

    dead = dead_url
    with GLFeatClient(dead, url, retry=RetryPolicy(attempts=3, backoff_s=0.01)) as c:
        got = c.extract_many(photos[:4], max_keypoints=64, concurrency=2, progress=False)
        assert len(got) == 4
        servers = {s.url: s for s in c.pool.servers}
        assert servers[dead].failures >= 1 and servers[url].sent >= 4


def test_info_health_and_default_concurrency(client, url):
    assert client.health() == {url: "ready"}
    info = client.info()
    assert info["model"]["weights"] == "alike-n" and info["wire_version"] == wire.WIRE_VERSION
    # two batches in flight per server: one running, one being gathered
    assert client.default_concurrency() == min(
        2 * info["batching"]["max_batch_size"], info["batching"]["max_queue"] - 1
    )


def test_async_client_gives_the_same_results(client, url, photos):
    want = {p.name: client.extract(p, max_keypoints=128) for p in photos[:4]}

    async def run():
        async with AsyncGLFeatClient(url) as c:
            assert await c.health() == {url: "ready"}
            one = await c.extract(photos[0], max_keypoints=128)
            many = await c.extract_many(photos[:4], max_keypoints=128, progress=False)
            m = await c.match(one, many[photos[1].name])
            return one, many, m

    one, many, m = asyncio.run(run())
    assert same(one, want[photos[0].name])
    assert set(many) == set(want) and all(same(many[k], want[k]) for k in want)
    assert np.array_equal(m.matches, client.match(want[photos[0].name], want[photos[1].name]).matches)


def test_cli_output_closed_by_its_reader_exits_141_without_a_traceback(url):
    """``glfeat-client info | head -c 1``: the reader closes the pipe before the output is written."""
    script = Path(sys.executable).with_name("glfeat-client")
    command = [str(script)] if script.is_file() else [sys.executable, "-m", "glfeat_client.cli"]
    read, write = os.pipe()
    os.close(read)  # nobody will read: the first write fails with EPIPE
    try:
        proc = subprocess.run([*command, "info", "--url", url], stdout=write, stderr=subprocess.PIPE, text=True,
                              timeout=WAIT_S, check=False)  # fmt: skip
    finally:
        os.close(write)
    assert proc.returncode == 141, proc.stderr
    assert "Traceback" not in proc.stderr and "Exception ignored" not in proc.stderr, proc.stderr
