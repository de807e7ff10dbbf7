"""Batch extraction of many images (a folder for SfM): bounded concurrency, one writer, resumable h5 output.

The loop keeps ``concurrency`` requests in flight and hands each finished result to a single writer in the
caller's thread (h5py is not written from several threads). With an h5 output, names already in the file are
skipped before anything is sent, every image is flushed to disk as soon as it is written, and an interruption
(Ctrl-C, SIGTERM, a crash between images) loses only the requests that were still in flight.
"""

from __future__ import annotations

import asyncio
import logging
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from glfeat_contract import wire

from .errors import ServiceError
from .images import ImageSource, list_images
from .options import ExtractOptions

log = logging.getLogger("glfeat_client")

#: Statuses that condemn one image, not the run: the rest goes on with ``on_error="skip"``.
PER_IMAGE_STATUSES = frozenset({400, 413, 415, 422})
ON_ERROR = ("skip", "raise")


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


class _Sink:
    """The single writer: an h5 file or a dict, the progress bar and the report."""

    def __init__(self, jobs, out, options: ExtractOptions, progress: bool, on_error: str, overwrite: bool, on_result):
        if on_error not in ON_ERROR:
            raise ValueError(f"on_error must be one of {ON_ERROR}, got {on_error!r}")
        from tqdm.auto import tqdm

        self.on_error, self.on_result = on_error, on_result
        self.results: dict[str, wire.ExtractResult] = {}
        self.writer = None
        if out is not None:
            from .hloc import FeaturesWriter

            self.writer = FeaturesWriter(out, options=options, overwrite=overwrite)
        done = set(self.writer.names) if self.writer is not None else set()
        self.todo = [(n, s) for n, s in jobs if n not in done]
        self.report = ExtractReport(Path(out) if out is not None else Path(), len(jobs))
        self.report.skipped = [n for n, _ in jobs if n in done]
        self.bar = tqdm(
            total=len(jobs), initial=len(self.report.skipped), unit="img", disable=not progress, dynamic_ncols=True
        )

    def put(self, name: str, result: wire.ExtractResult | None, exc: BaseException | None) -> None:
        if exc is not None:
            reason = _per_image(exc)
            if reason is None or self.on_error == "raise":
                raise exc
            log.warning("skipped %s: %s", name, reason)
            self.report.failed[name] = reason
        elif self.writer is not None:
            self.writer.write(name, result)
            self.report.written.append(name)
        else:
            self.results[name] = result
            self.report.written.append(name)
        if exc is None and self.on_result is not None:
            self.on_result(name, result)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()
        if self.writer is not None:
            self.writer.close()

    def value(self):
        if self.writer is None:
            if self.report.failed:
                log.warning(
                    "%d of %d images failed: %s", len(self.report.failed), self.report.total, self.report.failed
                )
            return self.results
        return self.report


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
    if concurrency < 1:
        raise ValueError(f"concurrency must be >= 1, got {concurrency}")
    sink = _Sink(jobs, out, options, progress, on_error, overwrite, on_result)
    pool = ThreadPoolExecutor(max_workers=min(concurrency, max(1, len(sink.todo))), thread_name_prefix="glfeat")
    pending: dict[Future, str] = {}
    todo = iter(sink.todo)
    try:

        def submit() -> bool:
            job = next(todo, None)
            if job is None:
                return False
            pending[pool.submit(extract, job[1])] = job[0]
            return True

        while len(pending) < concurrency and submit():
            pass
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in sorted(done, key=lambda f: pending[f]):
                name = pending.pop(fut)
                exc = fut.exception()
                sink.put(name, None if exc else fut.result(), exc)
                submit()
    finally:
        for fut in pending:
            fut.cancel()
        pool.shutdown(wait=False, cancel_futures=True)
        sink.close()
    return sink.value()


async def run_async(
    extract,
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
    if concurrency < 1:
        raise ValueError(f"concurrency must be >= 1, got {concurrency}")
    sink = await asyncio.to_thread(_Sink, jobs, out, options, progress, on_error, overwrite, on_result)
    pending: dict[asyncio.Task, str] = {}
    todo = iter(sink.todo)

    def submit() -> bool:
        job = next(todo, None)
        if job is None:
            return False
        pending[asyncio.ensure_future(extract(job[1]))] = job[0]
        return True

    try:
        while len(pending) < concurrency and submit():
            pass
        while pending:
            done, _ = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
            for task in sorted(done, key=lambda t: pending[t]):
                name = pending.pop(task)
                exc = task.exception()
                sink.put(name, None if exc else task.result(), exc)
                submit()
    finally:
        for task in pending:
            task.cancel()
        if pending:
            await asyncio.gather(*pending, return_exceptions=True)
        sink.close()
    return sink.value()
