"""Batch extraction of many images (a folder for SfM): bounded concurrency, one writer, resumable h5 output.

The loop keeps ``concurrency`` requests in flight and hands each finished result to a single writer in the
caller's thread (h5py is not written from several threads). With an h5 output, names already in the file are
skipped before anything is sent, every image is flushed to disk as soon as it is written, and an interruption
(Ctrl-C, SIGTERM, a crash between images) loses only the requests that were still in flight.

:func:`run_threaded` (worker threads) and :func:`run_async` (tasks) only wait for requests; what is sent next is
decided by a ``_Window`` and what becomes of each result by a ``_Run``, the same for both.
"""

from __future__ import annotations

import asyncio
import logging
import os
from collections.abc import Awaitable, Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from glfeat_contract import wire

from .errors import ServiceError, error_for
from .images import ImageSource, list_images
from .options import ExtractOptions

log = logging.getLogger("glfeat_client")

#: Statuses that condemn one image, not the run: the rest goes on with ``on_error="skip"``.
PER_IMAGE_STATUSES = frozenset({400, 413, 415, 422})
ON_ERROR = ("skip", "raise")

J = TypeVar("J")


@dataclass
class ExtractReport:
    """What :meth:`GLFeatClient.extract_many` did with an h5 output.

    Attributes:
        path: the features file.
        total: images asked for.
        written: names written by this run, in the order they were written.
        skipped: names already in the file (from an earlier run).
        failed: name -> reason for images the service rejected (not in the file; a rerun tries them again).
    """

    path: Path
    total: int
    written: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return not self.failed and len(self.written) + len(self.skipped) == self.total


def resolve_images(images, root=None) -> list[tuple[str, ImageSource]]:
    """``(name, source)`` pairs for a folder, a list of paths or a mapping name -> image.

    Raises:
        ValueError: an empty selection, names that repeat, or a path outside ``root``.
        TypeError: anything else.
    """
    if isinstance(images, str | os.PathLike) and Path(images).is_dir():
        folder = Path(images)
        return [(name, folder / name) for name in list_images(folder)]
    if isinstance(images, Mapping):
        jobs = [(str(k), v) for k, v in images.items()]
    elif isinstance(images, str | os.PathLike):
        raise ValueError(f"{images} is not a folder (give a folder, a list of paths or a mapping name -> image)")
    elif isinstance(images, Sequence):
        jobs = []
        for item in images:
            if not isinstance(item, str | os.PathLike):
                raise TypeError(f"a list of images holds paths; give a mapping name -> image for {type(item).__name__}")
            p = Path(item)
            if root is not None:
                try:
                    name = p.resolve().relative_to(Path(root).resolve()).as_posix()
                except ValueError:
                    raise ValueError(f"{p} is not under root {root}") from None
            else:
                name = p.name
            jobs.append((name, p))
    else:
        raise TypeError(f"images must be a folder, a list of paths or a mapping, got {type(images).__name__}")
    if not jobs:
        raise ValueError("no images given")
    names = [n for n, _ in jobs]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"image names repeat: {dup[:5]}; give root= so that names are paths relative to it")
    return jobs


def _per_image(exc: BaseException) -> str | None:
    """The reason to record for an error that concerns only its image, or None for one that stops the run."""
    if isinstance(exc, ServiceError) and exc.status in PER_IMAGE_STATUSES:
        return f"{exc.status}: {exc.detail}"
    if isinstance(exc, OSError | ValueError) and not isinstance(exc, wire.WireError):
        return f"{type(exc).__name__}: {exc}"  # unreadable file, or one Pillow cannot open for a client downscale
    return None


def _check_concurrency(concurrency: int) -> None:
    if concurrency < 1:
        raise ValueError(f"concurrency must be >= 1, got {concurrency}")


class _Run:
    """One :meth:`GLFeatClient.extract_many` run without its I/O loop: the images left to do (:attr:`todo`), the
    single writer (an h5 file or a dict), the progress bar and the report."""

    def __init__(self, jobs, out, options: ExtractOptions, concurrency, progress, on_error, overwrite, on_result):
        _check_concurrency(concurrency)
        if on_error not in ON_ERROR:
            raise ValueError(f"on_error must be one of {ON_ERROR}, got {on_error!r}")
        from tqdm.auto import tqdm

        self.on_error, self.on_result = on_error, on_result
        self.results: dict[str, wire.ExtractResult] = {}
        self.writer = None
        self._fresh = False  # the file is this run's own: removed again when the run stores nothing in it
        if out is not None:
            from .hloc import FeaturesWriter

            self._fresh = overwrite or not Path(out).exists()
            self.writer = FeaturesWriter(out, options=options, overwrite=overwrite)
        done = set(self.writer.names) if self.writer is not None else set()
        self.todo = [(n, s) for n, s in jobs if n not in done]
        self.report = ExtractReport(Path(out) if out is not None else Path(), len(jobs))
        self.report.skipped = [n for n, _ in jobs if n in done]
        self.bar = tqdm(
            total=len(jobs), initial=len(self.report.skipped), unit="img", disable=not progress, dynamic_ncols=True
        )

    def put(self, job: tuple[str, ImageSource], finished: Future | asyncio.Future) -> None:
        """Store the features of a finished request, or record why it failed (raised when that stops the run)."""
        name = job[0]
        exc = finished.exception()
        if exc is None and isinstance(finished.result(), wire.ItemError):  # an image of a batch that failed alone
            item = finished.result()
            exc = error_for(item.status, item.detail)
        if exc is not None:
            reason = _per_image(exc)
            if reason is None or self.on_error == "raise":
                raise exc
            log.warning("skipped %s: %s", name, reason)
            self.report.failed[name] = reason
        else:
            result = finished.result()
            if self.writer is not None:
                self.writer.write(name, result)
            else:
                self.results[name] = result
            self.report.written.append(name)
            if self.on_result is not None:
                self.on_result(name, result)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()
        if self.writer is not None:
            self.writer.close()
            if self._fresh and not self.writer.names:  # nothing stored: leave no empty features file behind
                self.writer.path.unlink(missing_ok=True)

    def value(self):
        if self.writer is None:
            if self.report.failed:
                log.warning(
                    "%d of %d images failed: %s", len(self.report.failed), self.report.total, self.report.failed
                )
            return self.results
        return self.report


