"""Stopping a real uvicorn process (``python -m glfeat_service``): after SIGTERM or SIGINT ``/readyz`` answers 503 on
new connections for the grace period while every request is still served, then the port closes, in-flight requests
finish and the process exits 0 without a traceback. And a device torch cannot use is one line and exit status 2."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
import torch

from glfeat_contract import wire
from glfeat_service.cli import DeviceError, check_device

from .conftest import ROOT, WAIT_S, ServiceProcess, encode, free_port, make_image, sample

GRACE_S = 3.0
#: One slow request: several images in one /extract/batch, two per network call, one torch thread, float32.
SLOW_IMAGES = 8
#: The most slow requests :func:`start_in_flight` sends (and the size of the tests' thread pools).
MOST_REQUESTS = 48
FLAGS = ("--allow-random-weights", "--torch-threads", "1", "--inference-workers", "1", "--max-batch-size", "2",
         "--precision", "float32", "--max-queue", str(MOST_REQUESTS * SLOW_IMAGES))  # fmt: skip


class Server(ServiceProcess):
    """The service with :data:`FLAGS` and ``flags``."""

    def __init__(self, tmp_path: Path, *flags: str) -> None:
        super().__init__(tmp_path, *FLAGS, *flags)

    def get(self, path: str) -> httpx.Response:
        """On a new connection (a new client each time)."""
        return httpx.get(self.url + path, timeout=WAIT_S)

    def refuses(self) -> bool:
        try:
            httpx.get(self.url + "/healthz", timeout=WAIT_S)
        except httpx.ConnectError:
            return True
        except (httpx.RemoteProtocolError, httpx.ReadError):  # accepted in the instant the listener closed
            return True
        return False

    def wait_refused(self, within_s: float) -> float:
        """Seconds until a new connection is refused (polled every 20 ms); fails after ``within_s``."""
        start = time.monotonic()
        while time.monotonic() - start < within_s:
            if self.refuses():
                return time.monotonic() - start
            time.sleep(0.02)
        raise AssertionError(f"the port still accepts connections {within_s} s on")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(WAIT_S)


@pytest.fixture
def start(tmp_path):
    servers: list[Server] = []

    def _start(*flags: str) -> Server:
        server = Server(tmp_path, *flags)
        servers.append(server)
        server.wait_ready()
        return server

    yield _start
    for server in servers:
        server.stop()


def slow_body(images: int = SLOW_IMAGES) -> bytes:
    return wire.encode_images([encode(make_image(640, 480, seed=s)) for s in range(images)])


def seconds_per_request(server: Server, body: bytes) -> float:
    """The fastest of two timed slow requests, alone on the server (the first also warms it up)."""
    times = []
    for _ in range(2):
        began = time.monotonic()
        r = httpx.post(server.url + "/extract/batch", content=body, headers={"content-type": wire.MSGPACK},
                       timeout=WAIT_S)  # fmt: skip
        assert r.status_code == 200, r.text
        times.append(time.monotonic() - began)
    return min(times)


def start_in_flight(server: Server, pool: ThreadPoolExecutor, seconds: float) -> list[Future]:
    """Enough slow /extract/batch requests, each on its own connection, for at least ``seconds`` of work (timed on
    this machine first, so a faster machine gets more of them); all admitted once this returns."""
    body = slow_body()
    count = min(MOST_REQUESTS - 2, max(2, math.ceil(seconds / seconds_per_request(server, body))))
    headers = {"content-type": wire.MSGPACK}
    pending = [
        pool.submit(httpx.post, server.url + "/extract/batch", content=body, headers=headers, timeout=WAIT_S)
        for _ in range(count)
    ]
    end = time.monotonic() + WAIT_S
    while time.monotonic() < end:
        if sample(server.get("/metrics").text, "glfeat_images_in_flight") >= count * SLOW_IMAGES:
            return pending
        done = [p.result() for p in pending if p.done()]
        assert not done, f"a slow request finished before the signal: {[(r.status_code, r.text[:200]) for r in done]}"
        time.sleep(0.02)
    raise AssertionError("the slow requests never got in flight")


def assert_all_served(pending: list[Future], images: int = SLOW_IMAGES) -> None:
    for p in pending:
        r = p.result(WAIT_S)
        assert r.status_code == 200, r.text
        assert len(wire.decode_batch(r.content)) == images


def assert_clean_exit(server: Server) -> None:
    assert server.proc.wait(WAIT_S) == 0
    out = server.output()
    assert "Traceback" not in out and "KeyboardInterrupt" not in out, out[-3000:]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_stop_signal_turns_readyz_503_then_drains(start, sig):
    server = start("--shutdown-grace-s", str(GRACE_S))
    one = encode(make_image(160, 120, seed=1))
    with ThreadPoolExecutor(MOST_REQUESTS) as pool:
        pending = start_in_flight(server, pool, 2 * GRACE_S)
        server.proc.send_signal(sig)
        signalled = time.monotonic()

        r = server.get("/readyz")  # a new connection, straight after the signal
        assert r.status_code == 503 and r.json() == {"status": "shutting down"}
        assert server.get("/healthz").status_code == 200
        # a new request during the grace period: accepted and served (after the images queued before it)
        late = pool.submit(
            httpx.post, server.url + "/extract", content=one, headers={"content-type": "image/png"}, timeout=WAIT_S
        )
        assert server.get("/readyz").status_code == 503
        assert time.monotonic() - signalled < GRACE_S, "the checks above ran within the grace period"

        server.wait_refused(within_s=WAIT_S)
        assert time.monotonic() - signalled >= GRACE_S - 0.2, "the port stays open for the grace period"
        assert not all(p.done() for p in pending), "in flight when the port closed"
        assert_all_served(pending)
        r = late.result(WAIT_S)
        assert r.status_code == 200 and len(wire.decode_extract(r.content).keypoints) > 0
    assert_clean_exit(server)


def test_a_second_signal_ends_the_grace_period(start):
    server = start("--shutdown-grace-s", "60")
    with ThreadPoolExecutor(MOST_REQUESTS) as pool:
        pending = start_in_flight(server, pool, 4.0)
        server.proc.send_signal(signal.SIGTERM)
        assert server.get("/readyz").status_code == 503
        signalled = time.monotonic()
        server.proc.send_signal(signal.SIGTERM)
        server.wait_refused(within_s=WAIT_S / 2)  # not the 60 s of the grace period
        assert time.monotonic() - signalled < WAIT_S / 2
        assert not all(p.done() for p in pending), "in flight when the port closed"
        assert_all_served(pending)
    assert_clean_exit(server)


def test_no_grace_period_closes_the_port_at_once(start):
    server = start("--shutdown-grace-s", "0")
    with ThreadPoolExecutor(MOST_REQUESTS) as pool:
        pending = start_in_flight(server, pool, 4.0)
        server.proc.send_signal(signal.SIGTERM)
        server.wait_refused(within_s=2.0)
        assert not all(p.done() for p in pending), "in flight when the port closed"
        assert_all_served(pending)
    assert_clean_exit(server)


def test_the_started_process_keeps_its_start_up_objects_out_of_garbage_collection(start):
    server = start("--shutdown-grace-s", "0")
    (line,) = [line for line in server.output().splitlines() if "kept out of garbage collection" in line]
    assert int(line.rsplit(": ", 1)[1].split()[0]) > 10_000, line  # the imported modules and the model at least
    assert server.get("/readyz").status_code == 200
    server.proc.send_signal(signal.SIGTERM)
    assert_clean_exit(server)


def test_freeze_startup_objects_leaves_only_new_objects_to_the_collector():
    code = (
        "import gc; from glfeat_service.cli import freeze_startup_objects; "
        "n = freeze_startup_objects(); assert n == gc.get_freeze_count() > 1000, n; "
        "assert len(gc.get_objects()) < n / 10, (len(gc.get_objects()), n); print('ok')"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=WAIT_S,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, check=False)  # fmt: skip
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr


def _one_line_error(*flags: str) -> str:
    port = str(free_port())
    result = subprocess.run(
        [sys.executable, "-m", "glfeat_service", "--host", "127.0.0.1", "--port", port, *flags],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, timeout=WAIT_S,
        check=False,
    )  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr and result.stdout == ""
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("error: --device "), line
    return line


@pytest.mark.skipif(torch.version.cuda is not None, reason="a torch build without CUDA")
def test_cuda_on_a_cpu_only_torch_is_one_line():
    line = _one_line_error("--device", "cuda")
    assert "no CUDA support" in line and torch.__version__ in line and "--device cpu" in line


def test_an_unknown_device_is_one_line():
    assert "unknown device" in _one_line_error("--device", "tpu:0")


def test_check_device(monkeypatch):
    check_device(None)
    check_device("cpu")
    for bad in ("gpu", "cuda:x", "mps", ""):
        with pytest.raises(DeviceError, match="unknown device"):
            check_device(bad)
    monkeypatch.setattr(torch.version, "cuda", None)
    monkeypatch.setattr(torch.version, "hip", None, raising=False)
    with pytest.raises(DeviceError, match="no CUDA support"):
        check_device("cuda")
    monkeypatch.setattr(torch.version, "cuda", "12.4")
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 0)
    with pytest.raises(DeviceError, match="no CUDA device is visible"):
        check_device("cuda:0")
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    check_device("cuda")
    check_device("cuda:1")
    with pytest.raises(DeviceError, match=r"--device cuda:7: there are 2 CUDA device\(s\) \(cuda:0 to cuda:1\)"):
        check_device("cuda:7")
