"""3,300 fuzzed bodies (2,000 JPEG mutations, 1,000 msgpack and 300 JSON feature sets for /match) against a real
``python -m glfeat_service`` on 127.0.0.1; prints the count per status, the 5xx count and the hangs (requests over
the server's request timeout, or with no answer).

    .venv/bin/python bench/fuzz_bodies.py [--jpeg 2000] [--msgpack 1000] [--json 300] [--seed 0]
"""

from __future__ import annotations

import argparse
import collections
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.service import _mutations as mut  # noqa: E402
from tests.service.conftest import encode, make_image  # noqa: E402
from tests.service.test_uvicorn import free_port  # noqa: E402

TIMEOUT_S = 20.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jpeg", type=int, default=2000)
    parser.add_argument("--msgpack", type=int, default=1000)
    parser.add_argument("--json", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    port = free_port()
    cmd = [sys.executable, "-m", "glfeat_service", "--host", "127.0.0.1", "--port", str(port), "--log-level",
           "error", "--allow-random-weights", "--torch-threads", "1", "--max-delay-ms", "0", "--max-pixels",
           "2000000", "--request-timeout-s", str(TIMEOUT_S)]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    url = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=url, timeout=TIMEOUT_S + 5) as http:
            end = time.monotonic() + 180
            while time.monotonic() < end:
                try:
                    if http.get("/readyz").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                time.sleep(0.2)
            rng = random.Random(args.seed)
            jpeg = encode(make_image(320, 240, seed=3), ".jpg")
            jobs = [("jpeg", "/extract") for _ in range(args.jpeg)]
            jobs += [("msgpack", "/match") for _ in range(args.msgpack)] + [
                ("json", "/match") for _ in range(args.json)
            ]
            counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
            hangs = fives = 0
            start = time.monotonic()
            for kind, path in jobs:
                if kind == "jpeg":
                    body = mut.mutate_image(rng, jpeg)
                    ctype = rng.choice(["image/jpeg"] * 4 + mut.CONTENT_TYPES)
                else:
                    body = mut.match_body(rng, kind)
                    ctype = "application/msgpack" if kind == "msgpack" else "application/json"
                headers = {"content-type": ctype} if ctype else {}
                if rng.random() < 0.3:
                    headers["accept"] = "application/json"
                t = time.monotonic()
                try:
                    status = http.post(path, content=body, headers=headers).status_code
                except httpx.TransportError:
                    status = "no answer"
                if time.monotonic() - t > TIMEOUT_S or status == "no answer":
                    hangs += 1
                if isinstance(status, int) and status >= 500:
                    fives += 1
                counts[kind][status] += 1
            took = time.monotonic() - start
        for kind, c in counts.items():
            print(
                f"{kind:8s} {sum(c.values()):5d} bodies: "
                + ", ".join(f"{k}: {v}" for k, v in sorted(c.items(), key=str))
            )
        print(f"5xx: {fives}  hangs: {hangs}  ({len(jobs)} requests in {took:.0f} s)")
    finally:
        proc.terminate()
        proc.wait(30)


if __name__ == "__main__":
    main()
