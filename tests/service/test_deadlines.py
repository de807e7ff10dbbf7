"""Deadlines and admission: expired or hopeless work never runs, dead jobs take no places, places come back after
every kind of failure, and feature-set matching has its own budget. Assertions are on what ran, never on seconds."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from glfeat_contract import wire
from glfeat_service import Settings
from glfeat_service.batcher import Batcher, DeadlineExceeded

from .conftest import WAIT_S, Gate, encode, make_image, sample, seeded_model, serve
from .test_uvicorn import start_server, stop, wait_until_ready

PNG = {"content-type": "image/png"}


def _run(coro):
    return asyncio.run(asyncio.wait_for(coro, WAIT_S))


class GatedRun:
    """A ``run_batch`` that records every payload it ran and holds the first call until :meth:`open`."""

    def __init__(self) -> None:
        self.ran: list = []
        self.entered = threading.Event()
        self._open = threading.Event()

    def __call__(self, payloads):
        self.ran.extend(payloads)
        self.entered.set()
        self._open.wait(WAIT_S)
        return list(payloads)

    def open(self) -> None:
        self._open.set()


def _wait_for(predicate) -> None:
    end = time.monotonic() + WAIT_S
    while not predicate():
        assert time.monotonic() < end, "condition not reached in time"
        time.sleep(0.005)


def test_an_expired_queued_job_is_dropped_and_never_runs():
    run = GatedRun()
    batcher = Batcher(run, max_batch_size=4, max_delay_s=0.0, max_batch_pixels=10_000, max_queue=4)
    batcher.start()
    try:

        async def scenario():
            held = asyncio.ensure_future(batcher.submit("held", "k", 1000, time.monotonic() + WAIT_S))
            await asyncio.to_thread(run.entered.wait, WAIT_S)
            with pytest.raises(DeadlineExceeded):  # queued behind the held call, its deadline passes
                await batcher.submit("expired", "k", 1, time.monotonic() + 0.05)
            assert batcher.queue_depth == 0  # it left the queue with its request
            run.open()
            assert (await held).value == "held"
            return await batcher.submit("after", "k", 1, time.monotonic() + WAIT_S)

        assert _run(scenario()).value == "after"
    finally:
        run.open()
        batcher.stop(timeout_s=WAIT_S)
    assert run.ran == ["held", "after"]
    assert batcher.network_calls == 2


def test_a_job_that_cannot_finish_in_time_gets_504_without_running():
    calls = []

    def slow(payloads):
        calls.append(list(payloads))
        time.sleep(0.01)
        return list(payloads)

    batcher = Batcher(slow, max_batch_size=2, max_delay_s=0.0, max_batch_pixels=10**9, max_queue=4, device="cpu")
    batcher.start()
    try:
        # before any measurement nothing is refused (nor after the first, which may be a stall)
        assert batcher.seconds_per_pixel is None
        assert _run(batcher.submit("small", "k", 1, time.monotonic() + WAIT_S)).value == "small"
        assert _run(batcher.submit("small", "k", 1, time.monotonic() + WAIT_S)).value == "small"
        speed = batcher.seconds_per_pixel
        assert speed is not None and speed > 0
        hopeless = int(10 * WAIT_S / speed)  # estimated at ten times the time left

        async def too_big():
            return await batcher.submit("big", "k", hopeless, time.monotonic() + WAIT_S)

        with pytest.raises(DeadlineExceeded, match="would take"):
            _run(too_big())
        assert batcher.refused_late == 1
        assert _run(batcher.submit("next", "k", 1, time.monotonic() + WAIT_S)).value == "next"
    finally:
        batcher.stop(timeout_s=WAIT_S)
    assert calls == [["small"], ["small"], ["next"]]  # the big one never reached the network


# A 36 MP image (the batch budget raised to hold it) against a 1 s deadline: seconds of work at the speed the warm-up
# measures on any CPU this runs on, while a small image takes milliseconds.
LARGE_IMAGE_SETTINGS = Settings(max_batch_size=2, max_delay_ms=0, request_timeout_s=1.0, max_batch_pixels=40_000_000)


@pytest.fixture(scope="module")
def big() -> bytes:
    return encode(np.full((6000, 6000, 3), 90, np.uint8))


def test_a_large_image_gets_504_at_once_and_the_next_small_one_200(model, big):
    settings = LARGE_IMAGE_SETTINGS  # the warm-up measures the speed
    small = encode(make_image(128, 96))
    with serve(settings, model=model) as client:
        batcher = client.app.state.runtime.batcher
        assert client.post("/extract", content=small, headers=PNG).status_code == 200  # a second measurement
        calls = batcher.network_calls
        r = client.post("/extract", content=big, headers=PNG)
        assert r.status_code == 504, r.text
        assert "would take" in r.json()["detail"]
        assert batcher.network_calls == calls  # it never ran
        assert client.post("/extract", content=small, headers=PNG).status_code == 200
        assert batcher.network_calls == calls + 1
        assert batcher.admitted == 0


def test_right_after_the_warm_up_a_large_image_gets_504_without_running(model, big):
    settings = LARGE_IMAGE_SETTINGS
    with serve(settings, model=model) as client:
        batcher = client.app.state.runtime.batcher
        calls = batcher.network_calls
        r = client.post("/extract", content=big, headers=PNG)
        assert r.status_code == 504, r.text
        assert "would take" in r.json()["detail"]
        assert batcher.network_calls == calls


def test_timed_out_requests_free_their_places_and_dead_jobs_do_not_run():
    model = seeded_model()
    settings = Settings(max_batch_size=1, max_delay_ms=0, max_queue=4, request_timeout_s=1.0)
    body = encode(make_image(96, 64))
    gate = None
    try:
        with serve(settings, model=model) as client, ThreadPoolExecutor(4) as pool:
            batcher = client.app.state.runtime.batcher
            calls = batcher.network_calls  # the warm-up's, which measured the speed
            gate = Gate(model)
            held = pool.submit(client.post, "/extract", content=body, headers=PNG)
            assert gate.entered.wait(WAIT_S)
            queued = [pool.submit(client.post, "/extract", content=body, headers=PNG) for _ in range(3)]
            assert [f.result(WAIT_S).status_code for f in queued] == [504] * 3
            assert held.result(WAIT_S).status_code == 504  # still inside the network when its deadline passed
            assert batcher.queue_depth == 0 and batcher.admitted == 0  # no dead job holds a place
            gate.open()
            _wait_for(lambda: batcher.network_calls == calls + 1 and batcher.drain_rate() is not None)
            assert client.post("/extract", content=body, headers=PNG).status_code == 200
            assert batcher.network_calls == calls + 2  # the held call and this one; the expired ones never ran
            assert sample(client.get("/metrics").text, "glfeat_images_in_flight") == 0
    finally:
        if gate is not None:
            gate.remove()


def _features(n: int, seed: int) -> wire.ExtractResult:
    rng = np.random.default_rng(seed)
    desc = rng.normal(size=(n, 128)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    kp = rng.uniform(0, 100, (n, 2)).astype(np.float32)
    return wire.ExtractResult(kp, rng.uniform(0, 1, n).astype(np.float32), desc, (100, 100), {}, {})


def test_feature_matching_is_answered_while_the_image_queue_is_full():
    model = seeded_model()
    gate = Gate(model)
    settings = Settings(max_batch_size=1, max_delay_ms=0, max_queue=1, warmup=False)
    body = encode(make_image(96, 64))
    match_body = wire.encode_match_request(_features(50, 1), _features(60, 2), wire.MSGPACK)
    try:
        with serve(settings, model=model) as client, ThreadPoolExecutor(1) as pool:
            runtime = client.app.state.runtime
            held = pool.submit(client.post, "/extract", content=body, headers=PNG)
            assert gate.entered.wait(WAIT_S)
            assert runtime.batcher.admitted == 1  # the image queue is full
            refused = client.post("/extract", content=body, headers=PNG)
            assert refused.status_code == 503 and int(refused.headers["retry-after"]) >= 1
            r = client.post("/match", content=match_body, headers={"content-type": wire.MSGPACK})
            assert r.status_code == 200, r.text
            assert runtime.match_slots.held == 0
            gate.open()
            assert held.result(WAIT_S).status_code == 200
            assert runtime.batcher.admitted == 0
    finally:
        gate.remove()


def test_places_come_back_after_errors_and_client_disconnects():
    proc, url = start_server("--allow-random-weights", "--max-queue", "2", "--max-batch-size", "1")
    try:
        wait_until_ready(proc, url)
        port = int(url.rsplit(":", 1)[1])
        good = encode(make_image(96, 64))
        statuses = [
            httpx.post(url + "/extract", content=b"\x89PNG\r\n\x1a\nbroken", headers=PNG, timeout=WAIT_S).status_code,
            httpx.post(url + "/extract", content=good, headers={"content-type": "text/plain"}, timeout=WAIT_S)
            .status_code,
            httpx.post(url + "/extract?max_keypoints=-1", content=good, headers=PNG, timeout=WAIT_S).status_code,
            httpx.post(url + "/match", content=b"{", headers={"content-type": "application/json"}, timeout=WAIT_S)
            .status_code,
        ]  # fmt: skip
        assert statuses == [400, 415, 422, 400]
        head = f"POST /extract HTTP/1.1\r\nhost: x\r\ncontent-type: image/png\r\ncontent-length: {len(good)}\r\n\r\n"
        for cut in (len(good) // 2, len(good)):  # gone during the upload, and gone while its image is processed
            with socket.create_connection(("127.0.0.1", port), timeout=WAIT_S) as s:
                s.sendall(head.encode() + good[:cut])
        end = time.monotonic() + WAIT_S
        while True:
            text = httpx.get(url + "/metrics", timeout=WAIT_S).text
            if sample(text, "glfeat_images_in_flight") == 0 and sample(text, "glfeat_queue_depth") == 0:
                break
            assert time.monotonic() < end, "places not given back"
            time.sleep(0.05)
        for _ in range(3):  # all places free: the full queue serves again
            assert httpx.post(url + "/extract", content=good, headers=PNG, timeout=WAIT_S).status_code == 200
        assert sample(httpx.get(url + "/metrics", timeout=WAIT_S).text, "glfeat_images_in_flight") == 0
    finally:
        stop(proc)
