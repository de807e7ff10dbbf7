"""The HTTP load of the service benches, in one process: ``clients`` threads posting JPEGs back to back to
``/extract``, each reading its whole response.

Each client is one keep-alive HTTP/1.1 connection on a plain socket that sends a prepared request and reads the
response into a reused buffer: about a tenth of the CPU that an HTTP library spends on the 2.6 MB responses, so that
a load generator sharing the machine with the server takes as little from it as it can. Imports only the standard
library, so that a process pool of load generators starts quickly."""

from __future__ import annotations

import itertools
import socket
import threading
import time
from urllib.parse import urlsplit


class Connection:
    """One keep-alive HTTP/1.1 connection to ``url``'s host; :meth:`post` sends a request and reads its whole
    response (``Content-Length`` framing, as the service answers), opening the connection again after a
    ``Connection: close``."""

    def __init__(self, url: str, timeout: float = 120.0) -> None:
        parts = urlsplit(url)
        self.address = (parts.hostname or "127.0.0.1", parts.port or 80)
        self.host = parts.netloc
        self.timeout = timeout
        self.sock: socket.socket | None = None
        self.buffer = bytearray(1 << 22)
        self.pending = b""  # bytes read past the last response's headers

    def _connect(self) -> socket.socket:
        sock = socket.create_connection(self.address, timeout=self.timeout)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.pending = b""
        return sock

    def post(self, path: str, body: bytes, content_type: str) -> tuple[int, int]:
        """POST ``body`` to ``path``; returns (status, response body bytes)."""
        if self.sock is None:
            self.sock = self._connect()
        head = (
            f"POST {path} HTTP/1.1\r\nHost: {self.host}\r\nContent-Type: {content_type}\r\n"
            f"Content-Length: {len(body)}\r\n\r\n"
        ).encode("ascii")
        self.sock.sendall(head + body)
        data = self.pending
        while b"\r\n\r\n" not in data:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("the server closed the connection before answering")
            data += chunk
        header, rest = data.split(b"\r\n\r\n", 1)
        lines = header.decode("latin-1").split("\r\n")
        status = int(lines[0].split(" ", 2)[1])
        fields = {k.strip().lower(): v.strip() for k, v in (line.split(":", 1) for line in lines[1:])}
        length = int(fields.get("content-length", "0"))
        if length > len(self.buffer):
            self.buffer = bytearray(length)
        view = memoryview(self.buffer)
        got = min(len(rest), length)
        view[:got] = rest[:got]
        self.pending = rest[got:]
        while got < length:
            n = self.sock.recv_into(view[got:length])
            if not n:
                raise ConnectionError("the server closed the connection in the middle of a response")
            got += n
        if fields.get("connection", "").lower() == "close":
            self.close()
        return status, length

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


def ready(_: int = 0) -> bool:
    """A no-op for a process pool to run once in each process before the timed windows."""
    return True


def load(
    url: str, bodies: list[bytes], clients: int, duration: float, max_requests: int, query: str = "", offset: int = 0
) -> dict:
    """``clients`` threads posting ``bodies`` (from ``offset`` on, in turn) for ``duration`` s or ``max_requests``
    requests: latencies (s) of the 200s, the other statuses, elapsed and this process's CPU seconds."""
    latencies: list[float] = []
    errors: list[int] = []
    lock = threading.Lock()
    counter = itertools.count()
    path = "/extract" + query

    def client(index: int) -> None:
        http = Connection(url)
        try:
            http.post(path, bodies[0], "image/jpeg")  # the connection open first
            connected.wait()
            started.wait()
            while time.perf_counter() < stop_at:
                n = next(counter)
                if n >= max_requests:
                    return
                t = time.perf_counter()
                status, _ = http.post(path, bodies[(n + index + offset) % len(bodies)], "image/jpeg")
                with lock:
                    if status == 200:
                        latencies.append(time.perf_counter() - t)
                    else:
                        errors.append(status)
        finally:
            http.close()

    connected, started = threading.Barrier(clients + 1, timeout=300), threading.Event()
    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    connected.wait()  # every client's first request answered
    cpu, start = time.process_time(), time.perf_counter()
    stop_at = start + duration
    started.set()
    for t in threads:
        t.join(duration + 300)
    return {
        "latencies": latencies,
        "errors": errors,
        "elapsed": time.perf_counter() - start,
        "cpu_s": time.process_time() - cpu,
    }
