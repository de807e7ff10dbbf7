"""Speed of ``glfeat.match.mutual_nn_match`` (mutual nearest neighbours with the two-way ratio test) against the same
matching with ``torch.topk`` for the second-best distances, in the same run, on the same descriptors.

Descriptors are unit vectors: image 1 holds noisy copies of a random subset of image 0 plus unrelated rows, so about
half the rows have a true match (as between two overlapping photographs).

    .venv/bin/python bench/match_speed.py
    .venv/bin/python bench/match_speed.py --keypoints 2000 5000 8000 --threads 1 2 --ratio 0.9
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time

import numpy as np
import torch

from glfeat.match import mutual_nn_match


def descriptors(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    d0 = rng.normal(size=(n, 128)).astype(np.float32)
    d1 = rng.normal(size=(n, 128)).astype(np.float32)
    shared = rng.choice(n, n // 2, replace=False)
    d1[: n // 2] = d0[shared] + 0.3 * rng.normal(size=(n // 2, 128))
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    return torch.from_numpy(d0), torch.from_numpy(d1)


def topk_reference(d0: torch.Tensor, d1: torch.Tensor, ratio: float) -> torch.Tensor:
    """Mutual NN with the ratio test from ``topk(2)`` along both dimensions of the similarity matrix."""
    sim = d0 @ d1.t()
    best, nn01 = sim.max(dim=1)
    ids0 = torch.arange(sim.shape[0])
    keep = best == sim.amax(dim=0)[nn01]

    def dist(s: torch.Tensor) -> torch.Tensor:
        return torch.sqrt(torch.clamp(2.0 - 2.0 * s, min=0.0))

    rows = sim.topk(2, dim=1).values
    cols = sim.topk(2, dim=0).values
    keep &= dist(rows[:, 0]) < ratio * dist(rows[:, 1])
    keep &= (dist(cols[0]) < ratio * dist(cols[1]))[nn01]
    return torch.stack([ids0[keep], nn01[keep]], dim=1)


def seconds(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--keypoints", type=int, nargs="+", default=[2000, 5000])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--ratio", type=float, default=0.9)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    before = torch.get_num_threads()
    print("| keypoints | threads | mutual_nn_match (ms) | top-2 reference (ms) | speed-up | matches |")
    print("|---|---|---|---|---|---|")
    for n in args.keypoints:
        d0, d1 = descriptors(n)
        for threads in args.threads:
            torch.set_num_threads(threads)
            matches, _ = mutual_nn_match(d0, d1, ratio=args.ratio)
            reference = topk_reference(d0, d1, args.ratio)
            assert torch.equal(matches, reference), "the two give different matches"
            ours = seconds(functools.partial(mutual_nn_match, d0, d1, ratio=args.ratio), args.repeats)
            ref = seconds(functools.partial(topk_reference, d0, d1, args.ratio), args.repeats)
            print(f"| {n} | {threads} | {ours * 1e3:.1f} | {ref * 1e3:.1f} | {ref / ours:.2f}x | {len(matches)} |")
    torch.set_num_threads(before)
    return 0


if __name__ == "__main__":
    sys.exit(main())
