"""The HTTP load of the service benches, in one process: ``clients`` threads posting JPEGs back to back to
``/extract``, each reading its whole response. Imports only httpx, so that a process pool of load generators starts
quickly."""

from __future__ import annotations

import itertools
import threading
import time

import httpx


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
    headers = {"content-type": "image/jpeg"}

    def client(index: int) -> None:
        with httpx.Client(base_url=url, timeout=120) as http:
            http.post("/extract" + query, content=bodies[0], headers=headers)  # the connection open first
            connected.wait()
            started.wait()
            while time.perf_counter() < stop_at:
                n = next(counter)
                if n >= max_requests:
                    return
                t = time.perf_counter()
                r = http.post("/extract" + query, content=bodies[(n + index + offset) % len(bodies)], headers=headers)
                _ = r.content
                with lock:
                    if r.status_code == 200:
                        latencies.append(time.perf_counter() - t)
                    else:
                        errors.append(r.status_code)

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
