"""Slow request bodies next to normal traffic: are the trickling connections closed in time, and is the rest served?

Starts a real ``python -m glfeat_service`` (random weights, CPU) on 127.0.0.1, opens ``--slow`` connections that each
declare a ~100 KB body to ``/extract`` and send it at ``--rate`` bytes/s, and meanwhile sends bounded normal traffic
(``--threads`` threads x ``--requests`` uploads of a 640x480 JPEG). Prints the share of normal requests answered 200
and, for the slow connections, how many the server closed, with which status, and the longest time from connect to
close next to the configured bound (``body_timeout_s``, and the rate bound's grace when ``min_body_rate`` > 0).

    .venv/bin/python bench/slow_bodies.py
    .venv/bin/python bench/slow_bodies.py -- --body-timeout-s 5
    .venv/bin/python bench/slow_bodies.py -- --body-timeout-s 5 --min-body-rate 0

Arguments after ``--`` go to the server. Only loopback traffic; every slow connection gives up after ``--limit-s``;
the server is stopped at the end.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import os
import select
import socket
import sys
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from local_service import BEHAVIOUR_ENV, local_service  # noqa: E402

PHOTOS = ROOT.parent / "shared" / "data" / "photos"
BODY_BYTES = 100_000
GRACE_S = 2.0  # the rate bound's grace (BodyTimeMiddleware's default)


def photo_jpeg(width: int = 640, height: int = 480) -> tuple[bytes, str]:
    """A real photo resized to ``width`` x ``height`` when one is available, else a synthetic image."""
    for path in sorted(PHOTOS.rglob("*.jpg"))[:1]:
        img = cv2.imread(str(path))
        if img is not None:
            img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
            source = str(path.relative_to(PHOTOS))
            break
    else:
        rng = np.random.default_rng(0)
        img = cv2.GaussianBlur(rng.integers(0, 256, (height, width, 3), dtype=np.uint8), (5, 5), 0)
        source = "synthetic"
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes(), source


def slow_upload(port: int, rate: float, limit_s: float, out: list, index: int) -> None:
    """Declare a BODY_BYTES body and send it at ``rate`` bytes/s; record (status, seconds until the server closed,
    whether the server closed it)."""
    start = time.monotonic()
    head = (
        f"POST /extract HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\nContent-Length: {BODY_BYTES}\r\n\r\n"
    ).encode()
    received = b""
    closed = False
    sent = 0
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            s.sendall(head)
            while time.monotonic() - start < limit_s:
                readable, _, _ = select.select([s], [], [], 0.1)
                if readable:
                    try:
                        chunk = s.recv(65536)
                    except ConnectionResetError:
                        closed = True
                        break
                    if not chunk:
                        closed = True
                        break
                    received += chunk
                    continue
                due = min(BODY_BYTES, int((time.monotonic() - start) * rate))
                if due > sent:
                    with contextlib.suppress(OSError):
                        s.sendall(b"\x00" * (due - sent))
                    sent = due
    except OSError as err:
        out[index] = (f"error {type(err).__name__}", time.monotonic() - start, False)
        return
    first = received.split(b"\r\n", 1)[0].decode("latin-1")
    status = first.split()[1] if first.startswith("HTTP/1.1 ") else ("no answer" if not received else "garbled")
    out[index] = (status, time.monotonic() - start, closed)


def normal_traffic(url: str, body: bytes, requests: int, out: list) -> None:
    with httpx.Client(base_url=url, timeout=60) as client:
        for _ in range(requests):
            t = time.perf_counter()
            try:
                r = client.post("/extract", content=body, headers={"content-type": "image/jpeg"})
                out.append((r.status_code, time.perf_counter() - t))
            except httpx.HTTPError as err:
                out.append((type(err).__name__, time.perf_counter() - t))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--slow", type=int, default=64, help="slow connections")
    ap.add_argument("--rate", type=float, default=10.0, help="bytes/s of each slow body")
    ap.add_argument("--threads", type=int, default=8)
    ap.add_argument("--requests", type=int, default=10, help="normal requests per thread")
    ap.add_argument("--limit-s", type=float, default=60.0, help="a slow connection gives up after this long")
    ap.add_argument("--ready-timeout", type=float, default=120.0)
    ap.add_argument("server_args", nargs="*", help="flags for the server, after --")
    args = ap.parse_args()
    srv = build_server_parser().parse_known_args(args.server_args)[0]
    with local_service(*args.server_args, env=BEHAVIOUR_ENV, ready_timeout=args.ready_timeout) as service:
        port, url = service.port, service.url
        body, source = photo_jpeg()
        slow: list = [None] * args.slow
        normal: list = []
        threads = [
            threading.Thread(target=slow_upload, args=(port, args.rate, args.limit_s, slow, i))
            for i in range(args.slow)
        ]
        for t in threads:
            t.start()
        time.sleep(0.5)  # the slow connections are open before the normal traffic starts
        started = time.monotonic()
        workers = [
            threading.Thread(target=normal_traffic, args=(url, body, args.requests, normal))
            for _ in range(args.threads)
        ]
        for t in workers:
            t.start()
        for t in workers:
            t.join()
        normal_s = time.monotonic() - started
        for t in threads:
            t.join()
    bound = srv.body_timeout_s if srv.min_body_rate <= 0 else min(srv.body_timeout_s, GRACE_S)
    ok = sum(1 for s, _ in normal if s == 200)
    lat = sorted(t * 1e3 for s, t in normal if s == 200)
    print(f"server: {' '.join(args.server_args) or '(defaults)'}; body_timeout_s={srv.body_timeout_s:g} "
          f"min_body_rate={srv.min_body_rate:g} -> expected close after {bound:g} s; "
          f"{os.cpu_count()} cores")  # fmt: skip
    print(f"normal: {args.threads} threads x {args.requests} /extract of a 640x480 JPEG ({source}, {len(body)} B) "
          f"in {normal_s:.1f} s: {ok}/{len(normal)} = {100 * ok / max(len(normal), 1):.1f}% 200; "
          f"statuses {dict(collections.Counter(s for s, _ in normal))}; "
          f"p50 {np.percentile(lat, 50) if lat else float('nan'):.0f} ms p99 "
          f"{np.percentile(lat, 99) if lat else float('nan'):.0f} ms")  # fmt: skip
    closed = [r for r in slow if r and r[2]]
    times = [t for _, t, _ in closed]
    slow_statuses = dict(collections.Counter(r[0] for r in slow if r))
    print(f"slow: {args.slow} connections at {args.rate:g} B/s (declared {BODY_BYTES} B): "
          f"{len(closed)} closed by the server, statuses {slow_statuses}")  # fmt: skip
    if times:
        print(f"slow: connect-to-close s: min {min(times):.2f} median {np.median(times):.2f} max {max(times):.2f} "
              f"(bound {bound:g} s; body_timeout_s {srv.body_timeout_s:g})")  # fmt: skip
    return 0


def build_server_parser() -> argparse.ArgumentParser:
    """The two server flags this bench reports on, with the service's defaults."""
    sys.path.insert(0, str(ROOT / "service"))
    from glfeat_service.settings import Settings

    p = argparse.ArgumentParser(add_help=False)
    fields = Settings.model_fields
    p.add_argument("--body-timeout-s", type=float, default=fields["body_timeout_s"].default)
    p.add_argument("--min-body-rate", type=float, default=fields["min_body_rate"].default)
    return p


if __name__ == "__main__":
    sys.exit(main())
