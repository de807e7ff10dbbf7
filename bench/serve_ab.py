"""Served throughput of two checkouts, or two settings, of the service under the same load, in alternating windows of
one run: the way to tell a few per cent apart on a machine whose speed drifts by more than that between runs.

Both servers (``python -m glfeat_service`` of each checkout, their CPU defaults plus any ``--baseline-env`` /
``--candidate-env`` settings) stay up; ``--rounds`` times each
gets ``--window`` seconds of ``--clients`` loopback clients sending 640x480 JPEGs (the load of
``serve_throughput.py``, from 4 processes). Prints images/s per window and the ratio of the sums.

    git worktree add /tmp/glfeat-base main        # the baseline: any other checkout of this repository
    .venv/bin/python bench/serve_ab.py --baseline /tmp/glfeat-base
    .venv/bin/python bench/serve_ab.py --candidate-env GLFEAT_DECODE_WORKERS=4   # this checkout, two settings

Only loopback traffic; the load is bounded by ``--rounds`` x ``--window`` seconds per server.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from local_service import local_service  # noqa: E402
from serve_throughput import LoadGenerator, jpeg, load_images  # noqa: E402
from shared_paths import add_path_flags  # noqa: E402

from glfeat.data import alike_n_checkpoint  # noqa: E402


def checkout_env(checkout: Path) -> dict[str, str]:
    """``PYTHONPATH`` that puts this checkout's packages before the installed ones."""
    checkout = checkout.resolve()
    return {"PYTHONPATH": f"{checkout / 'service'}:{checkout / 'contract'}:{checkout}"}


def settings_env(pairs: list[str]) -> dict[str, str]:
    """``NAME=VALUE`` arguments as an environment."""
    out = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or not name:
            raise SystemExit(f"expected NAME=VALUE, got {pair!r}")
        out[name] = value
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", type=Path, default=ROOT, help="another checkout of this repository (default: this)")
    ap.add_argument("--baseline-env", action="append", default=[], metavar="NAME=VALUE", help="a setting (repeatable)")
    ap.add_argument("--candidate-env", action="append", default=[], metavar="NAME=VALUE", help="a setting (repeatable)")
    ap.add_argument("--candidate", type=Path, default=ROOT, help="the checkout measured against it (this one)")
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--window", type=float, default=6.0, help="seconds per server per round")
    ap.add_argument("--max-keypoints", type=int, default=5000)
    add_path_flags(ap)
    args = ap.parse_args()
    for checkout in (args.baseline, args.candidate):
        if not (checkout / "service" / "glfeat_service").is_dir():
            raise SystemExit(f"{checkout} is not a checkout of this repository (no service/glfeat_service)")
    settings = {"baseline": settings_env(args.baseline_env), "candidate": settings_env(args.candidate_env)}
    if args.baseline.resolve() == args.candidate.resolve() and settings["baseline"] == settings["candidate"]:
        raise SystemExit("the baseline and the candidate are the same: give another checkout or other settings")
    weights = alike_n_checkpoint(args.shared_weights)
    env = {"GLFEAT_WEIGHTS": str(weights)} if weights.is_file() else {"GLFEAT_ALLOW_RANDOM_WEIGHTS": "1"}
    bodies = [jpeg(image) for image in load_images(args.data, 32)]
    query = f"?max_keypoints={args.max_keypoints}"
    loader = LoadGenerator(4)
    names = ("baseline", "candidate")
    rates: dict[str, list[float]] = {name: [] for name in names}
    with contextlib.ExitStack() as stack:
        stack.enter_context(contextlib.closing(loader))
        urls = {
            name: stack.enter_context(
                local_service(env={**env, **settings[name], **checkout_env(checkout)}, cwd=checkout.resolve())
            ).url
            for name, checkout in zip(names, (args.baseline, args.candidate), strict=True)
        }
        for url in urls.values():  # warm: connections, allocator, speed estimates
            loader.load(url, bodies, args.clients, 2.0, 10_000, query)
        for r in range(args.rounds):
            for name in names if r % 2 == 0 else names[::-1]:
                run = loader.load(urls[name], bodies, args.clients, args.window, 1_000_000, query)
                rates[name].append(len(run["latencies"]) / run["elapsed"])
            print(f"round {r + 1}/{args.rounds}: " + ", ".join(f"{n} {rates[n][-1]:.2f}" for n in names), flush=True)
    for name in names:
        print(f"{name}: {sum(rates[name]) / len(rates[name]):.2f} images/s (mean of {args.rounds} windows)")
    wins = sum(c > b for b, c in zip(rates["baseline"], rates["candidate"], strict=True))
    print(f"candidate / baseline: {sum(rates['candidate']) / sum(rates['baseline']):.3f} "
          f"(candidate faster in {wins} of {args.rounds} windows)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
