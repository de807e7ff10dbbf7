"""Every bad-input case answers its documented status with a clear message, and readiness/deadlines behave."""

from __future__ import annotations

import os
import shutil
import struct
import subprocess
import sys
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import msgpack
import numpy as np
import pytest

import glfeat
from glfeat_contract import wire
from glfeat_service import Settings, create_app
from glfeat_service.cli import main as cli_main
from glfeat_service.runtime import StartupError

from .conftest import WAIT_S, Gate, TestClient, encode, make_image, seeded_model, serve, wait_ready

PNG = {"content-type": "image/png"}


@pytest.fixture(scope="module")
def client(model):
    settings = Settings(max_delay_ms=1.0, max_bytes=200_000, max_pixels=1_000_000, max_side=2000,
                        max_batch_images=3, max_keypoints_limit=1000, max_match_features=600)  # fmt: skip
    with serve(settings, model=model) as c:
        yield c


@pytest.fixture(scope="module")
def png():
    return encode(make_image(96, 64))


def png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width`` x ``height`` pixels, with (almost) no pixel data: a decompression bomb."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b"")
    )


def _status(client, path, **kwargs):
    r = client.post(path, **kwargs)
    body = r.json()
    assert body["status"] == r.status_code  # every error body is {"detail", "status"}
    return r.status_code, body["detail"]


# --------------------------------------------------------------------------------------------------------- 415
@pytest.mark.parametrize(
    ("body", "ctype"),
    [
        (b"hello", "text/plain"),
        (b'{"a": 1}', "application/json"),
        (b"GIF89a\x01\x00\x01\x00\x00\x00\x00;", "image/gif"),
        (b"GIF89a\x01\x00\x01\x00\x00\x00\x00;", "application/octet-stream"),  # sniffed
    ],
)
def test_unsupported_type_is_415(client, body, ctype):
    status, detail = _status(client, "/extract", content=body, headers={"content-type": ctype})
    assert status == 415
    assert "image/jpeg" in detail  # the message lists the supported types


def test_batch_and_match_need_their_own_body_types(client, png):
    assert _status(client, "/extract/batch", content=png, headers=PNG)[0] == 415
    assert _status(client, "/match", content=png, headers=PNG)[0] == 415


# --------------------------------------------------------------------------------------------------------- 400
def _corrupt_png():
    data = bytearray(encode(make_image(96, 64, 1)))
    for i in range(60, len(data) - 20):  # keep the signature and IHDR, wreck the compressed pixels
        data[i] ^= 0x5A
    return bytes(data)


@pytest.mark.parametrize(
    ("body", "ctype"),
    [
        (b"", "image/png"),
        (b"\x00\x01\x02\x03" * 100, "image/jpeg"),
        (b"\x89PNG\r\n\x1a\ngarbage after the signature", "image/png"),
        (_corrupt_png(), "image/png"),
        (b"\xff\xd8\xff\xe0" + b"\x00" * 50, "image/jpeg"),
    ],
    ids=["empty", "random-bytes", "bad-png-header", "corrupt-png-data", "bad-jpeg"],
)
def test_undecodable_is_400(client, body, ctype):
    status, _ = _status(client, "/extract", content=body, headers={"content-type": ctype})
    assert status == 400


def test_malformed_msgpack_bodies_are_400(client):
    assert _status(client, "/extract/batch", content=b"\xc1\xc1", headers={"content-type": wire.MSGPACK})[0] == 400
    assert _status(client, "/match", content=b"\xc1", headers={"content-type": wire.MSGPACK})[0] == 400
    assert _status(client, "/match", content=b"{", headers={"content-type": wire.JSON})[0] == 400


def test_bad_image_in_a_batch_is_an_item_error_the_others_succeed(client, png):
    body = wire.encode_images([png, b"junk", png])
    r = client.post("/extract/batch", content=body, headers={"content-type": wire.MSGPACK})
    assert r.status_code == 200
    items = wire.decode_batch(r.content)
    assert isinstance(items[1], wire.ItemError) and items[1].status == 400 and items[1].index == 1
    assert "junk" not in items[1].detail and items[1].detail
    assert all(isinstance(items[i], wire.ExtractResult) for i in (0, 2))


