"""How fast ``glfeat-client extract`` gets going again after a server outage, and how fast it gives up on none.

1. Starts a real ``python -m glfeat_service`` (random weights, CPU) on 127.0.0.1 and runs ``glfeat-client extract
   -v --no-progress`` on a folder of ``--images`` synthetic JPEGs. Once ``--stop-after`` images are stored, the
   server is killed (SIGKILL), left down for ``--down`` seconds, and started again on the same port. Prints the
   time from the restarted server being ready (its ``/readyz`` first answering 200, polled every 20 ms) to the
   client's next stored image (expected: at most 2 s), and checks that every image was written.
2. Runs the same command against a port where nothing listens and prints how long it took to exit, its status
   and message, and whether an output file was left (expected: exit 3 within 10 s with the default give-up of 8 s,
   no file).

    .venv/bin/python bench/client_outage.py
    .venv/bin/python bench/client_outage.py --down 3 --images 60 --stop-after 10

Only loopback traffic; both servers and the client are stopped at the end.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
from local_service import free_port

ROOT = Path(__file__).resolve().parents[1]


def write_images(folder: Path, n: int) -> None:
    rng = np.random.default_rng(0)
    for i in range(n):
        img = cv2.GaussianBlur(rng.integers(0, 256, (240, 320, 3), dtype=np.uint8), (5, 5), 0)
        cv2.imwrite(str(folder / f"{i:04d}.jpg"), img)


class Server:
    def __init__(self, port: int, log: Path):
        env = {**os.environ, "GLFEAT_ALLOW_RANDOM_WEIGHTS": "1", "GLFEAT_DEVICE": "cpu", "PYTHONPATH": str(ROOT)}
        self.url = f"http://127.0.0.1:{port}"
        self._log = open(log, "ab")  # noqa: SIM115 - closed in stop()
        cmd = [sys.executable, "-m", "glfeat_service", "--host", "127.0.0.1", "--port", str(port)]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT)

    def wait_ready(self, timeout_s: float = 120.0) -> float:
        """time.monotonic() of the first 200 from /readyz."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}")
            try:
                if httpx.get(self.url + "/readyz", timeout=1.0).status_code == 200:
                    return time.monotonic()
            except httpx.TransportError:
                pass
            time.sleep(0.02)
        raise RuntimeError("server not ready in time")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(30)
        self._log.close()


def client_command() -> list[str]:
    script = Path(sys.executable).with_name("glfeat-client")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "glfeat_client.cli"]


def outage(args, tmp: Path) -> int:
    images = tmp / "images"
    images.mkdir()
    write_images(images, args.images)
    port = free_port()
    log = tmp / "server.log"
    server = Server(port, log)
    server.wait_ready()
    cmd = [*client_command(), "extract", str(images), "--out", str(tmp / "f.h5"), "--url", server.url]
    cmd += ["-v", "--no-progress", "--concurrency", "2", "--max-keypoints", "256"]
    client = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    stored: list[float] = []
    lines: list[str] = []
    enough = threading.Event()

    def read() -> None:
        for line in client.stderr:
            lines.append(line.rstrip())
            if line.startswith("wrote "):
                stored.append(time.monotonic())
                if len(stored) >= args.stop_after:
                    enough.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        if not enough.wait(120):
            raise RuntimeError("the client stored too few images: " + "\n".join(lines[-5:]))
        server.proc.kill()  # a crash: gone at once
        server.stop()
        stopped = time.monotonic()
        before = len(stored)
        time.sleep(args.down)
        server = Server(port, log)
        ready = server.wait_ready()
        client.wait(300)
        reader.join(10)
    finally:
        if client.poll() is None:
            client.kill()
        server.stop()
    after = [t for t in stored[before:] if t >= ready]
    print(f"server down {ready - stopped:.2f} s (stopped {args.down:g} s, then restart and warm-up)")
    print(f"images stored before the outage {before}, after {len(stored) - before}, of {args.images}")
    if after:
        gap = after[0] - ready
        print(f"server ready -> next stored image: {gap:.2f} s (expected <= 2 s) {'OK' if gap <= 2.0 else 'SLOW'}")
    else:
        print("no image stored after the server came back")
    print(f"client exit status {client.returncode}; last line: {lines[-1] if lines else ''}")
    print(client.stdout.read().strip())
    return 0 if after and after[0] - ready <= 2.0 and client.returncode == 0 else 1


def unreachable(args, tmp: Path) -> int:
    images = tmp / "images"
    out = tmp / "none" / "f.h5"
    url = f"http://127.0.0.1:{free_port()}"
    cmd = [*client_command(), "extract", str(images), "--out", str(out), "--url", url, "--no-progress"]
    start = time.monotonic()
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    took = time.monotonic() - start
    print(f"no server: exit {r.returncode} after {took:.2f} s (expected <= 10 s) {'OK' if took <= 10.5 else 'SLOW'}")
    for line in r.stderr.strip().splitlines():
        print("  " + line)
    print(f"output file left behind: {out.exists()}")
    return 0 if r.returncode == 3 and took <= 10.5 and not out.exists() else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=200)
    ap.add_argument("--stop-after", type=int, default=8, help="stop the server once this many images are stored")
    ap.add_argument("--down", type=float, default=3.0, help="seconds the server stays stopped")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        status = outage(args, Path(tmp))
        status |= unreachable(args, Path(tmp))
    return status


if __name__ == "__main__":
    sys.exit(main())
