"""How to run a batch on CPU: one batched call over intra-op threads vs worker threads, measured in one run.

    python bench/cpu_workers.py [--images 8] [--repeats 3] [--data DIR] [--shared-weights DIR]

Prints images/s of ``extract_batch`` on 640x480 images for (network batch size, worker threads, torch threads) and
the ratio of each to the plain batched call. The service's CPU default is one image per call, one worker per core.
"""

from __future__ import annotations

import argparse
import time

import torch
from extract_speed import glfeat_model, load_image
from shared_paths import add_path_flags


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    add_path_flags(ap)
    args = ap.parse_args(argv)
    cores = torch.get_num_threads()
    model, source = glfeat_model("cpu", args.shared_weights)
    images = [load_image(args.data)] * args.images
    modes = [(args.images, 1, cores), (1, 1, cores), (args.images, cores, 1), (1, cores, 1)]
    rates = {}
    for batch, workers, threads in modes:
        torch.set_num_threads(threads)
        model.extract_batch(images[:2], batch_size=batch, workers=workers)
        start = time.perf_counter()
        for _ in range(args.repeats):
            model.extract_batch(images, batch_size=batch, workers=workers)
        rates[(batch, workers, threads)] = args.images * args.repeats / (time.perf_counter() - start)
    torch.set_num_threads(cores)
    print(f"{args.images} x 640x480, {cores} cores, GLFeat: {source}")
    print(f"{'images per call':>16}{'workers':>9}{'threads':>9}{'images/s':>10}{'ratio':>8}")
    base = rates[modes[0]]
    for (batch, workers, threads), r in rates.items():
        print(f"{batch:>16}{workers:>9}{threads:>9}{r:>10.2f}{r / base:>8.2f}")


if __name__ == "__main__":
    main()