# --------------------------------------------------------------------------------------------------------- 413
def test_too_many_bytes_is_413_by_content_length(client):
    status, detail = _status(client, "/extract", content=b"\x00" * 200_001, headers=PNG)
    assert status == 413 and "200000" in detail


def test_too_many_bytes_is_413_while_streaming(client):
    def chunks():  # no Content-Length: chunked transfer encoding
        for _ in range(30):
            yield b"\x00" * 10_000

    status, _ = _status(client, "/extract", content=chunks(), headers=PNG)
    assert status == 413


@pytest.mark.parametrize(("w", "h"), [(100_000, 100_000), (9000, 9000), (1500, 800), (2100, 10)])
def test_decompression_bombs_and_big_images_are_413_from_the_header(client, w, h):
    bomb = png_header_only(w, h)
    assert len(bomb) < 200
    status, detail = _status(client, "/extract", content=bomb, headers=PNG)
    assert status == 413, detail


def test_resize_past_the_pixel_budget_is_413(model):
    with serve(Settings(max_delay_ms=1.0, max_batch_pixels=200_000), model=model) as c:
        status, detail = _status(c, "/extract?resize=2048", content=encode(make_image(96, 64)), headers=PNG)
    assert status == 413 and "resize" in detail


def test_multi_scale_past_the_pixel_budget_is_413(model):
    """Each scale alone fits the budget (96 x 64 at scale 1 pads to 96 x 64 = 6144), all three together do not."""
    with serve(Settings(max_delay_ms=1.0, max_batch_pixels=8000), model=model) as c:
        image = encode(make_image(96, 64))
        assert c.post("/extract", content=image, headers=PNG).status_code == 200
        status, detail = _status(c, "/extract?preset=glfeat-ms3-n5000", content=image, headers=PNG)
    assert status == 413 and "scales" in detail


def test_too_many_images_in_a_batch_is_413(client, png):
    body = wire.encode_images([png] * 4)
    assert _status(client, "/extract/batch", content=body, headers={"content-type": wire.MSGPACK})[0] == 413
    files = [("images", (f"{i}.png", png, "image/png")) for i in range(4)]
    assert _status(client, "/extract/batch", files=files)[0] == 413


def test_too_many_features_for_match_is_413(client):
    n = 601
    f = wire.ExtractResult(
        np.zeros((n, 2), np.float32), np.zeros(n, np.float32), np.zeros((n, 128), np.float32), (9, 9)
    )
    body = wire.encode_match_request(f, f)
    assert _status(client, "/match", content=body, headers={"content-type": wire.MSGPACK})[0] == 413


# --------------------------------------------------------------------------------------------------------- 422
@pytest.mark.parametrize(
    "query",
    [
        "max_keypoints=-1",
        "max_keypoints=abc",
        "max_keypoints=1001",  # over max_keypoints_limit
        "detection_threshold=2",
        "detection_threshold=nan",
        "nms_radius=-1",
        "resize=10",
        "resize=100000",
        "descriptor_dtype=float64",
        "preset=nope",
        "subpixel=maybe",
        "max_keypts=10",  # a typo must not pass silently
        "scales=abc",
        "scales=0",
        "scales=1,1",
        "scales=5",
        "scales=" + ",".join(str(0.1 * (i + 1)) for i in range(9)),  # more than 8
    ],
)
def test_bad_parameters_are_422(client, png, query):
    status, detail = _status(client, f"/extract?{query}", content=png, headers=PNG)
    assert status == 422, detail
    if query.startswith("scales"):
        assert "scales" in str(detail)


