"""The dynamic batcher: an asyncio front, one inference thread, a bounded queue and one future per image.

Lifecycle of one image (each step a small function): the request handler reads the whole body, then
:meth:`Batcher.admit` s its images (503 when the service already holds ``max_queue`` images; a slow upload holds no
place), decodes and pre-processes them in the worker pool, and :meth:`Batcher.submit` s each prepared payload,
awaiting its future until the request deadline (504 after). The inference thread blocks for the first job, then waits
at most ``max_delay`` for more, up to ``max_batch_size`` jobs and ``max_batch_pixels``; it groups the gathered jobs by
``key`` (jobs of one key can share a network call), runs each group and resolves every job's future with its own
result; when ``run_batch`` yields its results one by one (on CPU every network call is one image), each job is
answered as soon as its result exists instead of after the group's last.

Deadlines (work nobody waits for must not run, a running network call cannot be interrupted):

- a job whose request gave up (deadline passed, client gone: its future is done or cancelled) is taken out of the
  queue at once, and the inference thread skips any job that is dead or past its deadline when it forms a batch and
  again just before the network call, so dead jobs neither run nor take queue places;
- the speed of the device is measured: an exponential moving average of seconds per network-input pixel, updated
  after every network call (a sample above four times the average counts as four times the average). A job whose
  estimated run time exceeds the time left to its deadline is answered 504 at once on :meth:`submit`, and is not
  started if that holds when its batch is formed. The estimate is its pixels times the lower of the average and the
  fastest of the last :data:`RECENT` calls, and refusals start only from the second measurement: a refusal must be
  certain, so one stalled call (or a slow first call) never refuses work that would have finished.

Shedding: :meth:`admit` decides at once, under a lock that guards only a counter. ``Retry-After`` is the time to
work through the images in flight at the measured drain rate (images answered by the network per second over the
last ``drain_window_s``), in whole seconds, at least 1.

Failure handling (one bad request must not fail the whole batch, a known failure of batching servers): payloads are
validated before they are queued; when a group raises anyway, each of its jobs is run alone so that only the bad one
fails; the loop catches everything per iteration and keeps running; every wait has a timeout. Places are taken by
context managers, so every way out of a request (answer, error, timeout, cancellation) gives them back.

The batcher knows nothing about torch: ``run_batch(payloads) -> results`` does the work (``glfeat_service.pipeline``).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Hashable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger("glfeat.service.batcher")

#: How often the idle inference thread wakes up to check for shutdown.
POLL_S = 0.1
#: Weight of the newest sample in the moving average of seconds per pixel.
SPEED_ALPHA = 0.2
#: A sample counts at most this many times the current average (one stall must not refuse good work for long).
SPEED_CLIP = 4.0
#: Network calls whose fastest speed bounds the estimate used to refuse a job.
RECENT = 8
#: Longest ``Retry-After`` (seconds).
MAX_RETRY_AFTER_S = 120


class Overloaded(Exception):
    """The service holds ``max_queue`` images already (answer 503 with ``Retry-After``)."""

    def __init__(self, detail: str, retry_after_s: int) -> None:
        super().__init__(detail)
        self.retry_after_s = retry_after_s


class NotRunning(Exception):
    """The batcher is not started yet or is shutting down (answer 503)."""


class DeadlineExceeded(Exception):
    """The request's deadline passed, or would pass, before its result is ready (answer 504)."""


@dataclass(frozen=True)
class Done:
    """A job's result and how it got there.

    Attributes:
        value: what ``run_batch`` returned for this payload.
        queue_s: seconds from :meth:`Batcher.submit` to the start of its network call.
        inference_s: seconds from the start of its group's run to its result (the whole group's when ``run_batch``
            returns a list).
        batch_size: number of jobs in that call.
    """

    value: Any
    queue_s: float
    inference_s: float
    batch_size: int


@dataclass(eq=False)
class _Job:
    payload: Any
    key: Hashable
    pixels: int
    deadline: float
    future: asyncio.Future
    loop: asyncio.AbstractEventLoop
    enqueued: float = field(default_factory=time.monotonic)
    abandoned: bool = False  # set on the event loop when the request stopped waiting


