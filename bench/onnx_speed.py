"""ONNX Runtime on the CPU against torch float32 and bfloat16, every backend measured in this one run.

    python bench/onnx_speed.py [--threads 2 1] [--images 20] [--rounds 3] [--max-keypoints 5000]
        [--data DIR] [--shared-weights DIR]

For each thread count: the torch backend at ``precision="float32"`` and ``"bfloat16"`` and the onnxruntime backend
(float32, ``CPUExecutionProvider`` with that many intra-op threads), on the 640x480 bench image of
``bench/extract_speed.py``. Two measurements each: the whole extraction (``extract``, up to ``--max-keypoints``
keypoints) and the network alone (the four fusion levels, ``GLFeat._levels``, the part that the backend replaces).
Each round runs every method ``--images`` times, the methods one after the other, so that a change of load on a
shared machine falls on all of them; images/s is the median over ``--rounds`` (with the range). The ratios are
onnxruntime's images/s over each torch precision's. The load average is printed before and after.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import torch
from extract_speed import glfeat_model, load_image
from shared_paths import add_path_flags

from glfeat import inference as inf
from glfeat.allocator import retain_freed_memory
from glfeat.onnx import export_onnx, use_onnxruntime


def images_per_second(fn: Callable[[], object], count: int) -> float:
    start = time.perf_counter()
    for _ in range(count):
        fn()
    return count / (time.perf_counter() - start)


def measure(methods: dict[str, Callable[[], object]], count: int, rounds: int) -> dict[str, list[float]]:
    for fn in methods.values():  # warm-up: kernels, ONNX Runtime's InferenceSession and arena, the fused weights
        for _ in range(3):
            fn()
    rates: dict[str, list[float]] = {name: [] for name in methods}
    for _ in range(rounds):
        for name, fn in methods.items():
            rates[name].append(images_per_second(fn, count))
    return rates


def report(threads: int, extract: dict[str, list[float]], network: dict[str, list[float]]) -> None:
    print(f"\n{threads} thread(s): torch intra-op threads = ONNX Runtime intra-op threads = {threads}")
    print(f"{'method':<22}{'extract images/s':>26}{'network images/s':>26}")
    for name in extract:
        cells = []
        for rates in (extract[name], network[name]):
            cells.append(f"{statistics.median(rates):.2f} ({min(rates):.2f}-{max(rates):.2f})")
        print(f"{name:<22}{cells[0]:>26}{cells[1]:>26}")
    ort = "onnxruntime float32"
    for ref in ("torch float32", "torch bfloat16"):
        e = statistics.median(extract[ort]) / statistics.median(extract[ref])
        n = statistics.median(network[ort]) / statistics.median(network[ref])
        print(f"{ort} / {ref}: {e:.2f}x extract, {n:.2f}x network")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[2, 1], help="thread counts, each measured in turn")
    ap.add_argument("--images", type=int, default=20, help="images per method and round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--max-keypoints", type=int, default=5000)
    add_path_flags(ap)
    args = ap.parse_args(argv)
    retain_freed_memory()  # as the service and bench/extract_speed.py do, for every method alike
    image = load_image(args.data)
    tensor = torch.from_numpy(image).permute(2, 0, 1)
    batch = inf.pad_batch([inf.image_to_tensor(image)])
    k = args.max_keypoints
    model, source = glfeat_model("cpu", args.shared_weights)
    ort_model, _ = glfeat_model("cpu", args.shared_weights)
    print(f"640x480 image, up to {k} keypoints; GLFeat: {source}; {args.rounds} rounds of {args.images} images")
    print(f"load average before: {os.getloadavg()[0]:.2f} (1 min) on {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory() as tmp, torch.inference_mode():
        path = export_onnx(model, Path(tmp) / "glfeat-levels.onnx")
        for threads in args.threads:
            torch.set_num_threads(threads)
            cv2.setNumThreads(threads)
            use_onnxruntime(ort_model, path, threads=threads)
            extract = {
                "torch float32": lambda: model.extract(tensor, k, precision="float32"),
                "torch bfloat16": lambda: model.extract(tensor, k, precision="bfloat16"),
                "onnxruntime float32": lambda: ort_model.extract(tensor, k, precision="float32"),
            }
            network = {
                "torch float32": lambda: model._levels(batch, "float32"),
                "torch bfloat16": lambda: model._levels(batch, "bfloat16"),
                "onnxruntime float32": lambda: ort_model._levels(batch, "float32"),
            }
            report(threads, measure(extract, args.images, args.rounds), measure(network, args.images, args.rounds))
    print(f"\nload average after: {os.getloadavg()[0]:.2f} (1 min)")


if __name__ == "__main__":
    main()