@pytest.mark.parametrize(
    "query", ["ratio=0", "ratio=1.5", "min_similarity=2", "geometry=affine", "ransac_threshold=0", "max_keypoints=601"]
)
def test_bad_match_parameters_are_422(client, png, query):
    files = {"image0": ("0.png", png, "image/png"), "image1": ("1.png", png, "image/png")}
    assert _status(client, f"/match?{query}", files=files)[0] == 422


def test_malformed_requests_are_422(client, png):
    # multipart without the expected fields
    assert _status(client, "/extract", files={"picture": ("a.png", png, "image/png")})[0] == 422
    assert _status(client, "/match", files={"image0": ("a.png", png, "image/png")})[0] == 422
    assert _status(client, "/extract", data={"image": "not a file"}, files={"x": ("x", b"", "a/b")})[0] == 422
    # an empty batch and a batch that is not a list of bytes
    assert (
        _status(client, "/extract/batch", content=msgpack.packb([]), headers={"content-type": wire.MSGPACK})[0] == 422
    )
    assert (
        _status(client, "/extract/batch", content=msgpack.packb([1]), headers={"content-type": wire.MSGPACK})[0] == 422
    )
    # feature sets: missing descriptors, wrong shapes, mismatched dimensions, non-finite values
    kp = wire.encode_array(np.zeros((2, 2), np.float32))
    cases = [
        {"features0": {"keypoints": kp}, "features1": {"keypoints": kp}},
        {"features0": {"keypoints": kp, "descriptors": wire.encode_array(np.zeros((3, 8), np.float32))},
         "features1": {"keypoints": kp, "descriptors": wire.encode_array(np.zeros((2, 8), np.float32))}},
        {"features0": {"keypoints": kp, "descriptors": wire.encode_array(np.zeros((2, 8), np.float32))},
         "features1": {"keypoints": kp, "descriptors": wire.encode_array(np.zeros((2, 16), np.float32))}},
        {"features0": {"keypoints": kp, "descriptors": wire.encode_array(np.full((2, 8), np.nan, np.float32))},
         "features1": {"keypoints": kp, "descriptors": wire.encode_array(np.zeros((2, 8), np.float32))}},
        {"features0": {"keypoints": kp, "descriptors": wire.encode_array(np.zeros((2, 8), np.uint8))},
         "features1": {"keypoints": kp, "descriptors": wire.encode_array(np.zeros((2, 8), np.uint8))}},
        {"features0": 1, "features1": 2},
        {"other": 1},
    ]  # fmt: skip
    for case in cases:
        status, detail = _status(client, "/match", content=msgpack.packb(case), headers={"content-type": wire.MSGPACK})
        assert status == 422, (case, detail)


def test_unknown_query_on_get_endpoints_is_422(client):
    assert client.get("/info?verbose=1").status_code == 422


def test_no_5xx_was_counted(client):
    text = client.get("/metrics").text
    lines = [line for line in text.splitlines() if line.startswith("glfeat_requests_total")]
    assert len(lines) > 5
    # /readyz answered 503 while the fixture waited for the warm-up; nothing else may have
    assert not [line for line in lines if 'status="5' in line and 'endpoint="/readyz"' not in line]


# --------------------------------------------------------------------------------------------- readiness, 504
def test_readyz_before_and_after_warm_up():
    model = seeded_model()
    gate = Gate(model)
    app = create_app(Settings(inference_processes=False, max_delay_ms=1.0), model=model)
    try:
        before_start = TestClient(app)  # no lifespan yet: nothing loaded
        assert before_start.get("/readyz").status_code == 503
        assert before_start.get("/healthz").status_code == 200
        with TestClient(app) as client:
            assert gate.entered.wait(WAIT_S)  # the warm-up pass is inside the network now
            r = client.get("/readyz")
            assert r.status_code == 503 and r.json() == {"status": "warming up"} and r.headers["retry-after"] == "1"
            assert client.get("/healthz").status_code == 200  # alive all along
            r = client.post("/extract", content=encode(make_image(96, 64)), headers=PNG)
            assert r.status_code == 503 and "warming up" in r.json()["detail"]
            assert client.get("/info").json()["state"] == "warming up"
            gate.open()
            wait_ready(client)
            assert client.get("/readyz").json() == {"status": "ready"}
            assert client.post("/extract", content=encode(make_image(96, 64)), headers=PNG).status_code == 200
    finally:
        gate.remove()


