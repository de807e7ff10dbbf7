"""Extraction speed with the core it runs on shared: quiet, then with one competing busy process, in one run.

    python bench/threads.py [--seconds 4] [--max-keypoints 5000] [--data DIR] [--json out.json]

For each setting a fresh process measures images/s on the 640x480 bench image of

* ``glfeat``: ``GLFeat.extract(image)`` at its defaults (precision ``auto``, ``cpu_threads="auto"``: the faster
  of all the process's threads and one, measured as it runs),
* ``glfeat-intra-op``: the same with ``cpu_threads=None``, every torch thread of the process on each image,
* ``glfeat-one-thread``: the same with ``cpu_threads=1``,
* ``sift``: OpenCV SIFT (5000 features),

with the process set to 2 and to 1 threads (``torch.set_num_threads``, ``cv2.setNumThreads``), optionally under
other OpenMP wait policies (``--policies default PASSIVE``: ``OMP_WAIT_POLICY``, read when the OpenMP runtime
loads). The competing process is one Python busy loop (one core of load). Printed: images/s, contended / quiet
for each setting, GLFeat / SIFT.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from shared_paths import add_path_flags

CHILD = r"""
import sys, time, json
import cv2, torch
sys.path.insert(0, sys.argv[5])
from extract_speed import load_image, rate
import glfeat, glfeat.allocator
from pathlib import Path
method, threads, seconds, k = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
torch.set_num_threads(threads)
cv2.setNumThreads(threads)
image = load_image(Path(sys.argv[6]))
if method.startswith("glfeat"):
    model = glfeat.GLFeat.from_pretrained(device="cpu")
    if method == "glfeat-intra-op":
        model.cpu_threads = None  # every thread of the process on each image
    elif method == "glfeat-one-thread":
        model.cpu_threads = 1
    fn = lambda: model.extract(image, k)
else:  # the same heap settings as the model's process (from_pretrained keeps freed memory on the CPU)
    glfeat.allocator.retain_freed_memory()
    sift = cv2.SIFT_create(nfeatures=k)
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    fn = lambda: sift.detectAndCompute(gray, None)
for _ in range(3):
    fn()
print("READY", flush=True)
sys.stdin.readline()
print(json.dumps({"rate": rate(fn, seconds)}), flush=True)
"""

BUSY = "while True: pass"


def measure(method: str, threads: int, policy: str | None, busy: bool, args) -> float:
    """Images/s of ``method`` in a fresh process; the competitor, if any, runs only while it measures."""
    env = {**os.environ}
    env.pop("OMP_WAIT_POLICY", None)
    if policy:
        env["OMP_WAIT_POLICY"] = policy
    cmd = [sys.executable, "-c", CHILD, method, str(threads), str(args.seconds), str(args.max_keypoints)]
    cmd += [str(Path(__file__).parent), str(args.data)]
    child = subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    competitor = None
    try:
        assert child.stdout.readline().strip() == "READY"  # loaded and warm
        if busy:
            competitor = subprocess.Popen([sys.executable, "-c", BUSY])
            time.sleep(0.5)
        child.stdin.write("go\n")
        child.stdin.flush()
        line = child.stdout.readline()
        child.wait(timeout=60)
        return float(json.loads(line)["rate"])
    finally:
        if competitor is not None:
            competitor.kill()
            competitor.wait()
        if child.poll() is None:
            child.kill()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--max-keypoints", type=int, default=5000)
    ap.add_argument("--policies", nargs="+", default=["default"], help="OMP_WAIT_POLICY values, e.g. default PASSIVE")
    ap.add_argument("--json", type=Path)
    add_path_flags(ap)
    args = ap.parse_args(argv)
    rows = []
    print(f"640x480, up to {args.max_keypoints} keypoints, {os.cpu_count()} CPUs; competitor: one busy process")
    print(f"{'method':<19}{'threads':>8}{'OMP_WAIT_POLICY':>17}{'quiet':>9}{'busy':>9}{'busy/quiet':>12}")
    for threads in (2, 1):
        for policy in args.policies:
            env_policy = None if policy == "default" else policy
            for method in ("glfeat", "glfeat-intra-op", "glfeat-one-thread", "sift"):
                quiet = measure(method, threads, env_policy, False, args)
                busy = measure(method, threads, env_policy, True, args)
                rows.append({"method": method, "threads": threads, "policy": policy, "quiet": quiet, "busy": busy})
                print(f"{method:<19}{threads:>8}{policy:>17}{quiet:>9.2f}{busy:>9.2f}{busy / quiet:>12.2f}")
    print()
    for r in rows:
        if r["method"].startswith("glfeat"):
            s = next(x for x in rows if x["method"] == "sift" and x["threads"] == r["threads"]
                     and x["policy"] == r["policy"])  # fmt: skip
            print(
                f"{r['method']} / sift, {r['threads']} threads, {r['policy']}: quiet {r['quiet'] / s['quiet']:.2f}x, "
                f"busy {r['busy'] / s['busy']:.2f}x"
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
