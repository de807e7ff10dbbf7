"""Load shedding under overload: latency of the 503s and their ``Retry-After``.

Starts a real ``python -m glfeat_service`` (random weights, CPU) on 127.0.0.1, saturates it with ``--concurrency``
concurrent uploads of one ``--size`` JPEG for ``--duration`` seconds (each client sends its next request as soon as
the last one is answered), and prints the count of each status, p50/p99 latency of the 503s and of the 200s, and the
``Retry-After`` values of the 503s.

The load's own latencies include the time its responses wait in the load generator's event loop behind the other
clients' (48 closed-loop clients in one Python process, on the same cores as the server). A separate probe process
measures what one more client sees meanwhile: ``--probe-rate`` requests per second, sent on a schedule whatever the
answers (open loop), each timed from its send to its answer.

The first ``--warmup`` seconds are reported apart. The flooding clients all connect and send at once; every one of
those first requests finds the queue empty when it arrives, reads its whole body and only then finds the places
taken, so its 503 comes after its upload and the others' (the service takes places once a body is complete, so that
slow uploads hold none). From then on the early check refuses before the body. The probe starts after the warm-up;
the access-log figures and the flooding clients' are given for the whole run and for the time after the warm-up.

    .venv/bin/python bench/shedding.py
    .venv/bin/python bench/shedding.py --concurrency 64 --duration 10 --max-queue 8 --size 640x480

Only loopback traffic; the load is bounded by ``--duration`` and ``--concurrency``; the server is stopped at the end.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import multiprocessing
import os
import re
import sys
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from local_service import BEHAVIOUR_ENV, local_service  # noqa: E402


def jpeg(width: int, height: int) -> bytes:
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 256, (height, width, 3), dtype=np.uint8), (5, 5), 0)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


async def load(url: str, body: bytes, concurrency: int, duration: float) -> list[tuple[int, float, str | None, float]]:
    """(status, seconds, Retry-After, send time since the start) of every request of ``concurrency`` closed-loop
    clients over ``duration`` seconds."""
    out: list[tuple[int, float, str | None, float]] = []
    start = time.monotonic()
    end = start + duration
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=60) as client:

        async def worker() -> None:
            while time.monotonic() < end:
                t, sent = time.perf_counter(), time.monotonic() - start
                try:
                    r = await client.post("/extract", content=body, headers={"content-type": "image/jpeg"})
                    out.append((r.status_code, time.perf_counter() - t, r.headers.get("retry-after"), sent))
                except httpx.HTTPError as err:
                    out.append((-1, time.perf_counter() - t, type(err).__name__, sent))

        await asyncio.gather(*(worker() for _ in range(concurrency)))
    return out


async def probe_load(url: str, body: bytes, rate: float, duration: float, delay: float) -> list[tuple[int, float]]:
    """(status, seconds) of ``rate`` requests per second for ``duration`` seconds from ``delay`` seconds on."""
    await asyncio.sleep(delay)
    out: list[tuple[int, float]] = []
    async with httpx.AsyncClient(base_url=url, timeout=60) as client:

        async def one() -> None:
            t = time.perf_counter()
            try:
                r = await client.post("/extract", content=body, headers={"content-type": "image/jpeg"})
                out.append((r.status_code, time.perf_counter() - t))
            except httpx.HTTPError:
                out.append((-1, time.perf_counter() - t))

        tasks = []
        start = time.monotonic()
        for i in range(int(rate * duration)):
            await asyncio.sleep(max(0.0, start + i / rate - time.monotonic()))
            tasks.append(asyncio.create_task(one()))
        await asyncio.gather(*tasks)
    return out


def probe(url: str, body: bytes, rate: float, duration: float, delay: float, results: multiprocessing.Queue) -> None:
    results.put(asyncio.run(probe_load(url, body, rate, duration, delay)))


def access_log(log: str) -> list[tuple[float, int, float]]:
    """(second of the day the line was written, status, milliseconds inside the app) of every ``POST /extract`` line
    of the service's access log, in order."""
    out = []
    pattern = r"^\S+ (\d\d):(\d\d):(\d\d),(\d{3}) .*POST /extract (\d{3}) \S+ ([0-9.]+)ms"
    for m in re.finditer(pattern, log, re.MULTILINE):
        h, mi, sec, milli, status, ms = m.groups()
        out.append((int(h) * 3600 + int(mi) * 60 + int(sec) + int(milli) / 1e3, int(status), float(ms)))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--concurrency", type=int, default=48)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--max-queue", type=int, default=8)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--probe-rate", type=float, default=40.0, help="requests per second of the probe (0: none)")
    ap.add_argument("--warmup", type=float, default=1.0, help="seconds reported apart; the probe starts after them")
    ap.add_argument("--ready-timeout", type=float, default=120.0)
    args = ap.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    env = {**BEHAVIOUR_ENV, "GLFEAT_LOG_LEVEL": "info", "GLFEAT_MAX_QUEUE": str(args.max_queue)}
    with local_service(env=env, ready_timeout=args.ready_timeout) as service:
        url = service.url
        body = jpeg(width, height)
        probe_results: multiprocessing.Queue = multiprocessing.Queue()
        probe_args = (url, body, args.probe_rate, args.duration - args.warmup, args.warmup, probe_results)
        prober = multiprocessing.Process(target=probe, args=probe_args)
        if args.probe_rate > 0:
            prober.start()
        results = asyncio.run(load(url, body, args.concurrency, args.duration))
        probed = probe_results.get(timeout=120) if args.probe_rate > 0 else []
        if args.probe_rate > 0:
            prober.join(30)
        metrics = httpx.get(url + "/metrics", timeout=5).text
    lines = access_log(service.log())
    # the load's start: the earliest arrival (a line is written when its answer is, its time inside the app before)
    server_start = min((at - ms / 1e3 for at, _, ms in lines), default=0.0)
    server_shed = [(at, ms) for at, status, ms in lines if status == 503]
    server_steady = [ms for at, ms in server_shed if at - server_start >= args.warmup]
    statuses = collections.Counter(s for s, _, _, _ in results)
    shed = [t * 1e3 for s, t, _, _ in results if s == 503]
    shed_steady = [t * 1e3 for s, t, _, sent in results if s == 503 and sent >= args.warmup]
    ok = [t * 1e3 for s, t, _, _ in results if s == 200]
    retry = collections.Counter(ra for s, _, ra, _ in results if s == 503)
    print(f"load: {args.concurrency} clients x {args.duration:.0f} s, {width}x{height} JPEG ({len(body)} B), "
          f"max_queue={args.max_queue}, {os.cpu_count()} cores")  # fmt: skip
    print("statuses:", dict(sorted(statuses.items())))
    print(f"503 latency ms: n={len(shed)} p50={percentile(shed, 50):.1f} p99={percentile(shed, 99):.1f} "
          f"max={max(shed, default=float('nan')):.1f}; after the warm-up n={len(shed_steady)} "
          f"p50={percentile(shed_steady, 50):.1f} p99={percentile(shed_steady, 99):.1f}")  # fmt: skip
    inside = [ms for _, ms in server_shed]
    print(f"503 time inside the app (access log) ms: n={len(inside)} p50={percentile(inside, 50):.1f} "
          f"p99={percentile(inside, 99):.1f}; after the warm-up n={len(server_steady)} "
          f"p50={percentile(server_steady, 50):.1f} p99={percentile(server_steady, 99):.1f}")  # fmt: skip
    print(f"200 latency ms: n={len(ok)} p50={percentile(ok, 50):.1f} p99={percentile(ok, 99):.1f}")
    if probed:
        probe_shed = [t * 1e3 for s, t in probed if s == 503]
        probe_ok = [t * 1e3 for s, t in probed if s == 200]
        probe_statuses = dict(sorted(collections.Counter(s for s, _ in probed).items()))
        print(
            f"probe ({args.probe_rate:g}/s, open loop): statuses {probe_statuses}; 503 ms "
            f"p50={percentile(probe_shed, 50):.1f} p99={percentile(probe_shed, 99):.1f} "
            f"max={max(probe_shed, default=float('nan')):.1f}; 200 ms p50={percentile(probe_ok, 50):.1f}"
        )
    print("Retry-After values:", dict(sorted(retry.items(), key=lambda kv: str(kv[0]))))
    for line in metrics.splitlines():
        if line.startswith(("glfeat_drain_images_per_second", "glfeat_inference_seconds_per_pixel",
                            "glfeat_images_in_flight", "glfeat_images_refused_late")):  # fmt: skip
            print("metric:", line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