def test_deadline_is_504_and_the_service_recovers():
    model = seeded_model()
    gate = Gate(model)
    settings = Settings(max_delay_ms=0.0, max_batch_size=1, request_timeout_s=0.3, warmup=False)
    try:
        with serve(settings, model=model) as client, ThreadPoolExecutor(1) as pool:
            body = encode(make_image(96, 64))
            held = pool.submit(client.post, "/extract", content=body, headers=PNG)  # blocks the inference thread
            assert gate.entered.wait(WAIT_S)
            late = client.post("/extract", content=body, headers=PNG)  # queued behind it past its deadline
            assert late.status_code == 504 and "deadline" in late.json()["detail"]
            gate.open()
            assert held.result(WAIT_S).status_code == 504  # it outlived its own deadline too
            ok = client.post("/extract", content=body, headers=PNG)
            assert ok.status_code == 200
    finally:
        gate.remove()


# ---------------------------------------------------------------------------------------------------- startup
def test_no_silent_random_weights(tmp_path):
    """A build of the library without its weights file: the service refuses to start, naming both remedies."""
    package = Path(glfeat.__file__).parent
    shutil.copytree(package, tmp_path / "glfeat", ignore=shutil.ignore_patterns("*.pth", "__pycache__"))
    assert not (tmp_path / "glfeat" / "weights" / "glfeat.pth").exists()
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "GLFEAT_WEIGHTS": "default"}
    env.pop("GLFEAT_ALLOW_RANDOM_WEIGHTS", None)
    done = subprocess.run(
        [sys.executable, "-m", "glfeat_service", "--port", "0"],
        cwd=tmp_path,  # not the checkout, whose glfeat/ (with weights) would come first on sys.path
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2, done.stderr
    assert "GLFEAT_ALLOW_RANDOM_WEIGHTS" in done.stderr and "GLFEAT_WEIGHTS" in done.stderr
    assert "Traceback" not in done.stderr


def test_missing_weights_path_fails_start_up(tmp_path):
    settings = Settings(weights=str(tmp_path / "nope.pth"), allow_random_weights=True)
    with pytest.raises(StartupError, match=r"nope\.pth"), TestClient(create_app(settings)):
        pass


def test_random_weights_when_allowed_are_labelled(model):
    with serve(Settings(allow_random_weights=True, max_delay_ms=1.0, device="cpu")) as client:
        info = client.get("/info").json()
    assert info["model"]["weights"] == "random"


def test_invalid_settings_are_refused(capsys):
    assert cli_main(["--max-batch-size", "0"]) == 2
    assert "max_batch_size" in capsys.readouterr().err
    with pytest.raises(ValueError, match="float16"):
        Settings(precision="float16", device="cpu")


def test_shutdown_lets_in_flight_requests_finish():
    model = seeded_model()
    gate = Gate(model)
    app = create_app(Settings(inference_processes=False, max_delay_ms=0.0, max_batch_size=1, warmup=False), model=model)
    try:
        with ThreadPoolExecutor(1) as pool:
            client = TestClient(app)
            client.__enter__()
            wait_ready(client)
            held = pool.submit(client.post, "/extract", content=encode(make_image(96, 64)), headers=PNG)
            assert gate.entered.wait(WAIT_S)
            closing = pool.submit(client.__exit__, None, None, None)  # lifespan shutdown while the request runs
            time.sleep(0.05)
            gate.open()
            assert held.result(WAIT_S).status_code == 200
            closing.result(WAIT_S)
            assert app.state.runtime.state == "shutting down"
    finally:
        gate.remove()
