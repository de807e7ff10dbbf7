"""What keeping freed memory in the heap (``glfeat.allocator.retain_freed_memory``) is worth, measured in one run.

    python bench/allocator.py [--threads 1 2] [--images 60] [--precision bfloat16] [--data DIR] [--shared-weights DIR]

Each setting runs in a fresh process, as a service worker starts: load the shipped weights, extract one 640x480 image
repeatedly through the fast path, report the median ms per image over 5 rounds and the minor page faults per image.
The baseline is glibc's default malloc in the same run; the ratio is default / retained time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from shared_paths import add_path_flags

CHILD = """
import json, resource, sys, time
from pathlib import Path
import torch
from extract_speed import glfeat_model, load_image
from glfeat.allocator import retain_freed_memory
mode, threads, images, precision, data, shared_weights = sys.argv[1:7]
threads, images = int(threads), int(images)
if mode == "retained":
    assert retain_freed_memory()
torch.set_num_threads(threads)
model, _ = glfeat_model("cpu", Path(shared_weights))
image = load_image(Path(data))
for _ in range(3):
    model.extract(image, precision=precision)
rounds, faults = [], 0
for _ in range(5):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    start = time.perf_counter()
    for _ in range(images // 5):
        model.extract(image, precision=precision)
    rounds.append((time.perf_counter() - start) / (images // 5) * 1e3)
    faults += resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
print(json.dumps({"ms": sorted(rounds)[2], "faults": faults / (5 * (images // 5))}))
"""


def run(mode: str, threads: int, images: int, precision: str, paths: list[str]) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, mode, str(threads), str(images), precision, *paths],
        capture_output=True, text=True, check=True, cwd=__file__.rsplit("/", 1)[0] or ".",
        env={**os.environ, "GLFEAT_RETAIN_FREED_MEMORY": "0"},
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--images", type=int, default=60)
    ap.add_argument("--precision", default="bfloat16")
    add_path_flags(ap)
    args = ap.parse_args(argv)
    paths = [str(args.data), str(args.shared_weights)]
    print(f"640x480, fast path, {args.precision}, fresh process per setting, median of 5 rounds")
    print(f"{'threads':>7}{'default ms':>12}{'faults/img':>12}{'retained ms':>13}{'faults/img':>12}{'ratio':>8}")
    for t in args.threads:
        d = run("default", t, args.images, args.precision, paths)
        r = run("retained", t, args.images, args.precision, paths)
        ratio = d["ms"] / r["ms"]
        print(f"{t:>7}{d['ms']:>12.1f}{d['faults']:>12.0f}{r['ms']:>13.1f}{r['faults']:>12.0f}{ratio:>8.2f}")


if __name__ == "__main__":
    main()
