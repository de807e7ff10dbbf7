"""How many torch threads a CPU extraction call uses: all of the process's, or one, whichever is measured faster.

The network's convolutions gain from a second intra-op thread on an idle machine (about 1.4x at 640x480 on two
cores), but OpenMP's threads wait for each other at every operator: when another process holds one of the cores,
a two-thread call runs several times slower than a one-thread call. :class:`ThreadChooser` times every call
(seconds per input pixel, a moving average per thread count), runs the faster count, and now and then tries the
other one again (that try replaces its figure), less and less often while the choice holds, so that it follows
the machine's load at a cost of a few percent. ``docs/benchmarks.md#threads`` has the figures.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator

import torch

#: weight of the newest call in each moving average
ALPHA = 0.3
#: the other count takes over when it is this much cheaper (noise alone does not flip the choice)
MARGIN = 0.1
#: calls between tries of the other thread count: from FIRST_PROBE, doubling while the choice holds, at most LAST_PROBE
FIRST_PROBE, LAST_PROBE = 8, 256


class ThreadChooser:
    """Picks ``torch.get_num_threads()`` or 1 for each call from the calls' measured speed; thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cost: dict[int, float] = {}  # threads -> seconds per pixel (moving average)
        self._current: int | None = None  # the count that runs, once both are measured
        self._interval = FIRST_PROBE
        self._since_probe = 0

    def choose(self, most: int) -> int:
        """The thread count of the next call, given the process's ``most``."""
        if most <= 1:
            return 1
        with self._lock:
            for n in (most, 1):
                if n not in self._cost:
                    return n
            current = self._current if self._current in (most, 1) else min((most, 1), key=self._cost.__getitem__)
            self._current = current
            self._since_probe += 1
            if self._since_probe >= self._interval:
                self._since_probe = 0
                return 1 if current == most else most
            return current

    def record(self, threads: int, seconds: float, pixels: int, most: int) -> None:
        """One call's time. A try of the other count replaces that count's figure (it is stale); it takes over
        when it is :data:`MARGIN` cheaper, else the tries space out."""
        if most <= 1 or pixels <= 0 or threads not in (most, 1):
            return
        cost = seconds / pixels
        with self._lock:
            current = self._current if self._current in (most, 1) else None
            if current is not None and threads != current:  # a try of the other count
                self._cost[threads] = cost
                if cost < (1 - MARGIN) * self._cost[current]:
                    self._current, self._interval = threads, FIRST_PROBE
                else:
                    self._interval = min(2 * self._interval, LAST_PROBE)
                return
            old = self._cost.get(threads)
            self._cost[threads] = cost if old is None else (1 - ALPHA) * old + ALPHA * cost
            if current is not None:
                other = 1 if current == most else most
                if self._cost[other] < (1 - MARGIN) * self._cost[current]:  # the running count slowed down
                    self._current, self._interval = other, FIRST_PROBE

    def __getstate__(self) -> dict:  # copies and pickles (the model is deep-copied in training) get a new lock
        with self._lock:
            return {k: v for k, v in self.__dict__.items() if k != "_lock"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    @property
    def costs(self) -> dict[int, float]:
        """Seconds per pixel measured for each thread count so far."""
        with self._lock:
            return dict(self._cost)

    @contextlib.contextmanager
    def scope(self, pixels: int) -> Iterator[int]:
        """Run the block with the chosen thread count in the calling thread (its own afterwards), and time it."""
        most = torch.get_num_threads()
        n = self.choose(most)
        start = time.perf_counter()
        with torch_threads(n):
            yield n
        self.record(n, time.perf_counter() - start, pixels, most)


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch threads in the calling thread, and with its own count afterwards."""
    before = torch.get_num_threads()
    if n == before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
