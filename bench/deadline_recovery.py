"""Recovery after a deadline: a large image that gets 504, then at once a small one; how soon is it answered 200?

Starts a real ``python -m glfeat_service`` (random weights, CPU, ``--request-timeout-s 1`` unless told otherwise) on
127.0.0.1, then ``--repeats`` times: uploads a ``--large`` JPEG to ``/extract`` (expected 504), and right after its
answer a ``--small`` JPEG; prints the 504's latency and the time from the 504 to the small request's 200.

    .venv/bin/python bench/deadline_recovery.py
    .venv/bin/python bench/deadline_recovery.py --large 4000x3000 --small 320x240 --repeats 3

Only loopback traffic, a few sequential requests; the server is stopped at the end.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from local_service import BEHAVIOUR_ENV, local_service


def jpeg(width: int, height: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (max(height // 8, 1), max(width // 8, 1), 3), dtype=np.uint8)
    img = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)  # texture at several scales
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def size(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.split("x"))
    return w, h


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--large", type=size, default=(4000, 3000))
    ap.add_argument("--small", type=size, default=(320, 240))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--request-timeout-s", type=float, default=1.0)
    ap.add_argument("--ready-timeout", type=float, default=120.0)
    args = ap.parse_args()
    rows = []
    flags = ("--request-timeout-s", str(args.request_timeout_s))
    with local_service(*flags, env=BEHAVIOUR_ENV, ready_timeout=args.ready_timeout) as service:
        large = jpeg(*args.large)
        small = jpeg(*args.small, seed=1)
        headers = {"content-type": "image/jpeg"}
        with httpx.Client(base_url=service.url, timeout=60) as client:
            for i in range(args.repeats):
                t0 = time.perf_counter()
                r_large = client.post("/extract", content=large, headers=headers)
                t1 = time.perf_counter()
                r_small = client.post("/extract", content=small, headers=headers)
                t2 = time.perf_counter()
                rows.append((i, r_large.status_code, t1 - t0, r_small.status_code, t2 - t1))
                time.sleep(0.5)
    print(f"large {args.large[0]}x{args.large[1]} JPEG ({len(large)} B), small {args.small[0]}x{args.small[1]} "
          f"({len(small)} B), request_timeout_s={args.request_timeout_s:g}, {os.cpu_count()} cores")  # fmt: skip
    for i, s_large, lat_large, s_small, lat_small in rows:
        verdict = "ok" if s_large == 504 and s_small == 200 and lat_small < 2.0 else "MISS"
        print(f"run {i}: large -> {s_large} in {lat_large * 1e3:.0f} ms; small -> {s_small} "
              f"{lat_small * 1e3:.0f} ms after it ({verdict}; expected: 200 within 2 s)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
