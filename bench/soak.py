"""Soak: many concurrent clients against one real service process, every answer checked.

A ``python -m glfeat_service`` on a free loopback port (shipped weights, CPU defaults) gets ``--clients`` threads
sending ``--extract`` ``/extract`` requests (real photos of ``--data``, 640x480 JPEGs, several distinct images) and
``--match`` ``/match`` requests with two feature sets, mixed. Printed (and written as JSON with ``--json``):

* statuses: every status seen, with counts (only 200 and 503 are expected under overload);
* wrong results: a 200 ``/extract`` whose features differ from that image's reference (its first answer, checked
  bit for bit: batching must not change results), a ``/match`` whose matches differ from its reference;
* the server's RSS (its process and its inference processes) after the warm-up (one sequential round for the
  references, then ``--warmup`` requests with the soak's own mix and concurrency, so that the allocator has reached
  its working set) and after the soak, and their ratio: growth over the soak is what a leak would show;
* throughput and latency percentiles of the 200s.

    .venv/bin/python bench/soak.py                                  # 64 clients, 2000 /extract + 300 /match
    .venv/bin/python bench/soak.py --clients 16 --extract 200 --match 30 --json soak.json

Every loop is bounded by the request counts and ``--max-seconds``; only loopback traffic.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from local_service import with_children  # noqa: E402
from shared_paths import add_path_flags  # noqa: E402

from glfeat_contract import wire  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_kib(pid: int) -> int:
    """Resident KiB of process ``pid`` and its child processes (the service's inference processes)."""
    total = 0
    for p in with_children(pid):
        with contextlib.suppress(FileNotFoundError):
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
    return total


def photos(data: Path, count: int) -> list[bytes]:
    files = sorted((data / "photos").rglob("*.jpg"))[:count]
    if len(files) < count:
        raise SystemExit(f"need {count} photos under {data / 'photos'}, found {len(files)}")
    out = []
    for f in files:
        bgr = cv2.resize(cv2.imread(str(f), cv2.IMREAD_COLOR), (640, 480), interpolation=cv2.INTER_AREA)
        out.append(cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())
    return out


class Soak:
    def __init__(self, url: str, images: list[bytes], max_keypoints: int):
        self.url = url
        self.images = images
        self.query = {"max_keypoints": str(max_keypoints)}
        self.reference: dict[int, wire.ExtractResult] = {}
        self.match_reference: dict[tuple[int, int], np.ndarray] = {}
        self.statuses: Counter = Counter()
        self.wrong: list[str] = []
        self.latency_ok: list[float] = []
        self.lock = threading.Lock()
        self.local = threading.local()

    def client(self) -> httpx.Client:
        if not hasattr(self.local, "client"):
            self.local.client = httpx.Client(base_url=self.url, timeout=120.0)
        return self.local.client

    def extract(self, i: int) -> wire.ExtractResult | None:
        start = time.monotonic()
        r = self.client().post(
            "/extract", content=self.images[i], params=self.query, headers={"Content-Type": "image/jpeg"}
        )
        with self.lock:
            self.statuses[f"extract {r.status_code}"] += 1
        if r.status_code != 200:
            return None
        result = wire.decode_extract(r.content)
        with self.lock:
            self.latency_ok.append(time.monotonic() - start)
            ref = self.reference.setdefault(i, result)
        if not (
            np.array_equal(ref.keypoints, result.keypoints) and np.array_equal(ref.descriptors, result.descriptors)
        ):
            with self.lock:
                self.wrong.append(f"/extract image {i}: features differ from its reference")
        return result

    def match(self, i: int, j: int) -> None:
        f0, f1 = self.reference[i], self.reference[j]
        body = wire.encode_match_request(f0, f1)
        r = self.client().post("/match", content=body, headers={"Content-Type": wire.MSGPACK})
        with self.lock:
            self.statuses[f"match {r.status_code}"] += 1
        if r.status_code != 200:
            return
        matches = wire.decode_match(r.content).matches
        with self.lock:
            ref = self.match_reference.setdefault((i, j), matches)
        if not np.array_equal(ref, matches):
            with self.lock:
                self.wrong.append(f"/match {i}-{j}: matches differ from the reference")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_path_flags(ap)
    ap.add_argument("--clients", type=int, default=64)
    ap.add_argument("--extract", type=int, default=2000, help="/extract requests")
    ap.add_argument("--match", type=int, default=300, help="/match requests (two feature sets each)")
    ap.add_argument("--images", type=int, default=8, help="distinct photos")
    ap.add_argument("--warmup", type=int, default=200, help="requests of the same mix before the RSS baseline")
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--max-seconds", type=float, default=900.0)
    ap.add_argument("--json", type=Path)
    ap.add_argument("server_flags", nargs="*", help="flags for the service after --, e.g. -- --max-queue 32")
    args = ap.parse_args()

    images = photos(args.data, args.images)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("GLFEAT_")}
    log = open(Path(os.environ.get("TMPDIR", "/tmp")) / f"glfeat-soak-{port}.log", "wb")  # noqa: SIM115
    cmd = [sys.executable, "-m", "glfeat_service", "--host", "127.0.0.1", "--port", str(port), "--log-level",
           "warning", *args.server_flags]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=log)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            try:
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.3)
        else:
            raise SystemExit("the service did not become ready")
        soak = Soak(url, images, args.max_keypoints)
        for i in range(len(images)):  # warm-up round: one reference per image, sequentially
            if soak.extract(i) is None:
                raise SystemExit("warm-up /extract failed")
        pairs = [(i, j) for i in range(len(images)) for j in range(i + 1, len(images))]
        for i, j in pairs[:4]:
            soak.match(i, j)
        rng = np.random.default_rng(0)

        def mix(extracts: int, matches: int) -> list:
            jobs = [("extract", k % len(images)) for k in range(extracts)]
            jobs += [("match", pairs[k % len(pairs)]) for k in range(matches)]
            return [jobs[k] for k in rng.permutation(len(jobs))]

        stop_at = time.monotonic() + args.max_seconds

        def run(job):
            if time.monotonic() > stop_at:
                return
            kind, arg = job
            try:
                soak.extract(arg) if kind == "extract" else soak.match(*arg)
            except httpx.HTTPError as exc:
                with soak.lock:
                    soak.statuses[f"{kind} {type(exc).__name__}"] += 1

        share = args.match / max(args.extract + args.match, 1)
        with ThreadPoolExecutor(args.clients) as pool:
            list(pool.map(run, mix(args.warmup - int(args.warmup * share), int(args.warmup * share))))
            rss_warm = rss_kib(proc.pid)
            soak.statuses.clear()
            soak.latency_ok.clear()
            start = time.monotonic()
            list(pool.map(run, mix(args.extract, args.match)))
        wall = time.monotonic() - start
        rss_after = rss_kib(proc.pid)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()

    ok = sorted(soak.latency_ok)
    unexpected = {k: v for k, v in soak.statuses.items() if not k.endswith((" 200", " 503"))}
    report = {
        "clients": args.clients,
        "requests": {"warmup": args.warmup, "extract": args.extract, "match": args.match},
        "statuses": dict(sorted(soak.statuses.items())),
        "unexpected_statuses": unexpected,
        "wrong_results": len(soak.wrong),
        "wrong_examples": soak.wrong[:5],
        "rss_after_warmup_mib": round(rss_warm / 1024, 1),
        "rss_after_soak_mib": round(rss_after / 1024, 1),
        "rss_ratio": round(rss_after / rss_warm, 3),
        "wall_s": round(wall, 1),
        "extract_200_per_s": round(soak.statuses.get("extract 200", 0) / wall, 2),
        "extract_200_latency_ms": {
            q: round(1e3 * ok[min(len(ok) - 1, int(len(ok) * p))], 1) for q, p in (("p50", 0.5), ("p99", 0.99))
        }
        if ok
        else {},
    }
    print(json.dumps(report, indent=2))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return 1 if unexpected or soak.wrong else 0


if __name__ == "__main__":
    sys.exit(main())
