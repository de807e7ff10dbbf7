"""Fixtures for the service tests: a seeded random model, small synthetic images, an in-process app factory and a
"gate" that holds the real model inside its forward pass (to observe warm-up, overload and deadlines
deterministically, without any wall-clock threshold)."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
import torch

import glfeat
from glfeat_service import Settings, create_app

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

#: Every bounded wait in these tests gives up after this long (a hang fails instead of blocking CI).
WAIT_S = 60.0
ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServiceProcess:
    """``python -m glfeat_service --host HOST --port PORT *flags`` on a free loopback port, its stdout and stderr in
    ``folder/server-PORT.log`` (read with :meth:`output`); ``env`` on top of the environment."""

    def __init__(self, folder: Path, *flags: str, host: str = "127.0.0.1", env: dict | None = None) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = folder / f"server-{self.port}.log"
        cmd = [sys.executable, "-m", "glfeat_service", "--host", host, "--port", str(self.port), *flags]
        environment = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
        with self.log.open("wb") as out:
            self.proc = subprocess.Popen(cmd, cwd=ROOT, env=environment, stdout=out, stderr=subprocess.STDOUT)

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_ready(self) -> None:
        """Until ``/readyz`` answers 200; fails when the process exits or after ``2 * WAIT_S``."""
        end = time.monotonic() + 2 * WAIT_S
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise AssertionError(f"server exited with {self.proc.returncode}: {self.output()[-2000:]}")
            try:
                if httpx.get(self.url + "/readyz", timeout=2.0).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        raise AssertionError("server not ready in time")


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """The CI machine has two cores shared with other work: one intra-op thread per test process."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def seeded_model() -> glfeat.GLFeat:
    """The random model ``glfeat_service.app.load_model`` serves with ``allow_random_weights`` (seed 0)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return glfeat.GLFeat().eval()


@pytest.fixture(scope="session")
def model() -> glfeat.GLFeat:
    return seeded_model()


def make_image(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A textured H x W x 3 uint8 RGB image (blobs, lines and noise) that gives plenty of keypoints."""
    rng = np.random.default_rng(seed)
    img = np.full((height, width, 3), 127, np.uint8)
    for _ in range(max(4, width * height // 1500)):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), int(rng.integers(2, max(3, width // 10))), colour, -1)
        else:
            x2, y2 = int(rng.integers(0, width)), int(rng.integers(0, height))
            cv2.line(img, (x, y), (x2, y2), colour, int(rng.integers(1, 4)))
    noise = rng.integers(-12, 13, img.shape)
    return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def encode(image: np.ndarray, ext: str = ".png", **params) -> bytes:
    """Encode an RGB image with OpenCV (``.png`` is lossless, so decoding gives ``image`` back)."""
    flags = []
    for k, v in params.items():
        flags += [getattr(cv2, k), v]
    ok, buf = cv2.imencode(ext, cv2.cvtColor(image, cv2.COLOR_RGB2BGR), flags)
    assert ok
    return buf.tobytes()


def decoded(data: bytes) -> np.ndarray:
    """What the service decodes from ``data`` (RGB), to compare against ``GLFeat.extract``."""
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _by_position(f):
    # a batched network call rounds differently from a single one in the last bits (~1e-7), which can swap the
    # order of two keypoints with equal scores: compare the sets, sorted by position
    order = np.lexsort((np.round(f.keypoints[:, 1], 2), np.round(f.keypoints[:, 0], 2)))
    return f.keypoints[order], f.scores[order], f.descriptors[order].astype(np.float32)


def post_all(client, bodies: list[bytes], query: str | list[str] = "") -> list:
    """PNG ``bodies`` posted to ``/extract`` at once, one thread each (``query``: one for all, or one per body);
    the responses in order."""
    with ThreadPoolExecutor(len(bodies)) as pool:
        futures = [
            pool.submit(client.post, f"/extract{q}", content=b, headers={"content-type": "image/png"})
            for b, q in zip(bodies, query if isinstance(query, list) else [query] * len(bodies), strict=True)
        ]
        return [f.result(timeout=WAIT_S) for f in futures]


def assert_same_features(got, want, atol: float = 1e-4) -> None:
    """Service result (wire.ExtractResult) vs ``GLFeat.extract(...).numpy()``: same keypoints, scores, descriptors."""
    assert tuple(got.image_size) == tuple(want.image_size)
    assert got.keypoints.shape == want.keypoints.shape, (got.keypoints.shape, want.keypoints.shape)
    assert got.descriptors.shape == want.descriptors.shape
    kp0, sc0, de0 = _by_position(got)
    kp1, sc1, de1 = _by_position(want)
    np.testing.assert_allclose(kp0, kp1, atol=atol)
    np.testing.assert_allclose(sc0, sc1, atol=atol)
    desc_atol = 2e-3 if got.descriptors.dtype == np.float16 else atol
    np.testing.assert_allclose(de0, de1, atol=desc_atol)


def wait_ready(client, timeout_s: float = WAIT_S) -> None:
    """Poll ``/readyz`` (bounded) until it answers 200."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if client.get("/readyz").status_code == 200:
            return
        time.sleep(0.02)
    raise AssertionError("service not ready in time")


@contextlib.contextmanager
def serve(
    settings: Settings | None = None,
    model: glfeat.GLFeat | None = None,
    ready: bool = True,
    raise_server_exceptions=True,
):
    """An in-process app with its lifespan running, as a TestClient; waits for readiness unless ``ready=False``.
    ``raise_server_exceptions=False``: a fault of the service is the 500 a client gets.

    Inference runs in threads of the test process (``inference_processes=False``) unless ``settings`` sets it: these
    tests hold and count the model's network calls in this process (:class:`Gate`), and a test app starts in
    milliseconds instead of seconds. ``test_processes.py`` tests the inference processes, and the tests that run
    ``python -m glfeat_service`` use them by default."""
    settings = settings or Settings(max_delay_ms=2.0)
    if "inference_processes" not in settings.model_fields_set:
        settings = settings.model_copy(update={"inference_processes": False})
    app = create_app(settings, model=model if model is not None else seeded_model())
    with TestClient(app, raise_server_exceptions=raise_server_exceptions) as client:
        if ready:
            wait_ready(client)
        yield client


class Gate:
    """Holds the real model at the start of each network call (its ``_levels``, the one entry of the fast path on
    every device) until :meth:`open`.

    ``entered`` is set each time a network call reaches the gate; every wait is bounded by :data:`WAIT_S`.
    """

    def __init__(self, model: glfeat.GLFeat) -> None:
        self.entered = threading.Event()
        self._open = threading.Event()
        self._model = model
        levels = model._levels

        def gated(*args, **kwargs):
            self.entered.set()
            self._open.wait(WAIT_S)
            return levels(*args, **kwargs)

        model.__dict__["_levels"] = gated

    def open(self) -> None:
        self._open.set()

    def remove(self) -> None:
        self._open.set()
        self._model.__dict__.pop("_levels", None)


def metric_value(text: str, name: str) -> float:
    """The value of one sample line ``name{...} value`` of a Prometheus exposition (0 when absent)."""
    for line in text.splitlines():
        if line.startswith(name + " ") or (line.startswith(name + "{") and line.split(" ")[0] == name):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def sample(text: str, name: str, **labels: str) -> float:
    """The value of the sample ``name`` with exactly these labels (0 when absent)."""
    want = name + ("{" + ",".join(f'{k}="{v}"' for k, v in labels.items()) + "}" if labels else "")
    for line in text.splitlines():
        key, _, value = line.rpartition(" ")
        if key == want:
            return float(value)
    return 0.0
