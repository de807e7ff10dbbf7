"""Round trips of every endpoint, in-process against the real app, in msgpack and JSON."""

from __future__ import annotations

import io
import math
import os

import numpy as np
import pytest
from PIL import Image

import glfeat
from glfeat import match as gmatch
from glfeat_contract import wire
from glfeat_service import Settings
from glfeat_service.runtime import available_cores, cgroup_cpu_quota, default_decode_workers

from .conftest import assert_same_features, decoded, encode, make_image, sample, serve

ACCEPT = {wire.MSGPACK: {}, wire.JSON: {"accept": wire.JSON}}


@pytest.fixture(scope="module")
def client(model):
    with serve(Settings(max_delay_ms=2.0), model=model) as c:
        yield c


@pytest.fixture(scope="module")
def image():
    return make_image(200, 150, seed=3)


def test_health_ready_info(client, model):
    assert client.get("/healthz").json() == {"status": "alive"}
    assert client.get("/readyz").json() == {"status": "ready"}
    info = client.get("/info").json()
    assert info["model"]["parameters"] == glfeat.count_parameters(model)
    assert info["model"]["weights"] == "random" and info["model"]["version"] == glfeat.__version__
    assert info["device"] == "cpu" and info["precision"] == model.resolve_precision("auto")
    assert info["batching"]["max_batch_size"] == 8 and info["batching"]["max_delay_ms"] == 2.0
    assert info["batching"]["decode_workers"] == client.app.state.runtime.pool._max_workers == 2  # CPU default
    assert info["wire_version"] == wire.WIRE_VERSION
    assert set(info["presets"]) == set(glfeat.PRESETS)


@pytest.mark.parametrize(
    ("device", "cores", "workers"), [("cpu", 2, 2), ("cpu", 64, 2), ("cuda", 2, 2), ("cuda", 8, 7), ("cuda", 64, 16)]
)
def test_default_decode_workers_follow_the_device(device, cores, workers):
    # on CUDA the pool decodes every image the device runs: one thread per core beside the event loop's
    assert default_decode_workers(device, cores) == workers


@pytest.mark.parametrize(
    ("files", "quota"),
    [
        ({"cpu.max": "max 100000\n"}, None),
        ({"cpu.max": "150000 100000\n"}, 1.5),
        ({"cpu/cpu.cfs_quota_us": "-1\n", "cpu/cpu.cfs_period_us": "100000\n"}, None),
        ({"cpu/cpu.cfs_quota_us": "200000\n", "cpu/cpu.cfs_period_us": "100000\n"}, 2.0),
        ({}, None),
    ],
)
def test_a_container_cpu_limit_caps_the_cores_the_service_uses(tmp_path, files, quota):
    """``docker run --cpus 1.5`` (cgroup v2) or a v1 quota: the inference workers follow the limit, not the host."""
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    assert cgroup_cpu_quota(str(tmp_path)) == quota
    affinity = len(os.sched_getaffinity(0))
    assert available_cores(str(tmp_path)) == (min(affinity, math.ceil(quota)) if quota else affinity)


def test_openapi_and_docs(client):
    schema = client.get("/openapi.json").json()
    assert {"/extract", "/extract/batch", "/match", "/healthz", "/readyz", "/info", "/metrics"} <= set(schema["paths"])
    body = schema["paths"]["/extract"]["post"]["requestBody"]["content"]
    assert {"image/jpeg", "image/png", "multipart/form-data"} <= set(body)
    assert client.get("/docs").status_code == 200


@pytest.mark.parametrize("fmt", wire.FORMATS)
def test_extract_raw_body_equals_library(client, model, image, fmt):
    r = client.post("/extract", content=encode(image), headers={"content-type": "image/png", **ACCEPT[fmt]})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith(fmt)
    assert r.headers["x-glfeat-wire-version"] == str(wire.WIRE_VERSION)
    got = wire.decode_extract(r.content, fmt)
    assert_same_features(got, model.extract(image).numpy())
    assert got.image_size == (200, 150) and got.descriptors.dtype == np.float32
    assert got.model == {"name": "glfeat", "weights": "random", "version": glfeat.__version__}
    assert set(got.timings) == {"decode_ms", "queue_ms", "inference_ms", "total_ms"}
    assert got.timings["total_ms"] >= got.timings["inference_ms"] >= 0


