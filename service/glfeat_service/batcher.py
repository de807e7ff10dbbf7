"""The dynamic batcher: an asyncio front, one inference thread, a bounded queue and one future per image.

Lifecycle of one image (each step a small function): the request handler :meth:`Batcher.admit` s it (503 when the
service already holds ``max_queue`` images), decodes and pre-processes it in the worker pool, and
:meth:`Batcher.submit` s the prepared payload, awaiting its future until the request deadline (504 after). The
inference thread blocks for the first job, then waits at most ``max_delay`` for more, up to ``max_batch_size`` jobs
and ``max_batch_pixels``; it groups the gathered jobs by ``key`` (jobs of one key can share a network call), runs each
group and resolves every job's future with its own result.

Failure handling (one bad request must not fail the whole batch, a known failure of batching servers): payloads are
validated before they are queued; when a group raises anyway, each of its jobs is run alone so that only the bad one
fails; the loop catches everything per iteration and keeps running; every wait has a timeout.

The batcher knows nothing about torch: ``run_batch(payloads) -> results`` does the work (``glfeat_service.pipeline``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Hashable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger("glfeat.service.batcher")

#: How often the idle inference thread wakes up to check for shutdown.
POLL_S = 0.1


class Overloaded(Exception):
    """The service holds ``max_queue`` images already (answer 503 with ``Retry-After``)."""

    def __init__(self, detail: str, retry_after_s: int) -> None:
        super().__init__(detail)
        self.retry_after_s = retry_after_s


class NotRunning(Exception):
    """The batcher is not started yet or is shutting down (answer 503)."""


class DeadlineExceeded(Exception):
    """The request's deadline passed before its result was ready (answer 504)."""