def _settle(future: asyncio.Future, value: Any, error: BaseException | None) -> None:
    # runs on the event loop; the request may have timed out (future cancelled) meanwhile
    if future.done():
        return
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(value)


class Slots:
    """A counter of places with a limit: :meth:`take` is a context manager that raises :class:`Overloaded` at once
    when the places are taken, and gives its places back on every way out.

    Args:
        limit: most places held at once.
        what: the name of a place in the 503's message (``images``, ``feature-set matches``).
        retry_after_s: ``Retry-After`` of a refusal, given the places held.
    """

    def __init__(self, limit: int, what: str, retry_after_s: Callable[[int], int] = lambda _: 1) -> None:
        if limit < 1:
            raise ValueError("limit must be >= 1")
        self.limit = limit
        self.what = what
        self.held = 0
        self._retry_after_s = retry_after_s
        self._lock = threading.Lock()

    def full(self, count: int = 1) -> bool:
        """Whether ``count`` more places would exceed the limit now (no place is taken)."""
        return self.held + count > self.limit

    def refusal(self, count: int = 1) -> Overloaded:
        return Overloaded(
            f"server busy: {self.held} {self.what} in flight, limit {self.limit}", self._retry_after_s(self.held)
        )

    @contextlib.contextmanager
    def take(self, count: int = 1) -> Iterator[None]:
        with self._lock:
            if self.held + count > self.limit:
                raise self.refusal(count)
            self.held += count
        try:
            yield
        finally:
            with self._lock:
                self.held -= count