class _Window:
    """At most ``size`` of ``jobs`` in flight, without I/O: ``start(job)`` sends one and returns its future (a
    ``concurrent.futures.Future`` or an asyncio task).

    The loop that drives it calls :meth:`fill`, waits until some of :attr:`pending` are done and hands those to
    :meth:`collect`, until nothing is pending; at the end, also after an error, :meth:`cancel` stops the rest.
    Jobs are drawn from ``jobs`` in the loop's thread, one as each slot frees up.
    """

    def __init__(self, jobs: Iterable[J], size: int, start: Callable[[J], Any]):
        self.pending: dict[Any, tuple[int, J]] = {}  # future -> (index, job)
        self._jobs = enumerate(jobs)
        self._size, self._start = size, start

    def fill(self) -> None:
        """Start jobs until ``size`` are in flight or none is left."""
        while len(self.pending) < self._size:
            job = next(self._jobs, None)
            if job is None:
                return
            self.pending[self._start(job[1])] = job

    def collect(self, done: Iterable, handle: Callable[[J, Any], None]) -> None:
        """``handle(job, future)`` for each of ``done`` in the order the jobs came, starting the next after each."""
        for future in sorted(done, key=lambda f: self.pending[f][0]):
            handle(self.pending.pop(future)[1], future)
            self.fill()

    def cancel(self) -> list:
        """Cancel the futures still pending; returns them."""
        for future in self.pending:
            future.cancel()
        return list(self.pending)


def in_threads(
    jobs: Iterable[J],
    concurrency: int,
    work: Callable[[J], Any],
    handle: Callable[[J, Future], None],
    *,
    name: str = "glfeat",
) -> None:
    """``work(job)`` for each job in up to ``concurrency`` threads, and ``handle(job, future)`` in this thread as
    each finishes (in job order among those finishing together).

    Jobs are drawn from ``jobs`` in this thread as threads free up, so a generator may read what each needs (from
    an h5 file, say) lazily. An exception of ``handle`` ends the run: jobs not started are dropped, those queued
    cancelled, those running left to finish in the background.
    """
    _check_concurrency(concurrency)
    pool = ThreadPoolExecutor(max_workers=concurrency, thread_name_prefix=name)  # threads start as jobs come
    window = _Window(jobs, concurrency, lambda job: pool.submit(work, job))
    try:
        window.fill()
        while window.pending:
            done, _ = wait(window.pending, return_when=FIRST_COMPLETED)
            window.collect(done, handle)
    finally:
        window.cancel()
        pool.shutdown(wait=False, cancel_futures=True)


def run_threaded(
    extract: Callable[[ImageSource], wire.ExtractResult],
    jobs: list[tuple[str, ImageSource]],
    out,
    options: ExtractOptions,
    concurrency: int,
    progress: bool,
    on_error: str,
    overwrite: bool,
    on_result=None,
):
    """The blocking loop: ``concurrency`` worker threads send, this thread writes."""
    run = _Run(jobs, out, options, concurrency, progress, on_error, overwrite, on_result)
    try:
        in_threads(run.todo, concurrency, lambda job: extract(job[1]), run.put)
    finally:
        run.close()
    return run.value()


async def run_async(
    extract: Callable[[ImageSource], Awaitable[wire.ExtractResult]],
    jobs: list[tuple[str, ImageSource]],
    out,
    options: ExtractOptions,
    concurrency: int,
    progress: bool,
    on_error: str,
    overwrite: bool,
    on_result=None,
):
    """The asyncio loop: ``concurrency`` tasks in flight, results written from the loop's thread."""
    run = await asyncio.to_thread(_Run, jobs, out, options, concurrency, progress, on_error, overwrite, on_result)
    window = _Window(run.todo, concurrency, lambda job: asyncio.ensure_future(extract(job[1])))
    try:
        window.fill()
        while window.pending:
            done, _ = await asyncio.wait(window.pending, return_when=asyncio.FIRST_COMPLETED)
            window.collect(done, run.put)
    finally:
        cancelled = window.cancel()
        if cancelled:
            await asyncio.gather(*cancelled, return_exceptions=True)
        run.close()
    return run.value()
