"""How fast a stopping server tells its load balancer: SIGTERM -> first ``/readyz`` 503 on a new connection.

    python bench/drain.py [--runs 3] [--grace 3] [--in-flight 4] [--images 24] [--torch-threads 1]

Each run starts ``python -m glfeat_service`` on a free loopback port (random weights allowed, one torch thread, two
images per network call), puts ``--in-flight`` slow ``/extract/batch`` requests of ``--images`` 640 x 480 images in
flight, sends SIGTERM, and asks ``/readyz`` on a new connection each time until it answers 503. Printed per run: the
time to that 503 (from the signal to the answer's status line), the time of a ``/readyz`` 200 under the same
load just before the signal, when the port refused new connections, whether every
in-flight request got 200, the exit status and whether the output holds a traceback.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import httpx
import numpy as np
from local_service import free_port

from glfeat_contract import wire

ROOT = Path(__file__).resolve().parents[1]


def png(seed: int) -> bytes:
    image = np.random.default_rng(seed).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    image = cv2.GaussianBlur(image, (0, 0), 3)
    return cv2.imencode(".png", image)[1].tobytes()


def readyz_status(port: int) -> int:
    """``GET /readyz`` on a new connection, by hand (an httpx client costs more than the answer); its status."""
    with socket.create_connection(("127.0.0.1", port), timeout=10.0) as s:
        s.sendall(b"GET /readyz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        head = b""
        while b"\r\n" not in head:
            chunk = s.recv(4096)
            if not chunk:
                break
            head += chunk
    return int(head.split(b" ", 2)[1])


def wait_ready(url: str, proc: subprocess.Popen, timeout_s: float = 120.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise SystemExit(f"server exited with {proc.returncode}")
        try:
            if httpx.get(url + "/readyz", timeout=2.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.05)
    raise SystemExit("server not ready in time")


def one_run(args, body: bytes, log: Path) -> dict:
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    cmd = [
        sys.executable, "-m", "glfeat_service", "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning",
        "--allow-random-weights", "--torch-threads", str(args.torch_threads), "--inference-workers", "1",
        "--max-batch-size", "2", "--shutdown-grace-s", str(args.grace),
        "--max-queue", str(max(64, args.in_flight * args.images)),
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        wait_ready(url, proc)
        with ThreadPoolExecutor(args.in_flight) as pool:
            post = {"content": body, "headers": {"content-type": wire.MSGPACK}, "timeout": 300.0}
            pending = [pool.submit(httpx.post, url + "/extract/batch", **post) for _ in range(args.in_flight)]
            while httpx.get(url + "/readyz", timeout=10.0).status_code == 200 and not any(p.done() for p in pending):
                text = httpx.get(url + "/metrics", timeout=10.0).text
                line = next(x for x in text.splitlines() if x.startswith("glfeat_images_in_flight "))
                if float(line.split()[1]) >= args.in_flight:
                    break
                time.sleep(0.01)
            loaded = []  # a /readyz under the same load, before the signal
            for _ in range(5):
                start = time.monotonic()
                assert readyz_status(port) == 200
                loaded.append(time.monotonic() - start)
            signalled = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            while readyz_status(port) != 503:
                pass
            first_503 = time.monotonic() - signalled
            refused = None
            while refused is None and time.monotonic() - signalled < args.grace + 60:
                try:
                    httpx.get(url + "/healthz", timeout=10.0)
                    time.sleep(0.02)
                except httpx.ConnectError:
                    refused = time.monotonic() - signalled
            in_flight_at_close = sum(not p.done() for p in pending)
            statuses = [p.result().status_code for p in pending]
        code = proc.wait(120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return {
        "first_503_ms": first_503 * 1e3,
        "loaded_readyz_ms": statistics.median(loaded) * 1e3,
        "refused_s": refused,
        "in_flight_at_close": in_flight_at_close,
        "statuses": statuses,
        "exit": code,
        "traceback": "Traceback" in log.read_text(errors="replace"),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--grace", type=float, default=3.0, help="--shutdown-grace-s of the server")
    ap.add_argument("--in-flight", type=int, default=4, help="slow requests in flight at the signal")
    ap.add_argument("--images", type=int, default=24, help="640 x 480 images per slow request")
    ap.add_argument("--torch-threads", type=int, default=1)
    args = ap.parse_args(argv)
    body = wire.encode_images([png(s) for s in range(args.images)])
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            res = one_run(args, body, Path(tmp) / f"server-{i}.log")
            results.append(res)
            print(
                f"run {i}: first /readyz 503 {res['first_503_ms']:.1f} ms after SIGTERM (a /readyz 200 under the "
                f"same load before it: {res['loaded_readyz_ms']:.1f} ms); port refused after "
                f"{res['refused_s']:.2f} s (grace {args.grace:g} s) with {res['in_flight_at_close']} request(s) "
                f"still in flight; in-flight statuses {res['statuses']}; exit {res['exit']}; "
                f"traceback {res['traceback']}",
                flush=True,
            )
    firsts = [r["first_503_ms"] for r in results]
    ok = all(s == 200 for r in results for s in r["statuses"])
    print(
        f"SIGTERM -> first /readyz 503: median {statistics.median(firsts):.1f} ms, max {max(firsts):.1f} ms over "
        f"{len(firsts)} runs; every in-flight request 200: {ok}; exits {[r['exit'] for r in results]}"
    )


if __name__ == "__main__":
    main()
