"""Slow request bodies against a real uvicorn process on 127.0.0.1: connections that trickle their body in are
answered 408 (the documented error body, ``Connection: close``) and closed by the server within the configured
bounds, and the admission slots they held are free again for normal requests."""

from __future__ import annotations

import contextlib
import json
import select
import socket
import threading
import time

import httpx
import pytest

from .conftest import WAIT_S, encode, make_image
from .test_uvicorn import start_server, stop, wait_until_ready

SLOW = 48
BODY_TIMEOUT_S = 2.0
MIN_RATE = 1000


@pytest.fixture(scope="module")
def server():
    proc, url = start_server(
        "--allow-random-weights", "--torch-threads", "1", "--max-delay-ms", "1", "--max-queue", str(SLOW),
        "--body-timeout-s", str(BODY_TIMEOUT_S), "--min-body-rate", str(MIN_RATE),
    )  # fmt: skip
    try:
        wait_until_ready(proc, url)
        yield url
    finally:
        stop(proc)


def slow_upload(port: int, path: str, content_type: str, results: list, index: int) -> None:
    """Send a 100 000-byte body at ~25 bytes/s; record (status, headers, body, seconds until the server closed)."""
    start = time.monotonic()
    head = (
        f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: {content_type}\r\nContent-Length: 100000\r\n\r\n"
    ).encode()
    received = b""
    with socket.create_connection(("127.0.0.1", port), timeout=WAIT_S) as s:
        s.sendall(head + b"\x89PNG")
        while time.monotonic() - start < 4 * BODY_TIMEOUT_S + 10:
            readable, _, _ = select.select([s], [], [], 0.2)
            if readable:
                chunk = s.recv(65536)
                if not chunk:
                    break
                received += chunk
                continue
            with contextlib.suppress(OSError):
                s.sendall(b"\x00" * 5)
    closed_after = time.monotonic() - start
    head_part, _, body = received.partition(b"\r\n\r\n")
    lines = head_part.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1]) if lines and lines[0].startswith("HTTP/1.1") else None
    headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:])}
    results[index] = (status, headers, body, closed_after)


def test_slow_bodies_get_408_and_free_their_slots(server):
    port = int(server.rsplit(":", 1)[1])
    png = encode(make_image(96, 64))
    results: list = [None] * SLOW
    paths = [("/extract", "image/png"), ("/match", "application/msgpack"), ("/extract/batch", "application/msgpack")]
    threads = [
        threading.Thread(target=slow_upload, args=(port, *paths[i % len(paths)], results, i), daemon=True)
        for i in range(SLOW)
    ]
    for t in threads:
        t.start()
    with httpx.Client(base_url=server, timeout=WAIT_S) as http:
        time.sleep(0.5)
        assert http.get("/healthz").status_code == 200
        for t in threads:
            t.join(4 * BODY_TIMEOUT_S + 20)
        for i, (status, headers, body, closed_after) in enumerate(results):
            assert status == 408, (i, status, body[:300])
            assert headers.get("connection") == "close"
            error = json.loads(body)
            assert error["status"] == 408 and "did not arrive in time" in error["detail"] and error["request_id"]
            # the rate bound fires after the grace period; the server closes the connection with its answer
            assert closed_after < BODY_TIMEOUT_S + 3.0, (i, closed_after)
        # every slot the slow requests held is free: normal requests are served
        for _ in range(8):
            r = http.post("/extract", content=png, headers={"content-type": "image/png"})
            assert r.status_code == 200, r.text
        metrics = http.get("/metrics").text
        assert "glfeat" in metrics


def test_a_client_still_sending_after_its_408_reads_it_and_a_clean_close(server):
    """The server answers a body that is too slow while the client is still sending it; it then reads and drops the
    client's further bytes instead of closing at once (a close with bytes arriving resets the connection), and
    closes once the client has closed its side."""
    port = int(server.rsplit(":", 1)[1])
    head = b"POST /extract HTTP/1.1\r\nHost: x\r\nContent-Type: image/png\r\nContent-Length: 100000\r\n\r\n\x89PNG"
    with socket.create_connection(("127.0.0.1", port), timeout=WAIT_S) as s:
        s.sendall(head)
        readable, _, _ = select.select([s], [], [], 4 * BODY_TIMEOUT_S + 10)
        assert readable, "no answer to a body that stopped arriving"
        for _ in range(10):  # more of the body, after the answer: a client that writes before it reads
            time.sleep(0.05)
            s.sendall(b"\x00" * 100)
        s.shutdown(socket.SHUT_WR)
        received = b""
        while chunk := s.recv(65536):
            received += chunk
    assert received.startswith(b"HTTP/1.1 408 "), received[:200]
    body = received.partition(b"\r\n\r\n")[2]
    assert json.loads(body)["status"] == 408