class Batcher:
    """Gathers concurrent jobs into batches for ``run_batch`` on one inference thread.

    Args:
        run_batch: called on the inference thread with a list of payloads of one key; returns one result per payload
            (an ``Exception`` instance in the list fails that job alone), as a list or as an iterator that yields
            them in order (each job is then answered as soon as its result comes).
        max_batch_size: most jobs gathered into one batch.
        max_delay_s: longest wait for more jobs after the first one arrived (Triton's max queue delay).
        max_batch_pixels: most ``pixels`` in one batch; the job that would exceed it starts the next batch.
        max_queue: most images admitted at once (pre-processing, queued or running).
        on_batch: called on the inference thread after each group with ``(size, inference_s, queue_waits_s)``.
        device: the device ``run_batch`` runs on (the label of its measured speed).
        drain_window_s: the recent window over which the drain rate (images per second) is measured.
        thread_init: called once on each inference thread when it starts (e.g. to lower its CPU priority).
        consumers: inference threads, each gathering and running its own batches (CPU: one per core, so that a free
            core takes the next images while another still runs its own). A thread that finds other threads idle
            takes only its share of the queued jobs, so that they all get work.
    """

    def __init__(
        self,
        run_batch: Callable[[list[Any]], Sequence[Any]],
        *,
        max_batch_size: int,
        max_delay_s: float,
        max_batch_pixels: int,
        max_queue: int,
        on_batch: Callable[[int, float, list[float]], None] | None = None,
        device: str = "default",
        drain_window_s: float = 10.0,
        thread_init: Callable[[], None] | None = None,
        consumers: int = 1,
    ) -> None:
        if max_batch_size < 1 or max_queue < 1 or max_batch_pixels < 1 or max_delay_s < 0 or consumers < 1:
            raise ValueError("max_batch_size, max_queue, max_batch_pixels and consumers must be >= 1, max_delay_s >= 0")
        self.run_batch = run_batch
        self.max_batch_size = max_batch_size
        self.max_delay_s = max_delay_s
        self.max_batch_pixels = max_batch_pixels
        self.max_queue = max_queue
        self.on_batch = on_batch
        self.device = device
        self.drain_window_s = drain_window_s
        self.thread_init = thread_init
        self.consumers = consumers
        self.slots = Slots(max_queue, "images", self._retry_after_for)
        self._jobs: collections.deque[_Job] = collections.deque()
        self._cond = threading.Condition()
        self._accepting = False
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._idle = 0  # inference threads waiting in _gather (under _cond)
        self._calls_lock = threading.Lock()
        self._started = time.monotonic()
        self._speed: dict[str, float] = {}  # device -> moving average of seconds per network-input pixel
        self._recent: dict[str, collections.deque[float]] = {}  # device -> the last RECENT samples
        self._drained: collections.deque[tuple[float, int]] = collections.deque()  # (when, images) per group
        self._drain_lock = threading.Lock()
        self.network_calls = 0  # network calls made (groups run), for tests and metrics
        self.refused_late = 0  # jobs answered 504 without running (dead, expired or estimated too slow)

    # ------------------------------------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start the inference threads (idempotent)."""
        if self._threads:
            return
        self._stopping.clear()
        self._started = time.monotonic()
        names = (
            ["glfeat-inference"] if self.consumers == 1 else [f"glfeat-inference_{i}" for i in range(self.consumers)]
        )
        self._threads = [threading.Thread(target=self._loop, name=name, daemon=True) for name in names]
        for thread in self._threads:
            thread.start()
        self._accepting = True

    def stop(self, timeout_s: float = 30.0) -> None:
        """Refuse new jobs, let the queued ones finish (at most ``timeout_s``), then fail whatever is left."""
        self._accepting = False
        self._stopping.set()
        with self._cond:
            self._cond.notify_all()
        end = time.monotonic() + timeout_s
        for thread in self._threads:
            thread.join(max(end - time.monotonic(), 0.0))
            if thread.is_alive():
                log.warning("inference thread %s still busy after %.1f s at shutdown", thread.name, timeout_s)
        self._threads = []
        with self._cond:
            left, self._jobs = list(self._jobs), collections.deque()
        for job in left:
            self._resolve(job, None, NotRunning("the service is shutting down"))

    @property
    def running(self) -> bool:
        return self._accepting and bool(self._threads) and all(t.is_alive() for t in self._threads)

    @property
    def queue_depth(self) -> int:
        """Jobs waiting for the inference thread."""
        return len(self._jobs)

    @property
    def admitted(self) -> int:
        """Images admitted and not yet answered."""
        return self.slots.held

    # ------------------------------------------------------------------------------------------------ admission
    def admit(self, images: int = 1):
        """Hold ``images`` places for the rest of a request (a context manager); raises :class:`Overloaded` at once
        when full. Take the places once the request's body is complete."""
        if not self._accepting:
            raise NotRunning("the service is not accepting work (starting or shutting down)")
        return self.slots.take(images)

    def check(self, images: int = 1) -> None:
        """Refuse now (:class:`Overloaded`) when ``images`` more would not fit, without taking any place: lets a
        request be shed before its body is read."""
        if not self._accepting:
            raise NotRunning("the service is not accepting work (starting or shutting down)")
        if self.slots.full(images):
            raise self.slots.refusal(images)

    def drain_rate(self, now: float | None = None) -> float | None:
        """Images answered by the network per second over the last ``drain_window_s`` (None: none answered)."""
        now = time.monotonic() if now is None else now
        with self._drain_lock:
            while self._drained and self._drained[0][0] < now - self.drain_window_s:
                self._drained.popleft()
            if not self._drained:
                return None
            images = sum(n for _, n in self._drained)
        return images / max(min(self.drain_window_s, now - self._started), 1e-3)

    def retry_after_s(self) -> int:
        """Seconds a refused client should wait: the images in flight over the measured drain rate, at least 1."""
        return self._retry_after_for(self.slots.held)

    def _retry_after_for(self, held: int) -> int:
        rate = self.drain_rate()
        if rate is None:  # nothing answered lately: the work in hand is slow, or nothing ran yet
            est = self.estimate_s(sum(j.pixels for j in list(self._jobs)))
            seconds = est if est is not None else 1.0
        else:
            seconds = max(held, 1) / rate
        return min(MAX_RETRY_AFTER_S, max(1, math.ceil(seconds)))

    # ------------------------------------------------------------------------------------------------ estimates
    @property
    def seconds_per_pixel(self) -> float | None:
        """The measured speed on this device (None before the first network call)."""
        return self._speed.get(self.device)

    def estimate_s(self, pixels: int) -> float | None:
        """Estimated seconds of a network call over ``pixels`` network-input pixels (None: not measured yet)."""
        speed = self._speed.get(self.device)
        return None if speed is None else speed * pixels

    def _too_slow(self, pixels: int, deadline: float, now: float) -> float | None:
        """The estimated seconds of a job that cannot finish by ``deadline`` (None: it may, or not measured)."""
        recent = self._recent.get(self.device)
        if not recent or len(recent) < 2:
            return None
        est = min(self._speed[self.device], min(recent)) * pixels
        return est if now + est > deadline else None

    def _measure(self, pixels: int, elapsed: float, images: int) -> None:
        if pixels > 0:
            sample = elapsed / pixels
            self._recent.setdefault(self.device, collections.deque(maxlen=RECENT)).append(sample)
            old = self._speed.get(self.device)
            if old is None:
                self._speed[self.device] = sample
            else:
                self._speed[self.device] = (1 - SPEED_ALPHA) * old + SPEED_ALPHA * min(sample, SPEED_CLIP * old)
        with self._drain_lock:
            self._drained.append((time.monotonic(), images))

    # ------------------------------------------------------------------------------------------------- submit
    async def submit(self, payload: Any, key: Hashable, pixels: int, deadline: float) -> Done:
        """Queue one prepared payload and await its result until ``deadline`` (``time.monotonic()`` seconds).

        Raises:
            NotRunning: not started or shutting down.
            DeadlineExceeded: the deadline passed first (the job leaves the queue at once), or its estimated run time
                exceeds the time left (then it is not queued at all).
            Exception: whatever ``run_batch`` raised or returned for this payload.
        """
        if not self._accepting:
            raise NotRunning("the service is not accepting work (starting or shutting down)")
        now = time.monotonic()
        if now >= deadline:
            self.refused_late += 1
            raise DeadlineExceeded("the request deadline passed before inference")
        est = self._too_slow(int(pixels), deadline, now)
        if est is not None:
            self.refused_late += 1
            raise DeadlineExceeded(
                f"inference would take about {est:.1f} s, more than the {deadline - now:.1f} s left before the "
                "request deadline; use a smaller resize or a longer deadline"
            )
        loop = asyncio.get_running_loop()
        job = _Job(payload, key, int(pixels), deadline, loop.create_future(), loop)
        with self._cond:
            self._jobs.append(job)
            self._cond.notify()
        try:
            return await asyncio.wait_for(job.future, timeout=max(deadline - time.monotonic(), 0.0))
        except TimeoutError:
            raise DeadlineExceeded("the request deadline passed while waiting for inference") from None
        finally:
            if not job.future.done() or job.future.cancelled():  # timed out or cancelled (client gone)
                job.abandoned = True
                with self._cond, contextlib.suppress(ValueError):
                    self._jobs.remove(job)

    # ---------------------------------------------------------------------------------------- inference thread
    def _loop(self) -> None:
        if self.thread_init is not None:
            try:
                self.thread_init()
            except Exception:
                log.exception("the inference thread's initializer failed; continuing")
        while not (self._stopping.is_set() and not self._jobs):
            try:
                batch = self._gather()
                if batch:
                    self._run(batch)
            except Exception:  # the loop must survive anything a batch does
                log.exception("error in the batching loop; continuing")

    def _dead(self, job: _Job, now: float) -> bool:
        """A job nobody waits for, or past its deadline (then answered 504); called with ``_cond`` held or on a job
        already out of the queue."""
        if job.abandoned or job.future.done():
            self.refused_late += 1
            return True
        if now >= job.deadline:
            self.refused_late += 1
            self._resolve(job, None, DeadlineExceeded("the request deadline passed while queued"))
            return True
        return False

    def _next_live(self, pixels: int) -> tuple[_Job | None, bool]:
        """With ``_cond`` held: pop the first live job that fits ``pixels`` more (dead ones are dropped). Returns
        ``(job, blocked)``; ``blocked`` when a live job is waiting that does not fit."""
        while self._jobs:
            job = self._jobs[0]
            if self._dead(job, time.monotonic()):
                self._jobs.popleft()
                continue
            if pixels and pixels + job.pixels > self.max_batch_pixels:
                return None, True  # starts the next batch
            return self._jobs.popleft(), False
        return None, False

    def _gather(self) -> list[_Job]:
        """Block (with a timeout) for the first live job, then take more until size, pixels or the delay run out."""
        with self._cond:
            self._idle += 1
            try:
                first, _ = self._next_live(0)
                if first is None:
                    self._cond.wait(POLL_S)
                    first, _ = self._next_live(0)
                    if first is None:
                        return []
                # when other inference threads are idle too: this thread's share of what is queued, no wait for more
                size = self.max_batch_size
                if self._idle > 1:
                    size = min(size, math.ceil((len(self._jobs) + 1) / self._idle))
            finally:
                self._idle -= 1
            batch, pixels = [first], first.pixels
            close_at = time.monotonic() + self.max_delay_s
            while len(batch) < size:
                job, blocked = self._next_live(pixels)
                if blocked:
                    break
                if job is None:
                    remaining = close_at - time.monotonic()
                    if remaining <= 0:
                        break
                    self._cond.wait(remaining)
                    continue
                batch.append(job)
                pixels += job.pixels
        return batch

    def _run(self, batch: list[_Job]) -> None:
        groups: dict[Hashable, list[_Job]] = {}
        for job in batch:
            groups.setdefault(job.key, []).append(job)
        for jobs in groups.values():
            now = time.monotonic()
            live = []
            for job in jobs:  # the last look before the network call: earlier groups took time
                if self._dead(job, now):
                    continue
                est = self._too_slow(job.pixels, job.deadline, now)
                if est is not None:
                    self.refused_late += 1
                    self._resolve(
                        job, None, DeadlineExceeded(f"inference would take about {est:.1f} s, past the deadline")
                    )
                    continue
                live.append(job)
            if live:
                self._run_group(live)

    def _run_group(self, jobs: list[_Job]) -> None:
        """Run one group. ``run_batch`` may return an iterator (one result per payload, in order): then each job is
        answered as soon as its own result exists, the last one after the group's metrics."""
        start = time.monotonic()
        with self._calls_lock:
            self.network_calls += 1
        waits = [start - j.enqueued for j in jobs]
        answered = 0
        try:
            results = self.run_batch([j.payload for j in jobs])
            streamed = not isinstance(results, Sequence)
            got = []
            for result in results:
                if len(got) == len(jobs):
                    raise RuntimeError(f"run_batch returned more than {len(jobs)} results")
                got.append(result)
                if streamed and len(got) < len(jobs):
                    self._answer(jobs[answered], result, waits[answered], time.monotonic() - start, len(jobs))
                    answered += 1
            if len(got) != len(jobs):
                raise RuntimeError(f"run_batch returned {len(got)} results for {len(jobs)} payloads")
        except Exception as exc:
            if len(jobs) == 1:
                log.warning("inference failed: %s: %s", type(exc).__name__, exc)
                got = [exc]
            else:  # isolate: a bad payload fails alone, the others still get their results
                rest = jobs[answered:]
                log.warning("batch of %d failed (%s); running its %d unanswered jobs one by one", len(jobs), exc,
                            len(rest))  # fmt: skip
                if answered:  # the answered part of a streamed group counts as a call of its own
                    self._observe(jobs[:answered], time.monotonic() - start, waits[:answered])
                for job in rest:
                    self._run_group([job])
                return
        elapsed = time.monotonic() - start
        self._observe(jobs, elapsed, waits)  # before the last answer: metrics never lag behind what clients saw
        for job, result, wait in zip(jobs[answered:], got[answered:], waits[answered:], strict=True):
            self._answer(job, result, wait, elapsed, len(jobs))

    def _observe(self, jobs: list[_Job], elapsed: float, waits: list[float]) -> None:
        self._measure(sum(j.pixels for j in jobs), elapsed, len(jobs))
        if self.on_batch is not None:
            try:
                self.on_batch(len(jobs), elapsed, waits)
            except Exception:
                log.exception("on_batch callback failed")

    def _answer(self, job: _Job, result: Any, wait: float, elapsed: float, size: int) -> None:
        if isinstance(result, Exception):
            self._resolve(job, None, result)
        else:
            self._resolve(job, Done(result, wait, elapsed, size), None)

    @staticmethod
    def _resolve(job: _Job, value: Any, error: BaseException | None) -> None:
        with contextlib.suppress(RuntimeError):  # a closed event loop: nobody is waiting any more
            job.loop.call_soon_threadsafe(_settle, job.future, value, error)
