"""What keeping freed memory in the heap (``glfeat.allocator.retain_freed_memory``) is worth, measured in one run.

    python bench/allocator.py [--threads 1 2] [--workers 2] [--images 60] [--repeats 3] [--precision bfloat16]
                              [--data DIR] [--shared-weights DIR]

Each setting runs in a fresh process, as a service worker starts: load the shipped weights, extract one 640x480 image
repeatedly through the fast path (one image at a time with ``--threads`` torch threads, then ``extract_batch`` with
one image per network call on ``--workers`` worker threads of one torch thread each, the service's CPU mode), report
the median ms per image over 5 rounds and the minor page faults per image; each setting runs in ``--repeats`` fresh
processes taken in turn with the others, and the median process is reported. Three settings: glibc's defaults (the
baseline), the thresholds alone (``retain_freed_memory(arenas=None)``: a heap per thread) and the default
``retain_freed_memory()`` (one heap); the ratios are each setting's time over the default's.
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
mode, threads, workers, images, precision, data, shared_weights = sys.argv[1:8]
threads, workers, images = int(threads), int(workers), int(images)
if mode == "retained":
    assert retain_freed_memory()
elif mode == "thresholds":
    assert retain_freed_memory(arenas=None)
torch.set_num_threads(threads)
model, _ = glfeat_model("cpu", Path(shared_weights))
image = load_image(Path(data))
def extract(count):
    if workers == 1:
        for _ in range(count):
            model.extract(image, precision=precision)
    else:
        model.extract_batch([image] * count, batch_size=1, workers=workers, precision=precision)
extract(3 * workers)
rounds, faults = [], 0
for _ in range(5):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    start = time.perf_counter()
    extract(images // 5)
    rounds.append((time.perf_counter() - start) / (images // 5) * 1e3)
    faults += resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
print(json.dumps({"ms": sorted(rounds)[2], "faults": faults / (5 * (images // 5))}))
"""


def run(mode: str, threads: int, workers: int, images: int, precision: str, paths: list[str]) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, mode, str(threads), str(workers), str(images), precision, *paths],
        capture_output=True, text=True, check=True, cwd=__file__.rsplit("/", 1)[0] or ".",
        env={**os.environ, "GLFEAT_RETAIN_FREED_MEMORY": "0"},
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


MODES = ("default", "thresholds", "retained")


def median_run(repeats: list[dict]) -> dict:
    """The median time of fresh processes of one setting, with the page faults of that process."""
    return sorted(repeats, key=lambda r: r["ms"])[len(repeats) // 2]


def cell(result: dict) -> str:
    return f"{result['ms']:.1f} ({result['faults']:.0f})"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch threads, one image at a time")
    ap.add_argument("--workers", type=int, nargs="*", default=[2], help="worker threads of one torch thread each")
    ap.add_argument("--images", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3, help="fresh processes per setting, in turn (median reported)")
    ap.add_argument("--precision", default="bfloat16")
    add_path_flags(ap)
    args = ap.parse_args(argv)
    paths = [str(args.data), str(args.shared_weights)]
    print(f"640x480, fast path, {args.precision}, fresh process per setting, median of 5 rounds, median of "
          f"{args.repeats} processes per setting taken in turn; ms per image (page faults per image)")  # fmt: skip
    print(f"{'mode':<24}{'glibc defaults':>18}{'thresholds only':>18}{'one heap':>16}{'ratios':>14}")
    runs = [(f"{t} torch thread(s)", t, 1) for t in args.threads]
    runs += [(f"{w} workers x 1 thread", 1, w) for w in args.workers]
    for label, threads, workers in runs:
        got: dict[str, list[dict]] = {m: [] for m in MODES}
        for i in range(args.repeats):  # the settings in turn, their order rotated, so that drift hits all alike
            for m in MODES[i % 3 :] + MODES[: i % 3]:
                got[m].append(run(m, threads, workers, args.images, args.precision, paths))
        d, t, r = (median_run(got[m]) for m in MODES)
        cells = "".join(f"{cell(x):>18}" for x in (d, t)) + f"{cell(r):>16}"
        print(f"{label:<24}{cells}{d['ms'] / r['ms']:>9.2f}{t['ms'] / r['ms']:>5.2f}", flush=True)


if __name__ == "__main__":
    main()
