"""The service as a real uvicorn process (``python -m glfeat_service``) on a loopback port."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

import glfeat
from glfeat_contract import wire

from .conftest import ROOT, WAIT_S, assert_same_features, encode, free_port, make_image, sample


def start_server(*flags: str, env: dict | None = None) -> tuple[subprocess.Popen, str]:
    port = free_port()
    cmd = [
        sys.executable,
        "-m",
        "glfeat_service",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--log-level",
        "warning",
        *flags,
    ]
    environment = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=environment, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    return proc, f"http://127.0.0.1:{port}"


def wait_until_ready(proc: subprocess.Popen, url: str) -> None:
    end = time.monotonic() + 2 * WAIT_S
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise AssertionError(f"server exited with {proc.returncode}: {proc.stderr.read().decode()[-2000:]}")
        try:
            if httpx.get(url + "/readyz", timeout=2.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise AssertionError("server not ready in time")


def stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(WAIT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(WAIT_S)
    return proc.returncode


@pytest.fixture(scope="module")
def shipped() -> glfeat.GLFeat:
    """What ``python -m glfeat_service`` serves by default: the shipped weights."""
    return glfeat.GLFeat.from_pretrained("default", device="cpu")


@pytest.fixture(scope="module")
def server():
    proc, url = start_server(
        "--torch-threads", "1", "--max-batch-size", "4", "--max-delay-ms", "20", "--decode-workers", "2",
    )  # fmt: skip
    try:
        wait_until_ready(proc, url)
        with httpx.Client(base_url=url, timeout=WAIT_S) as client:
            yield proc, client
    finally:
        stop(proc)


@pytest.mark.parametrize("fmt", wire.FORMATS)
def test_round_trips(server, shipped, fmt):
    _, client = server
    accept = {"accept": fmt}
    assert client.get("/healthz").json() == {"status": "alive"}
    assert client.get("/readyz").json() == {"status": "ready"}
    assert client.get("/info").json()["model"]["weights"] == shipped.weights_name != "random"
    image = make_image(160, 120, seed=7)
    data = encode(image)
    want = shipped.extract(image).numpy()
    r = client.post("/extract", content=data, headers={"content-type": "image/png", **accept})
    assert r.status_code == 200 and r.headers["content-type"].startswith(fmt)
    assert_same_features(wire.decode_extract(r.content, fmt), want)
    r = client.post("/extract", files={"image": ("a.png", data, "image/png")}, headers=accept)
    assert_same_features(wire.decode_extract(r.content, fmt), want)
    r = client.post("/extract/batch", content=wire.encode_images([data, data]),
                    headers={"content-type": wire.MSGPACK, **accept})  # fmt: skip
    for res in wire.decode_batch(r.content, fmt):
        assert_same_features(res, want)
    files = {"image0": ("0.png", data, "image/png"), "image1": ("1.png", data, "image/png")}
    m = wire.decode_match(client.post("/match?geometry=homography", files=files, headers=accept).content, fmt)
    assert len(m.matches) == len(want.keypoints)  # an image matched with itself: every keypoint
    assert m.inliers.all()
    assert client.get("/openapi.json").status_code == 200


def test_concurrent_clients_are_batched(server, shipped):
    _, client = server
    images = [make_image(160, 120, seed=s) for s in range(8)]
    before = client.get("/metrics").text
    with ThreadPoolExecutor(8) as pool:
        responses = list(
            pool.map(
                lambda im: client.post("/extract", content=encode(im), headers={"content-type": "image/png"}), images
            )
        )
    after = client.get("/metrics").text
    assert [r.status_code for r in responses] == [200] * 8
    calls = sample(after, "glfeat_batch_size_count") - sample(before, "glfeat_batch_size_count")
    assert sample(after, "glfeat_batch_size_sum") - sample(before, "glfeat_batch_size_sum") == 8
    assert calls < 8  # at least one network call served several requests
    for r, im in zip(responses, images, strict=True):
        assert_same_features(wire.decode_extract(r.content), shipped.extract(im).numpy())


def test_errors_over_http(server):
    _, client = server
    assert client.post("/extract", content=b"x", headers={"content-type": "text/plain"}).status_code == 415
    assert client.post("/extract", content=b"\x00" * 64, headers={"content-type": "image/jpeg"}).status_code == 400
    assert (
        client.post("/extract?max_keypoints=-3", content=b"", headers={"content-type": "image/png"}).status_code == 422
    )


def test_sigterm_lets_in_flight_requests_finish():
    proc, url = start_server("--allow-random-weights", "--torch-threads", "1", "--max-batch-size", "2")
    try:
        wait_until_ready(proc, url)
        body = wire.encode_images([encode(make_image(320, 240, seed=s)) for s in range(12)])
        with ThreadPoolExecutor(1) as pool, httpx.Client(base_url=url, timeout=WAIT_S) as client:
            pending = pool.submit(client.post, "/extract/batch", content=body, headers={"content-type": wire.MSGPACK})
            end = time.monotonic() + WAIT_S
            while time.monotonic() < end and not pending.done():
                if sample(client.get("/metrics").text, "glfeat_images_in_flight") > 0:
                    break
                time.sleep(0.01)
            proc.send_signal(signal.SIGTERM)
            signalled_in_flight = not pending.done()
            r = pending.result(WAIT_S)
        assert signalled_in_flight
        assert r.status_code == 200
        assert len(wire.decode_batch(r.content)) == 12
        # uvicorn re-raises the signal once its graceful shutdown is done: "terminated by SIGTERM", not a crash
        assert proc.wait(WAIT_S) in (0, -signal.SIGTERM)
    finally:
        stop(proc)


def test_start_without_weights_fails_with_a_clear_message(tmp_path):
    missing = tmp_path / "no-such-weights.pth"
    proc, _ = start_server(env={"GLFEAT_ALLOW_RANDOM_WEIGHTS": "0", "GLFEAT_WEIGHTS": str(missing)})
    try:
        _, err = proc.communicate(timeout=WAIT_S)
    finally:
        stop(proc)
    assert proc.returncode == 2
    assert str(missing).encode() in err and b"GLFEAT_WEIGHTS" in err
