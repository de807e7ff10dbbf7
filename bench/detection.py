"""Detection and description of a batch: per image against batched (:func:`glfeat.inference.detect_batch`), one run.

    python bench/detection.py [--device cpu|cuda] [--batch 8] [--seconds 3] [--threads 2] [--data DIR]

The network runs once; what is timed is everything after it (NMS, borders, top-k, sub-pixel refinement,
descriptors, mapping back, features on the host) for a batch of 640x480 images with 5000 keypoints each. Prints
images/s of both ways and batched / per image; the model uses the faster one by default on its device
(:attr:`glfeat.GLFeat.batched_detection`).
"""

from __future__ import annotations

import argparse
import time

import cv2
import torch
from extract_speed import load_image
from shared_paths import add_path_flags

import glfeat
from glfeat import inference as inf


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--threads", type=int, default=2)
    add_path_flags(ap)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    model = glfeat.GLFeat.from_pretrained(device=args.device)
    image = load_image(args.data)
    items = [model.prepare(image) for _ in range(args.batch)]
    precision = model.resolve_precision()
    sync = torch.cuda.synchronize if model.device.type == "cuda" else (lambda: None)
    with torch.inference_mode():
        levels = model._levels(inf.pad_batch([p.tensor for p in items]), precision)
        logits = inf.fast_logits(model, levels)
        probs = torch.stack([torch.sigmoid(m) for m in logits])

    def per_image():
        out = []
        for b, p in enumerate(items):
            kp, sc = inf.detect(logits[b], p.config, probs[b])
            desc = inf.fast_descriptors(model, levels, b, kp)
            out.append(glfeat.Features(kp, sc, desc, p.image_size).to("cpu"))
        return out

    def batched():
        return model._detect_batch(items, levels, logits, probs, torch.device("cpu"))

    rates = {}
    with torch.inference_mode():
        for name, fn in (("per image", per_image), ("batched", batched)):
            for _ in range(2):
                fn()
            sync()
            n, start = 0, time.perf_counter()
            while time.perf_counter() - start < args.seconds or n < 3:
                fn()
                n += 1
            sync()
            rates[name] = n * args.batch / (time.perf_counter() - start)
    print(f"{model.device}, {args.threads} threads, batch {args.batch} x 640x480, 5000 keypoints, {precision} levels")
    for name, r in rates.items():
        print(f"{name:<10} {r:8.1f} images/s (after the network)")
    print(f"batched / per image: {rates['batched'] / rates['per image']:.2f}x")


if __name__ == "__main__":
    main()
