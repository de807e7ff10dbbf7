"""Fixtures of the client tests: a real service process (``python -m glfeat_service``, ALIKE-N weights) on a loopback
port, real images from the data root, and a real loopback HTTP proxy that can answer 503 (or 401, 408, 429...) before
forwarding, and ask for an API key.

The session server runs one image per network call (``--max-batch-size 1``) with one torch thread: batched
convolutions round differently from single ones (1e-5 px), and the resume tests compare files bit for bit.
"""

from __future__ import annotations

import contextlib
import http.server
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from tests.data_paths import data_root, weights_root

ROOT = Path(__file__).resolve().parents[2]
#: Every bounded wait here gives up after this long: a hang fails instead of blocking CI.
WAIT_S = 120.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """A ``python -m glfeat_service`` subprocess on a free loopback port; stopped with SIGTERM (then SIGKILL)."""

    def __init__(self, weights: Path, *flags: str, log: Path, token: str | None = None):
        self.token = token  # the API key that /readyz is polled with, if any
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = {
            **os.environ,
            "PYTHONPATH": str(ROOT),
            "GLFEAT_WEIGHTS": str(weights),
            "GLFEAT_TORCH_THREADS": "1",
            "GLFEAT_DECODE_WORKERS": "1",
        }
        cmd = [sys.executable, "-m", "glfeat_service", "--host", "127.0.0.1", "--port", str(self.port)]
        self.log = log
        self._log_file = open(log, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [*cmd, "--log-level", "warning", *flags], cwd=ROOT, env=env, stdout=self._log_file, stderr=subprocess.STDOUT
        )

    def wait_ready(self) -> None:
        end = time.monotonic() + WAIT_S
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}: {self.log.read_text()[-2000:]}")
            try:
                headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
                if httpx.get(self.url + "/readyz", headers=headers, timeout=2.0).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"server not ready after {WAIT_S} s: {self.log.read_text()[-2000:]}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(30)
        self._log_file.close()


@pytest.fixture
def dead_url() -> str:
    """A loopback URL where nothing listens (connection refused)."""
    return f"http://127.0.0.1:{free_port()}"


@pytest.fixture(scope="session")
def weights() -> Path:
    path = weights_root() / "alike-n" / "alike-n.pth"
    if not path.is_file():
        pytest.skip(f"ALIKE-N checkpoint not found at {path} (set GLFEAT_SHARED_WEIGHTS)")
    return path


@pytest.fixture(scope="session")
def data() -> Path:
    root = data_root()
    if not (root / "posed" / "strecha").is_dir() or not (root / "photos" / "bsds500" / "val").is_dir():
        pytest.skip(f"real data not found at {root} (set GLFEAT_DATA)")
    return root


@pytest.fixture(scope="session")
def start_server(weights, tmp_path_factory):
    """A factory of extra real servers (flags of ``glfeat serve``; ``token``: the API key to poll /readyz with), all
    stopped at the end of the session."""
    started: list[ServerProcess] = []

    def start(*flags: str, token: str | None = None) -> ServerProcess:
        log = tmp_path_factory.mktemp("server") / "server.log"
        server = ServerProcess(weights, *flags, log=log, token=token)
        started.append(server)
        server.wait_ready()
        return server

    yield start
    for server in started:
        server.stop()


@pytest.fixture(scope="session")
def server(start_server) -> ServerProcess:
    return start_server("--max-batch-size", "1")


@pytest.fixture(scope="session")
def url(server) -> str:
    return server.url


@pytest.fixture
def client(url):
    from glfeat_client import GLFeatClient

    with GLFeatClient(url) as c:
        yield c


@pytest.fixture(scope="session")
def photos(data) -> list[Path]:
    """Twelve real 481x321 / 321x481 photographs."""
    return sorted((data / "photos" / "bsds500" / "val").glob("*.jpg"))[:12]


@pytest.fixture(scope="session")
def photo_dir(photos, tmp_path_factory) -> Path:
    """A folder of real photos, three of them in a sub-folder (names like ``sub/x.jpg``)."""
    folder = tmp_path_factory.mktemp("photos")
    (folder / "sub").mkdir()
    for i, p in enumerate(photos):
        shutil.copy(p, folder / ("sub" if i % 4 == 3 else "") / p.name)
    return folder