@pytest.mark.parametrize(
    ("ext", "ctype", "params"),
    [
        (".jpg", "image/jpeg", {"IMWRITE_JPEG_QUALITY": 90}),
        (".webp", "image/webp", {"IMWRITE_WEBP_QUALITY": 101}),  # > 100: lossless
        (".tiff", "image/tiff", {}),
        (".bmp", "image/bmp", {}),
    ],
)
def test_extract_every_supported_format(client, model, image, ext, ctype, params):
    data = encode(image, ext, **params)
    r = client.post("/extract", content=data, headers={"content-type": ctype})
    assert r.status_code == 200, r.text
    assert_same_features(wire.decode_extract(r.content), model.extract(decoded(data)).numpy())


def test_extract_multipart_and_octet_stream(client, model, image):
    data = encode(image)
    want = model.extract(image).numpy()
    r = client.post("/extract", files={"image": ("a.png", data, "image/png")})
    assert r.status_code == 200, r.text
    assert_same_features(wire.decode_extract(r.content), want)
    r = client.post("/extract", content=data, headers={"content-type": "application/octet-stream"})
    assert r.status_code == 200, r.text
    assert_same_features(wire.decode_extract(r.content), want)


def test_extract_options(client, model, image):
    data = encode(image)
    q = "max_keypoints=40&detection_threshold=0.01&nms_radius=3&remove_borders=8&subpixel=false"
    r = client.post(f"/extract?{q}", content=data, headers={"content-type": "image/png"})
    assert r.status_code == 200, r.text
    want = model.extract(
        image, max_keypoints=40, detection_threshold=0.01, nms_radius=3, remove_borders=8, subpixel=False
    ).numpy()
    got = wire.decode_extract(r.content)
    assert len(got.keypoints) == 40
    assert_same_features(got, want)


def test_resize_keeps_original_pixel_coordinates(client, model, image):
    r = client.post("/extract?resize=96", content=encode(image), headers={"content-type": "image/png"})
    got = wire.decode_extract(r.content)
    assert got.image_size == (200, 150)
    assert_same_features(got, model.extract(image, resize=96).numpy())
    assert got.keypoints[:, 0].max() > 96  # original pixels, not the 96-pixel network input
    assert (
        (got.keypoints >= -0.5).all() and (got.keypoints[:, 0] <= 199.5).all() and (got.keypoints[:, 1] <= 149.5).all()
    )


def test_preset(client, model, image):
    r = client.post("/extract?preset=glfeat-n1024-r640", content=encode(image), headers={"content-type": "image/png"})
    assert r.status_code == 200, r.text
    assert_same_features(
        wire.decode_extract(r.content), model.extract(image, config=glfeat.preset("glfeat-n1024-r640")).numpy()
    )


def test_multi_scale_preset(client, model, image):
    r = client.post("/extract?preset=glfeat-ms3-n5000", content=encode(image), headers={"content-type": "image/png"})
    assert r.status_code == 200, r.text
    want = model.extract(image, config=glfeat.preset("glfeat-ms3-n5000")).numpy()
    assert len(want) > len(model.extract(image, max_keypoints=5000))
    assert_same_features(wire.decode_extract(r.content), want)


def test_scales_query(client, model, image):
    r = client.post(
        "/extract?scales=1,0.5&max_keypoints=300", content=encode(image), headers={"content-type": "image/png"}
    )
    assert r.status_code == 200, r.text
    assert_same_features(
        wire.decode_extract(r.content), model.extract(image, max_keypoints=300, scales=(1.0, 0.5)).numpy()
    )


def test_descriptor_float16(client, model, image):
    data = encode(image)
    r16 = client.post("/extract?descriptor_dtype=float16", content=data, headers={"content-type": "image/png"})
    r32 = client.post("/extract", content=data, headers={"content-type": "image/png"})
    got16, got32 = wire.decode_extract(r16.content), wire.decode_extract(r32.content)
    assert got16.descriptors.dtype == np.float16
    np.testing.assert_allclose(got16.descriptors.astype(np.float32), got32.descriptors, atol=2e-3)
    assert len(r16.content) < 0.7 * len(r32.content)


