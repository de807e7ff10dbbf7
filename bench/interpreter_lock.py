"""What a thread running Python beside the inference threads costs them, and what the switch interval changes.

Two in-process workers decode the bench JPEGs and extract them, one torch thread each (the service's CPU inference
threads, ``serve_throughput.py``'s best in-process mode), for ``--window`` s with

* ``alone``: nothing else in the process;
* ``python``: one more thread that runs ``--burst-ms`` of pure Python every ``--period-ms`` (what an event loop
  handling requests does), under each ``--intervals`` switch interval (``sys.setswitchinterval``, microseconds);
* ``lock-free``: the same thread spending the same time in code that gives up the interpreter lock (hashing),

taken in turn for ``--rounds`` rounds. Printed: images/s per mode and each mode / ``alone``. The thread's own share
of the cores is the same in ``python`` and ``lock-free``; what ``python`` loses beyond ``lock-free`` is the
inference threads waiting for the interpreter lock.

    .venv/bin/python bench/interpreter_lock.py
    .venv/bin/python bench/interpreter_lock.py --intervals 5000 100 20 --burst-ms 2.5 --period-ms 17.5
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from serve_throughput import in_process_from_jpeg, jpeg, load_images  # noqa: E402
from shared_paths import add_path_flags  # noqa: E402

import glfeat  # noqa: E402
from glfeat.data import alike_n_checkpoint  # noqa: E402

BLOCK = b"\0" * (1 << 16)


def burst_python(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        sum(range(200))


def burst_lock_free(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        hashlib.sha256(BLOCK).digest()  # hashlib releases the interpreter lock for inputs over 2 KiB


class Neighbour:
    """A thread running ``burst`` for ``burst_s`` every ``period_s`` until closed."""

    def __init__(self, burst, burst_s: float, period_s: float) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(burst, burst_s, period_s), daemon=True)
        self._thread.start()

    def _run(self, burst, burst_s: float, period_s: float) -> None:
        while not self._stop.is_set():
            start = time.perf_counter()
            burst(burst_s)
            self._stop.wait(max(0.0, period_s - (time.perf_counter() - start)))

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--window", type=float, default=8.0, help="seconds per mode per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--intervals", type=float, nargs="+", default=[5000.0, 20.0], help="switch intervals, µs")
    ap.add_argument("--burst-ms", type=float, default=2.5, help="the neighbour's work per period")
    ap.add_argument("--period-ms", type=float, default=17.5)
    ap.add_argument("--workers", type=int, default=2)
    add_path_flags(ap)
    args = ap.parse_args()
    weights = alike_n_checkpoint(args.shared_weights)
    model = glfeat.GLFeat.from_pretrained(weights if weights.is_file() else "default")
    bodies = [jpeg(image) for image in load_images(args.data, 16)]
    before = sys.getswitchinterval()
    # name -> (the neighbour's burst or None, the switch interval in µs or None for the process's own)
    modes: dict[str, tuple] = {"alone": (None, None)}
    modes.update({f"python, {us:g} µs": (burst_python, us) for us in args.intervals})
    modes["lock-free"] = (burst_lock_free, None)
    rates: dict[str, list[float]] = {mode: [] for mode in modes}

    def measure(burst, interval_us: float | None) -> float:
        if interval_us is not None:
            sys.setswitchinterval(interval_us / 1e6)
        neighbour = Neighbour(burst, args.burst_ms / 1e3, args.period_ms / 1e3) if burst is not None else None
        try:
            done, seconds = in_process_from_jpeg(model, bodies, args.window, 1_000_000, args.workers)
        finally:
            if neighbour is not None:
                neighbour.close()
            sys.setswitchinterval(before)
        return done / seconds

    in_process_from_jpeg(model, bodies, 2.0, 1_000_000, args.workers)  # warm: allocator, speed estimates
    for r in range(args.rounds):
        for mode, (burst, interval_us) in modes.items():
            rates[mode].append(measure(burst, interval_us))
        print(f"round {r + 1}/{args.rounds}: " + ", ".join(f"{m} {rates[m][-1]:.2f}" for m in modes), flush=True)
    alone = sum(rates["alone"])
    print(f"neighbour: {args.burst_ms:g} ms every {args.period_ms:g} ms; {args.workers} workers, one torch thread each")
    for mode in modes:
        print(f"{mode:>18}: {sum(rates[mode]) / args.rounds:6.2f} images/s  {sum(rates[mode]) / alone:.3f}x alone")
    return 0


if __name__ == "__main__":
    sys.exit(main())