@pytest.fixture(scope="session")
def strecha(data) -> Path:
    return data / "posed" / "strecha"


# --------------------------------------------------------------------------------------------------- proxy
#: The ``detail`` of the proxy's own answers.
PROXY_DETAILS = {
    401: "missing or invalid API key (proxy)",
    408: "request body not received in time (proxy)",
    429: "quota exceeded (proxy)",
    503: "queue full (proxy)",
}


class Proxy:
    """A real HTTP server on loopback in front of ``upstream``.

    With ``token``, a request without ``Authorization: Bearer <token>`` gets 401 with ``WWW-Authenticate: Bearer``.
    The first ``fail_first`` other requests get ``status`` (503 unless told) with ``Retry-After: retry_after``
    (None: no header) and ``headers``. The proxy's own answers have the service's error body (``detail`` or a
    default for the status, status,
    request_id) and echo the request's ``X-Request-ID`` (``headers`` may replace it). Every other request is
    forwarded, with its Authorization and request-id headers, and the answer relayed. ``log`` lists (path, status)
    and ``seen`` the headers (lower-case names) of each request.

    :meth:`pause` closes the listening socket and every open connection, so that connecting is refused (a server
    that went away); :meth:`resume` listens again on the same port; :meth:`pause_for` does both, the second after
    a delay, in the background. With ``hold_after``, the requests to ``/extract`` after the first ``hold_after`` wait
    (a server that stopped answering) until :meth:`release` or :meth:`close`.
    """

    FORWARDED = ("content-type", "accept", "authorization", "x-request-id", "x-request-attempt")
    RELAYED = ("content-type", "retry-after", "x-glfeat-wire-version", "x-request-id", "www-authenticate")

    def __init__(
        self,
        upstream: str,
        fail_first: int = 0,
        retry_after: str | None = "1",
        status: int = 503,
        headers: dict[str, str] | None = None,
        token: str | None = None,
        detail: str | None = None,
        hold_after: int | None = None,
    ):
        self.upstream, self.fail_first, self.retry_after = upstream, fail_first, retry_after
        self.hold_after, self.extracts, self.released = hold_after, 0, threading.Event()
        self.status, self.extra_headers, self.token, self.detail = status, dict(headers or {}), token, detail
        self.log: list[tuple[str, int]] = []
        self.seen: list[dict[str, str]] = []
        self.failed = 0
        self.lock = threading.Lock()
        self.connections: set[socket.socket] = set()
        self.resumed_at: int | None = None  # len(log) when the proxy last resumed
        self.http = httpx.Client(timeout=WAIT_S, trust_env=False)
        proxy = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # quiet
                pass

            def setup(self):
                super().setup()
                with proxy.lock:
                    proxy.connections.add(self.connection)

            def finish(self):
                with contextlib.suppress(OSError):
                    super().finish()
                with proxy.lock:
                    proxy.connections.discard(self.connection)

            def _refuse(self, status: int, headers: dict[str, str]):
                request_id = self.headers.get("x-request-id")
                detail = proxy.detail or PROXY_DETAILS.get(status, "refused (proxy)")
                body = {"detail": detail, "status": status}
                headers = {**({"X-Request-ID": request_id} if request_id else {}), **headers}
                body["request_id"] = next((v for k, v in headers.items() if k.lower() == "x-request-id"), None)
                payload = json.dumps(body).encode()
                self.send_response(status)
                for key, value in headers.items():
                    self.send_header(key, value)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(payload)))
                self.end_headers()
                self.wfile.write(payload)

            def _any(self):
                with contextlib.suppress(OSError):  # the client left (a CLI that exited), or the proxy paused
                    self._handle()

            def _handle(self):
                body = self.rfile.read(int(self.headers.get("content-length") or 0))
                path = self.path.split("?")[0]
                unauthorized = proxy.token is not None and self.headers.get("authorization") != f"Bearer {proxy.token}"
                with proxy.lock:
                    proxy.seen.append({k.lower(): v for k, v in self.headers.items()})
                    refuse = not unauthorized and proxy.failed < proxy.fail_first
                    proxy.failed += refuse
                    proxy.log.append((path, 401 if unauthorized else proxy.status if refuse else 0))
                    index = len(proxy.log) - 1
                    proxy.extracts += path == "/extract"
                    hold = proxy.hold_after is not None and path == "/extract" and proxy.extracts > proxy.hold_after
                if hold:
                    proxy.released.wait(WAIT_S)
                if unauthorized:
                    self._refuse(401, {"WWW-Authenticate": "Bearer"})
                    return
                if refuse:
                    retry = {"Retry-After": proxy.retry_after} if proxy.retry_after is not None else {}
                    self._refuse(proxy.status, {**retry, **proxy.extra_headers})
                    return
                headers = {k: v for k, v in self.headers.items() if k.lower() in proxy.FORWARDED}
                r = proxy.http.request(self.command, proxy.upstream + self.path, content=body, headers=headers)
                with proxy.lock:
                    proxy.log[index] = (path, r.status_code)
                self.send_response(r.status_code)
                for key in proxy.RELAYED:
                    if key in r.headers:
                        self.send_header(key, r.headers[key])
                self.send_header("Content-Length", str(len(r.content)))
                self.end_headers()
                self.wfile.write(r.content)

            do_GET = do_POST = _any

        self._handler = Handler
        self.paused = False
        self._listen(0)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"

    def _listen(self, port: int) -> None:
        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", port), self._handler)
        self.server.daemon_threads = True
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self.thread.start()

    def pause(self) -> None:
        """Stop listening and drop every open connection: new connections are refused until :meth:`resume`."""
        self.paused = True
        self.server.shutdown()
        self.server.server_close()
        with self.lock:
            open_now = list(self.connections)
        for conn in open_now:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)

    def resume(self) -> None:
        """Listen again on the same port."""
        with self.lock:
            self.resumed_at = len(self.log)
        self._listen(self.server.server_address[1])
        self.paused = False

    def pause_for(self, seconds: float) -> threading.Thread:
        """:meth:`pause` now and :meth:`resume` after ``seconds`` (in a thread, returned)."""
        self.pause()
        thread = threading.Timer(seconds, self.resume)
        thread.start()
        return thread

    def after_resume(self) -> list[dict[str, str]]:
        """The headers of the requests that came after the last :meth:`resume`."""
        with self.lock:
            return list(self.seen[self.resumed_at or 0 :])

    def requests(self, path: str | None = None) -> list[tuple[str, int]]:
        with self.lock:
            return [e for e in self.log if path is None or e[0] == path]

    def headers_of(self, path: str | None = None) -> list[dict[str, str]]:
        """The headers of each request (to ``path``), in order."""
        with self.lock:
            return [h for e, h in zip(self.log, self.seen, strict=True) if path is None or e[0] == path]

    def release(self) -> None:
        """Let the held requests go on (see ``hold_after``)."""
        self.released.set()

    def close(self):
        self.release()
        if not self.paused:
            self.server.shutdown()
            self.server.server_close()
        self.http.close()


@pytest.fixture
def make_proxy():
    proxies: list[Proxy] = []

    def make(upstream: str, fail_first: int = 0, retry_after: str | None = "1", **kwargs) -> Proxy:
        p = Proxy(upstream, fail_first, retry_after, **kwargs)
        proxies.append(p)
        return p

    yield make
    for p in proxies:
        p.close()


@pytest.fixture(scope="session")
def cli():
    """Run ``glfeat-client ARGS`` (the installed console script) and return the CompletedProcess."""

    script = Path(sys.executable).with_name("glfeat-client")
    command = [str(script)] if script.is_file() else [sys.executable, "-m", "glfeat_client.cli"]

    def run(*args: str, timeout: float = WAIT_S) -> subprocess.CompletedProcess:
        return subprocess.run(
            [*command, *map(str, args)],
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=ROOT,
        )

    run.command = command
    return run