def test_json_and_msgpack_carry_the_same_values(client, image):
    data = encode(image)
    a = wire.decode_extract(client.post("/extract", content=data, headers={"content-type": "image/png"}).content)
    b = wire.decode_extract(
        client.post("/extract", content=data, headers={"content-type": "image/png", "accept": wire.JSON}).content,
        wire.JSON,
    )
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)


def test_exif_orientation_is_applied(client, model, image):
    buf = io.BytesIO()
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise on display
    Image.fromarray(image).save(buf, "JPEG", quality=95, exif=exif)
    r = client.post("/extract", content=buf.getvalue(), headers={"content-type": "image/jpeg"})
    assert r.status_code == 200, r.text
    got = wire.decode_extract(r.content)
    assert got.image_size == (150, 200)  # width and height swapped: the displayed orientation
    assert_same_features(got, model.extract(decoded(buf.getvalue())).numpy())


def test_tiny_image_gives_typed_empty_result(client):
    r = client.post("/extract", content=encode(make_image(8, 8)), headers={"content-type": "image/png"})
    assert r.status_code == 200, r.text
    got = wire.decode_extract(r.content)
    assert got.keypoints.shape == (0, 2) and got.descriptors.shape == (0, 128) and got.image_size == (8, 8)


@pytest.mark.parametrize("fmt", wire.FORMATS)
def test_extract_batch_msgpack_in_order(client, model, fmt):
    images = [make_image(160, 120, 10), make_image(96, 64, 11), make_image(150, 110, 12)]
    body = wire.encode_images([encode(im) for im in images])
    r = client.post(
        "/extract/batch?max_keypoints=300", content=body, headers={"content-type": wire.MSGPACK, **ACCEPT[fmt]}
    )
    assert r.status_code == 200, r.text
    results = wire.decode_batch(r.content, fmt)
    assert [res.image_size for res in results] == [(160, 120), (96, 64), (150, 110)]
    for res, im in zip(results, images, strict=True):
        assert_same_features(res, model.extract(im, max_keypoints=300).numpy())


def test_extract_batch_multipart(client, model):
    images = [make_image(120, 90, 20), make_image(100, 100, 21)]
    files = [("images", (f"{i}.png", encode(im), "image/png")) for i, im in enumerate(images)]
    r = client.post("/extract/batch?descriptor_dtype=float16", files=files)
    assert r.status_code == 200, r.text
    results = wire.decode_batch(r.content)
    assert len(results) == 2 and results[0].descriptors.dtype == np.float16
    for res, im in zip(results, images, strict=True):
        assert_same_features(res, model.extract(im).numpy())


def _pair():
    """Image 0 and image 1 = image 0 shifted by (+6, +4) pixels (a pure translation homography)."""
    base = make_image(220, 170, seed=5)
    return base[:160, :200], base[4:164, 6:206]


@pytest.mark.parametrize("fmt", wire.FORMATS)
def test_match_two_images_with_homography(client, model, fmt):
    im0, im1 = _pair()
    files = {"image0": ("0.png", encode(im0), "image/png"), "image1": ("1.png", encode(im1), "image/png")}
    r = client.post("/match?geometry=homography&ratio=0.95&max_keypoints=500", files=files, headers=ACCEPT[fmt])
    assert r.status_code == 200, r.text
    m = wire.decode_match(r.content, fmt)
    f0, f1 = model.extract(im0, max_keypoints=500).numpy(), model.extract(im1, max_keypoints=500).numpy()
    np.testing.assert_allclose(m.keypoints0, f0.keypoints, atol=1e-4)
    np.testing.assert_allclose(m.keypoints1, f1.keypoints, atol=1e-4)
    want, want_scores = gmatch.mutual_nn_match(f0.descriptors, f1.descriptors, ratio=0.95)
    np.testing.assert_array_equal(m.matches, want)
    np.testing.assert_allclose(m.match_scores, want_scores, atol=1e-5)
    assert m.geometry == "homography" and m.model_matrix.shape == (3, 3)
    assert m.inliers.shape == (len(m.matches),) and m.inliers.dtype == bool
    assert m.image_size0 == (200, 160) and m.image_size1 == (200, 160)
    assert {"match_ms", "total_ms", "inference_ms"} <= set(m.timings)