@dataclass(frozen=True)
class Done:
    """A job's result and how it got there.

    Attributes:
        value: what ``run_batch`` returned for this payload.
        queue_s: seconds from :meth:`Batcher.submit` to the start of its network call.
        inference_s: seconds of the network call (shared by the group).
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


def _settle(future: asyncio.Future, value: Any, error: BaseException | None) -> None:
    # runs on the event loop; the request may have timed out (future cancelled) meanwhile
    if future.done():
        return
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(value)


class Batcher:
    """Gathers concurrent jobs into batches for ``run_batch`` on one inference thread.

    Args:
        run_batch: called on the inference thread with a list of payloads of one key; returns one result per payload
            (an ``Exception`` instance in the list fails that job alone).
        max_batch_size: most jobs gathered into one batch.
        max_delay_s: longest wait for more jobs after the first one arrived (Triton's max queue delay).
        max_batch_pixels: most ``pixels`` in one batch; the job that would exceed it starts the next batch.
        max_queue: most images admitted at once (pre-processing, queued or running).
        on_batch: called on the inference thread after each group with ``(size, inference_s, queue_waits_s)``.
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
    ) -> None:
        if max_batch_size < 1 or max_queue < 1 or max_batch_pixels < 1 or max_delay_s < 0:
            raise ValueError("max_batch_size, max_queue and max_batch_pixels must be >= 1, max_delay_s >= 0")
        self.run_batch = run_batch
        self.max_batch_size = max_batch_size
        self.max_delay_s = max_delay_s
        self.max_batch_pixels = max_batch_pixels
        self.max_queue = max_queue
        self.on_batch = on_batch
        self._queue: queue.Queue[_Job] = queue.Queue(maxsize=max_queue)
        self._admitted = 0
        self._lock = threading.Lock()
        self._accepting = False
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._batch_s = 0.0  # running mean of a group's duration, for Retry-After

    # ------------------------------------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start the inference thread (idempotent)."""
        if self._thread is not None:
            return
        self._stopping.clear()
        self._thread = threading.Thread(target=self._loop, name="glfeat-inference", daemon=True)
        self._thread.start()
        self._accepting = True

    def stop(self, timeout_s: float = 30.0) -> None:
        """Refuse new jobs, let the queued ones finish (at most ``timeout_s``), then fail whatever is left."""
        self._accepting = False
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("inference thread still busy after %.1f s at shutdown", timeout_s)
            self._thread = None
        while True:
            try:
                job = self._queue.get_nowait()
            except queue.Empty:
                break
            self._resolve(job, None, NotRunning("the service is shutting down"))

    @property
    def running(self) -> bool:
        return self._accepting and self._thread is not None and self._thread.is_alive()

    @property
    def queue_depth(self) -> int:
        """Jobs waiting for the inference thread."""
        return self._queue.qsize()

    @property
    def admitted(self) -> int:
        """Images admitted and not yet answered."""
        return self._admitted

    # ------------------------------------------------------------------------------------------------ admission
    @contextlib.contextmanager
    def admit(self, images: int = 1) -> Iterator[None]:
        """Hold ``images`` places for the whole life of a request; raises :class:`Overloaded` when full."""
        if not self._accepting:
            raise NotRunning("the service is not accepting work (starting or shutting down)")
        with self._lock:
            if self._admitted + images > self.max_queue:
                raise Overloaded(
                    f"server busy: {self._admitted} images in flight, limit {self.max_queue}", self.retry_after_s()
                )
            self._admitted += images
        try:
            yield
        finally:
            with self._lock:
                self._admitted -= images

    def retry_after_s(self) -> int:
        """Seconds a refused client should wait: the time to work through the current queue, at least 1."""
        batches = math.ceil(max(self._admitted, 1) / self.max_batch_size)
        return max(1, math.ceil(batches * self._batch_s))

    async def submit(self, payload: Any, key: Hashable, pixels: int, deadline: float) -> Done:
        """Queue one prepared payload and await its result until ``deadline`` (``time.monotonic()`` seconds).

        Raises:
            NotRunning: not started or shutting down.
            Overloaded: the queue is full (only when more was submitted than admitted).
            DeadlineExceeded: the deadline passed first; a job still queued is then skipped.
            Exception: whatever ``run_batch`` raised or returned for this payload.
        """
        if not self._accepting:
            raise NotRunning("the service is not accepting work (starting or shutting down)")
        loop = asyncio.get_running_loop()
        job = _Job(payload, key, int(pixels), deadline, loop.create_future(), loop)
        try:
            self._queue.put_nowait(job)
        except queue.Full:
            raise Overloaded(f"queue full ({self.max_queue} jobs)", self.retry_after_s()) from None
        try:
            return await asyncio.wait_for(job.future, timeout=max(deadline - time.monotonic(), 0.0))
        except TimeoutError:
            raise DeadlineExceeded("the request deadline passed while waiting for inference") from None

    # ---------------------------------------------------------------------------------------- inference thread
    def _loop(self) -> None:
        carry: _Job | None = None
        while not (self._stopping.is_set() and carry is None and self._queue.empty()):
            try:
                batch, carry = self._gather(carry)
                if batch:
                    self._run(batch)
            except Exception:  # the loop must survive anything a batch does
                log.exception("error in the batching loop; continuing")

    def _gather(self, carry: _Job | None) -> tuple[list[_Job], _Job | None]:
        """Block (with a timeout) for the first job, then take more until size, pixels or the delay run out."""
        if carry is not None:
            first = carry
        else:
            try:
                first = self._queue.get(timeout=POLL_S)
            except queue.Empty:
                return [], None
        batch, pixels = [first], first.pixels
        close_at = time.monotonic() + self.max_delay_s
        while len(batch) < self.max_batch_size:
            remaining = close_at - time.monotonic()
            try:
                job = self._queue.get(timeout=remaining) if remaining > 0 else self._queue.get_nowait()
            except queue.Empty:
                break
            if pixels + job.pixels > self.max_batch_pixels:
                return batch, job  # starts the next batch
            batch.append(job)
            pixels += job.pixels
        return batch, None

    def _run(self, batch: list[_Job]) -> None:
        now = time.monotonic()
        groups: dict[Hashable, list[_Job]] = {}
        for job in batch:
            if job.future.done():  # the request gave up (deadline) while queued
                continue
            if now > job.deadline:
                self._resolve(job, None, DeadlineExceeded("the request deadline passed while queued"))
                continue
            groups.setdefault(job.key, []).append(job)
        for jobs in groups.values():
            self._run_group(jobs)

    def _run_group(self, jobs: list[_Job]) -> None:
        start = time.monotonic()
        try:
            results = list(self.run_batch([j.payload for j in jobs]))
            if len(results) != len(jobs):
                raise RuntimeError(f"run_batch returned {len(results)} results for {len(jobs)} payloads")
        except Exception as exc:
            if len(jobs) == 1:
                log.warning("inference failed: %s: %s", type(exc).__name__, exc)
                results = [exc]
            else:  # isolate: a bad payload fails alone, the others still get their results
                log.warning("batch of %d failed (%s); running its jobs one by one", len(jobs), exc)
                for job in jobs:
                    self._run_group([job])
                return
        elapsed = time.monotonic() - start
        self._batch_s = elapsed if self._batch_s == 0.0 else 0.8 * self._batch_s + 0.2 * elapsed
        waits = [start - j.enqueued for j in jobs]
        if self.on_batch is not None:  # before the answers, so that metrics never lag behind what clients saw
            try:
                self.on_batch(len(jobs), elapsed, waits)
            except Exception:
                log.exception("on_batch callback failed")
        for job, result, wait in zip(jobs, results, waits, strict=True):
            if isinstance(result, Exception):
                self._resolve(job, None, result)
            else:
                self._resolve(job, Done(result, wait, elapsed, len(jobs)), None)

    @staticmethod
    def _resolve(job: _Job, value: Any, error: BaseException | None) -> None:
        with contextlib.suppress(RuntimeError):  # a closed event loop: nobody is waiting any more
            job.loop.call_soon_threadsafe(_settle, job.future, value, error)