@pytest.mark.parametrize("fmt", wire.FORMATS)
def test_match_two_feature_sets(client, fmt):
    im0, im1 = _pair()
    sets = []
    for im in (im0, im1):
        r = client.post("/extract?max_keypoints=400", content=encode(im), headers={"content-type": "image/png"})
        sets.append(wire.decode_extract(r.content))
    body = wire.encode_match_request(sets[0], sets[1], fmt)
    r = client.post("/match?min_similarity=0.5&geometry=fundamental", content=body,
                    headers={"content-type": fmt, **ACCEPT[fmt]})  # fmt: skip
    assert r.status_code == 200, r.text
    m = wire.decode_match(r.content, fmt)
    want, _ = gmatch.mutual_nn_match(sets[0].descriptors, sets[1].descriptors, min_similarity=0.5)
    np.testing.assert_array_equal(m.matches, want)
    assert (m.match_scores >= 0.5).all()
    np.testing.assert_array_equal(m.keypoints0, sets[0].keypoints)
    assert m.geometry == "fundamental" and m.inliers.shape == (len(want),)


def test_match_without_geometry_has_nil_model(client):
    im0, im1 = _pair()
    files = {"image0": ("0.png", encode(im0), "image/png"), "image1": ("1.png", encode(im1), "image/png")}
    m = wire.decode_match(client.post("/match", files=files).content)
    assert m.geometry is None and m.model_matrix is None and m.inliers is None and len(m.matches) > 0


def test_metrics_exposition(client, image):
    client.post("/extract", content=encode(image), headers={"content-type": "image/png"})
    text = client.get("/metrics").text
    for name in (
        "glfeat_requests_total",
        "glfeat_request_duration_seconds_bucket",
        "glfeat_queue_wait_seconds_bucket",
        "glfeat_inference_duration_seconds_bucket",
        "glfeat_batch_size_bucket",
        "glfeat_queue_depth",
        "glfeat_images_total",
        "glfeat_keypoints_per_image_bucket",
        "glfeat_model_info",
        "process_resident_memory_bytes",
    ):
        assert name in text, name
    assert sample(text, "glfeat_requests_total", endpoint="/extract", status="200") >= 1
    assert sample(text, "glfeat_images_total") >= 2  # warm-up + at least one request
    assert 'weights="random"' in text and 'device="cpu"' in text


def _alike_weights():
    from tests.data_paths import data_root, weights_root

    path = weights_root() / "alike-n" / "alike-n.pth"
    seq = data_root() / "homography" / "v_boat"
    if not path.is_file() or not (seq / "1.png").is_file():
        pytest.skip("needs alike-n/alike-n.pth and homography/v_boat (set GLFEAT_SHARED_WEIGHTS / GLFEAT_DATA)")
    return path, seq


def test_real_weights_match_a_real_homography_pair():
    """ALIKE-N weights on a real HPatches-layout pair: the service's homography agrees with the ground truth."""
    path, seq = _alike_weights()
    model = glfeat.GLFeat.from_pretrained(path, device="cpu")
    data0, data1 = (seq / "1.png").read_bytes(), (seq / "2.png").read_bytes()
    h_true = np.loadtxt(seq / "H_1_2")
    with serve(Settings(max_delay_ms=1.0, precision="float32"), model=model) as client:
        assert client.get("/info").json()["model"]["weights"] == "alike-n"
        r = client.post("/extract?resize=320&max_keypoints=1000", content=data0, headers={"content-type": "image/png"})
        reference = model.extract(decoded(data0), resize=320, max_keypoints=1000, precision="float32")
        assert_same_features(wire.decode_extract(r.content), reference.numpy())
        files = {"image0": ("1.png", data0, "image/png"), "image1": ("2.png", data1, "image/png")}
        r = client.post("/match?resize=320&max_keypoints=1000&geometry=homography&ratio=0.95", files=files)
    assert r.status_code == 200, r.text
    m = wire.decode_match(r.content)
    w, h = m.image_size0
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [w - 1, h - 1, 1], [0, h - 1, 1]], float).T

    def project(hm):
        p = hm @ corners
        return (p[:2] / p[2]).T

    error = np.linalg.norm(project(m.model_matrix) - project(h_true), axis=1).mean()
    assert m.inliers.sum() >= 100
    assert error < 5.0, (
        error
    )  # measured 0.9  # pixels of the original 850 x 680 image, features at a 320-pixel long edge
