"""What one app holds: settings, model, worker pool, batcher, metrics and readiness (:class:`Runtime`), and the
steps every request goes through: decode and prepare, batch and predict on the inference thread.

Where an image is decoded depends on the device. On CUDA (and on CPU with batched network calls) it is decoded and
prepared in the worker pool, so that the inference thread only feeds the device. On the CPU default (one image per
network call, one inference thread per core) the request's header is checked on the event loop and the encoded
image is queued as it is: the inference thread that runs it decodes, prepares and extracts it in one go, as a
program extracting its own files on one thread per core would. The decoded pixels go straight from the decoder into
the network on the same core, the queue holds encoded bytes instead of float network inputs, and an image takes two
thread hand-offs fewer.

On that CPU default each inference thread hands its images to a process of its own
(:mod:`glfeat_service.processes`, ``inference_processes``), which decodes, prepares and extracts them with the same
code: there the network never waits for the HTTP side's Python. With ``inference_processes`` off the threads run
them in the server process.

The event loop and the inference threads share the interpreter lock, which a torch operation gives up while it
computes and takes back when it returns (and, for some operations, in between). The service shortens the interval
after which a thread running Python must hand the lock to a waiting one (``switch_interval_us``, 20 µs against
Python's 5 ms), so that an inference thread waits microseconds for the loop's Python, not the rest of a request.
"""

from __future__ import annotations

import asyncio
import contextvars
import functools
import logging
import math
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from starlette.requests import Request

import glfeat
from glfeat.config import ExtractConfig
from glfeat_contract import wire

from . import pipeline, processes
from .auth import KeyStore
from .batcher import Batcher, DeadlineExceeded, NotRunning, Overloaded, Slots
from .decode import (
    ImageError,
    Limits,
    check_declared_type,
    check_input_budget,
    network_input_pixels,
    read_header,
)
from .errors import ServiceError
from .metrics import Metrics
from .processes import InferenceProcess
from .quota import Quota
from .settings import Settings

log = logging.getLogger("glfeat.service")

#: The first part of the batcher key of :class:`EncodedImage` jobs (prepared ones have their padded size as key).
ENCODED = "encoded"


@dataclass(frozen=True)
class EncodedImage:
    """A request's image as it arrived, header checked: the inference thread that runs it decodes it."""

    data: bytes
    content_type: str | None
    config: ExtractConfig
    header: tuple[str, int, int, int]  # what Runtime.check_header returned for ``data``


class StartupError(RuntimeError):
    """The service cannot start (e.g. no weights); the message says what to do."""


def load_model(settings: Settings) -> glfeat.GLFeat:
    """The model the settings ask for, on the chosen device (CUDA when available and not told otherwise, for the
    torch backend), its levels computed by the chosen backend."""
    onnxruntime = settings.backend == "onnxruntime"
    device = settings.device or ("cuda" if torch.cuda.is_available() and not onnxruntime else "cpu")
    try:
        model = glfeat.GLFeat.from_pretrained(
            settings.weights, device=device, retain_freed_memory=settings.retain_freed_memory
        )
    except glfeat.WeightsNotFoundError as err:
        if not (settings.weights == "default" and settings.allow_random_weights):
            raise StartupError(
                f"{err}. Set GLFEAT_WEIGHTS (or --weights) to a checkpoint path, or GLFEAT_ALLOW_RANDOM_WEIGHTS=1 "
                "(--allow-random-weights) to serve a randomly initialised model for development; its features are "
                "meaningless."
            ) from None
        log.warning("no shipped weights: serving a RANDOMLY INITIALISED model (GLFEAT_ALLOW_RANDOM_WEIGHTS=1)")
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            model = glfeat.GLFeat().to(device).eval()
    if onnxruntime:
        from glfeat.onnx import use_onnxruntime

        try:
            use_onnxruntime(model)
        except ImportError as err:  # onnxruntime without the library's onnx extra
            raise StartupError(str(err)) from None
    return model


def default_decode_workers(device_type: str, cores: int) -> int:
    """Worker-pool threads when ``decode_workers`` is unset: 2 on CPU, where the inference threads decode their own
    images and the pool only encodes and matches; on CUDA, where the pool decodes and prepares every image the device
    runs, one per core less one for the event loop, 2 to 16."""
    if device_type != "cuda":
        return 2
    return max(2, min(16, cores - 1))


def available_cores(cgroup: str = "/sys/fs/cgroup") -> int:
    """The CPUs this process may use: its affinity mask, capped by a cgroup CPU quota (a container's ``--cpus``,
    Kubernetes' CPU limit) rounded up; at least 1. ``cgroup``: where the cgroup file system is mounted."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    quota = cgroup_cpu_quota(cgroup)
    if quota is not None:
        cores = min(cores, math.ceil(quota))
    return max(1, cores)


def cgroup_cpu_quota(cgroup: str = "/sys/fs/cgroup") -> float | None:
    """CPUs per period the process's cgroup allows (cgroup v2 ``cpu.max``, else v1 ``cpu.cfs_quota_us`` /
    ``cpu.cfs_period_us``); None without a quota or a readable file."""
    root = Path(cgroup)
    try:
        quota, period = (root / "cpu.max").read_text().split()[:2]
        return None if quota == "max" else int(quota) / int(period)
    except (OSError, ValueError):
        pass
    try:
        quota = int((root / "cpu" / "cpu.cfs_quota_us").read_text())
        period = int((root / "cpu" / "cpu.cfs_period_us").read_text())
    except (OSError, ValueError):
        return None
    return quota / period if quota > 0 and period > 0 else None


def lower_thread_priority(nice: int) -> None:
    """Add ``nice`` to the calling thread's niceness (Linux: per thread; threads it starts inherit it). Elsewhere, or
    when not permitted, nothing changes."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, min(os.getpriority(os.PRIO_PROCESS, tid) + nice, 19))
    except OSError as err:
        log.debug("could not lower the priority of thread %d: %s", tid, err)


async def shed_early(request: Request) -> None:
    """Route dependency, listed first: 503 at once when the request's places are taken, before the other
    dependencies (plain ``def`` ones each take a trip through the thread pool) and before the body is read. Takes no
    place: the handler admits once the body is complete."""
    runtime: Runtime = request.app.state.runtime
    if runtime.batcher is None or not runtime.ready:
        return  # the readiness dependency answers
    base = (request.headers.get("content-type") or "").split(";", 1)[0].strip().lower()
    if request.url.path == "/match" and base != "multipart/form-data":
        if runtime.match_slots.full():
            raise runtime.match_slots.refusal()
        return
    runtime.batcher.check(2 if request.url.path == "/match" else 1)


class Runtime:
    """Everything one app holds: settings, model, worker pool, batcher, metrics and readiness."""

    def __init__(self, settings: Settings, model: glfeat.GLFeat | None) -> None:
        self.settings = settings
        self.model = model
        self.metrics = Metrics()
        # API keys (None: every path open) and image quotas; a bad keys file or rate limit raises here
        self.keys = KeyStore(settings.api_keys_file) if settings.api_keys_file else None
        self.quota = Quota(settings.rate_limit, self.metrics)
        self.limits = Limits(settings.max_bytes, settings.max_pixels, settings.max_side)
        self.pool: ThreadPoolExecutor | None = None
        self.batcher: Batcher | None = None
        # feature-set /match requests: CPU work in the pool, admitted apart from the images
        self.match_slots = Slots(settings.max_match_queue, "feature-set matches")
        self.state = "starting"  # starting -> warming up -> ready | failed: ... -> shutting down
        self.draining = False  # stopping: /readyz answers 503 while requests are still served
        self.model_info: dict[str, Any] = {}
        self.inference_workers = 1
        self.decode_workers = 0  # threads of the worker pool, resolved in setup
        self.network_batch_size: int | None = None
        self.consumers = 1  # inference threads of the batcher
        self.decode_on_inference = False  # see the module docstring
        self.processes: list[InferenceProcess] = []  # one per inference thread where they run the images
        self._bound = threading.local()  # the process of each inference thread
        self._bind_lock = threading.Lock()
        self._next_process = 0
        self.torch_threads = 0
        self._threads_before = 0
        self._switch_interval_before: float | None = None
        self.precision = settings.precision  # resolved on the model's device in setup

    # ----------------------------------------------------------------------------------------------- lifecycle
    def setup(self) -> None:
        """Load the model (unless injected), start the pool and the inference thread."""
        s = self.settings
        if self.model is None:
            self.model = load_model(s)
        self.model.eval()
        # process-wide torch threads: set here (not at import), restored at shutdown
        self._threads_before = torch.get_num_threads()
        # torch's count (OMP_NUM_THREADS, or the machine's cores), within what the process may use (a container's
        # CPU limit): each CPU inference worker is a process with one torch thread
        cores = min(self._threads_before, available_cores())
        if self.model.device.type == "cuda":
            self.inference_workers = s.inference_workers or 1
            self.network_batch_size = s.network_batch_size or s.max_batch_size
            self.consumers = 1  # one thread feeds the device; its batch's groups share the workers
        else:  # one image per call and one worker per core: small convolutions scale poorly over intra-op threads
            self.inference_workers = s.inference_workers or cores
            self.network_batch_size = s.network_batch_size or 1
            # each worker gathers and runs its own batches: no core waits for another's last image of a batch
            self.consumers = self.inference_workers
            # each thread one image per network call: it decodes its own images (see the module docstring)
            self.decode_on_inference = self.network_batch_size == 1
        # process-wide like the torch threads: set here, restored at shutdown
        self._switch_interval_before = sys.getswitchinterval()
        sys.setswitchinterval(s.switch_interval_us / 1e6)
        threads = s.torch_threads or max(1, cores // self.inference_workers)
        torch.set_num_threads(threads)  # applies to every thread's first parallel region from now on
        self.model.cpu_threads = threads  # each extraction call on the CPU runs with these
        self.torch_threads = threads
        try:
            self.precision = self.model.resolve_precision(s.precision)
        except ValueError as err:
            raise StartupError(str(err)) from None
        self.model_info = {"name": "glfeat", "weights": self.model.weights_name, "version": glfeat.__version__}
        if self.decode_on_inference and s.inference_processes and self.model.backend == "torch" and processes.AVAILABLE:
            self._start_processes(threads)
        self.metrics.model_info.info(
            {**self.model_info, "device": str(self.model.device), "precision": self.precision,
             "wire_version": str(wire.WIRE_VERSION)}
        )  # fmt: skip
        init = functools.partial(lower_thread_priority, s.worker_nice)
        self.decode_workers = s.decode_workers or default_decode_workers(self.model.device.type, cores)
        self.pool = ThreadPoolExecutor(self.decode_workers, thread_name_prefix="glfeat-worker", initializer=init)
        self.batcher = Batcher(
            self._predict,
            max_batch_size=s.max_batch_size,
            max_delay_s=s.max_delay_s,
            max_batch_pixels=s.max_batch_pixels,
            max_queue=s.max_queue,
            on_batch=self.metrics.observe_batch,
            device=str(self.model.device),
            thread_init=init,
            consumers=self.consumers,
        )
        self.metrics.bind(self.batcher, self.model.device, self.match_slots)
        self.metrics.bind_processes(self.processes)
        self.batcher.start()
        self.state = "warming up"

    def _start_processes(self, threads: int) -> None:
        """Start one inference process per inference thread (:meth:`warm_up` waits for them)."""
        s = self.settings
        checkpoint = self.model.checkpoint(self.model.weights_name)
        for _ in range(self.consumers):
            process = InferenceProcess(
                checkpoint,
                max_keypoints=s.max_keypoints_limit,
                precision=self.precision,
                threads=threads,
                nice=s.worker_nice,
                retain_freed_memory=s.retain_freed_memory,
                log_level=s.log_level,
                log_format=s.log_format,
            )
            self.processes.append(process)
            process.start()

    def _process_of_this_thread(self) -> InferenceProcess:
        process = getattr(self._bound, "process", None)
        if process is None:
            with self._bind_lock:
                process = self.processes[self._next_process % len(self.processes)]
                self._next_process += 1
            self._bound.process = process
        return process

    async def warm_up(self) -> None:
        """Wait for the inference processes, then two full batches through the whole batching path (prepare, queue,
        predict); then ready."""
        try:
            for process in self.processes:  # each has loaded the model and warmed up on its own
                await asyncio.to_thread(process.wait_ready)
            if self.settings.warmup:
                image = pipeline.warmup_image()
                deadline = time.monotonic() + max(self.settings.request_timeout_s, 300.0)
                prepared = await self.in_pool(pipeline.prepare, self.model, image, self.config(), deadline=deadline)
                # a full batch, so that the batcher closes it at once instead of waiting max_delay for more; twice,
                # since the batcher refuses a job its deadline cannot fit only once it has two speed measurements
                copies = min(self.settings.max_batch_size, self.settings.max_queue)
                for _ in range(2):
                    await asyncio.gather(
                        *(self.batcher.submit(prepared, prepared.key, prepared.pixels, deadline) for _ in range(copies))
                    )
            if self.state != "warming up":  # shut down meanwhile
                return
            self.state = "ready"
            self.metrics.ready.set(1)
            log.info("ready: %s on %s (%s)", self.model_info["weights"], self.model.device, self.precision)
        except Exception:
            self.state = "failed: the warm-up pass raised an error (see the service log)"
            log.exception("warm-up failed; /readyz stays 503")

    def begin_drain(self) -> None:
        """The process is stopping: ``/readyz`` answers 503 from now on; requests are still served."""
        self.draining = True
        self.metrics.ready.set(0)

    def shutdown(self) -> None:
        self.state = "shutting down"
        self.metrics.ready.set(0)
        if self.batcher is not None:
            self.batcher.stop(timeout_s=self.settings.request_timeout_s)
        for process in self.processes:
            process.close()
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
        if self._threads_before:
            torch.set_num_threads(self._threads_before)
        if self._switch_interval_before is not None:
            sys.setswitchinterval(self._switch_interval_before)

    @property
    def ready(self) -> bool:
        return self.state == "ready" and self.batcher is not None and self.batcher.running

    # ------------------------------------------------------------------------------------------------- steps
    def config(self, **options) -> ExtractConfig:
        """Extraction options of a request on top of the defaults, with the server's precision."""
        return ExtractConfig(precision=self.precision).replace(**options)

    async def in_pool(self, fn, *args, deadline: float):
        """Run ``fn(*args)`` in the worker pool, at most until ``deadline`` (504 after)."""
        loop = asyncio.get_running_loop()
        try:
            return await asyncio.wait_for(
                # the request's context (its request id for log lines) goes with the work into the pool
                loop.run_in_executor(self.pool, contextvars.copy_context().run, fn, *args),
                timeout=max(deadline - time.monotonic(), 0.0),
            )
        except TimeoutError:
            raise DeadlineExceeded("the request deadline passed while decoding or encoding") from None

    def check_header(self, data: bytes, content_type: str | None, config: ExtractConfig) -> tuple[str, int, int, int]:
        """Every check an image allows before its pixels are decoded: declared type, format, the byte, pixel and side
        limits, and its network inputs (all scales, after ``resize``) against ``max_batch_pixels``. Returns
        ``(media_type, width, height)`` of the header and the network inputs' pixels (bounded work: fit for the
        event loop)."""
        check_declared_type(content_type)
        kind, width, height = read_header(data, self.limits)
        check_input_budget(width, height, config.resize, self.settings.max_batch_pixels)
        pixels = network_input_pixels(width, height, config.resize, config.scales)
        self._check_scales_budget(pixels, config)
        return kind, width, height, pixels

    def decode_and_prepare(
        self,
        data: bytes,
        content_type: str | None,
        config: ExtractConfig,
        header: tuple[str, int, int, int] | None = None,
    ) -> pipeline.Prepared:
        """Worker-pool (or inference-thread) step: bytes -> pixels -> padded network input; ``header``: what
        :meth:`check_header` returned for these bytes (else it runs here)."""
        header = header or self.check_header(data, content_type, config)
        return pipeline.decode_and_prepare(self.model, data, header, config)

    def _check_scales_budget(self, pixels: int, config: ExtractConfig) -> None:
        """413 when the network inputs of an image's scales, together, exceed ``max_batch_pixels``."""
        if pixels > self.settings.max_batch_pixels:
            raise ImageError(
                413,
                f"multi-scale network inputs of {pixels} pixels in all (scales {list(config.scales)}) exceed "
                f"max_batch_pixels={self.settings.max_batch_pixels}; ask for a smaller resize or fewer scales",
            )

    def _decode_and_predict(self, item: EncodedImage) -> tuple[glfeat.Features, float] | Exception:
        """Inference-thread step of an :class:`EncodedImage` (in this thread's process, if any): its features and
        the seconds its decoding took, or the error that refuses it (its job fails alone)."""
        if self.processes:
            return self._process_of_this_thread().run(item.data, item.config, item.header)
        return pipeline.decode_and_predict(self.model, item.data, item.header, item.config)

    def _predict(self, items: list[pipeline.Prepared] | list[EncodedImage]):
        if isinstance(items[0], EncodedImage):  # a group holds one key: all encoded or all prepared
            return (self._decode_and_predict(item) for item in items)
        workers = max(1, self.inference_workers // self.consumers)
        if workers == 1 and self.network_batch_size == 1:
            # one network call per image on this thread: each image's features go out as soon as they exist
            return (pipeline.predict(self.model, [item], 1, 1)[0] for item in items)
        return pipeline.predict(self.model, items, workers, self.network_batch_size)

    async def extract_all(
        self,
        images: list[tuple[bytes, str | None]],
        config: ExtractConfig,
        deadline: float,
        label: str,
        per_item: bool = False,
    ) -> list[tuple[glfeat.Features, dict[str, float]] | wire.ItemError]:
        """Several images at once (batched with each other and with other requests), results in order.

        The first failure is raised, its message prefixed by ``label.format(index)``; with ``per_item``, each
        failure takes its image's place instead, as a :class:`wire.ItemError` with the status that image alone would
        have had (its index apart from the message)."""
        outcomes = await asyncio.gather(
            *(self.extract(data, ctype, config, deadline) for data, ctype in images), return_exceptions=True
        )

        def item_error(exc: Exception, index: int) -> wire.ItemError:
            if isinstance(exc, ImageError | ServiceError):
                return wire.ItemError(exc.status, exc.detail, index)
            if isinstance(exc, DeadlineExceeded):
                return wire.ItemError(504, str(exc), index)
            if isinstance(exc, Overloaded | NotRunning):
                return wire.ItemError(503, str(exc), index)
            log.error("image %d of a batch failed", index, exc_info=exc)  # a fault of the service: traceback to the log
            return wire.ItemError(500, "internal server error", index)

        for i, outcome in enumerate(outcomes):
            if isinstance(outcome, BaseException):
                if per_item and isinstance(outcome, Exception):
                    outcomes[i] = item_error(outcome, i)
                    continue
                if hasattr(outcome, "detail"):
                    outcome.detail = f"{label.format(i)}: {outcome.detail}"
                raise outcome
        return outcomes

    async def extract(
        self, data: bytes, content_type: str | None, config: ExtractConfig, deadline: float
    ) -> tuple[glfeat.Features, dict[str, float]]:
        """One image: decode + prepare (in the pool, or on the inference thread that runs it), batch + predict.
        Returns numpy features and timings."""
        start = time.monotonic()
        if self.decode_on_inference:  # the header's checks on the event loop: every refusal before the queue
            header = self.check_header(data, content_type, config)
            _, width, height, pixels = header
            # grouped by network input size, as prepared images are (stored orientation: only the grouping differs)
            key = (ENCODED, pipeline.network_input_size(width, height, config.resize))
            done = await self.batcher.submit(EncodedImage(data, content_type, config, header), key, pixels, deadline)
            features, decode_s = done.value
            timings = {
                "decode_ms": decode_s * 1e3,
                "queue_ms": done.queue_s * 1e3,
                "inference_ms": (done.inference_s - decode_s) * 1e3,
            }
        else:
            prepared = await self.in_pool(self.decode_and_prepare, data, content_type, config, deadline=deadline)
            decoded = time.monotonic()
            done = await self.batcher.submit(prepared, prepared.key, prepared.pixels, deadline)
            features = done.value
            timings = {
                "decode_ms": (decoded - start) * 1e3,
                "queue_ms": done.queue_s * 1e3,
                "inference_ms": done.inference_s * 1e3,
            }
        self.metrics.keypoints.observe(len(features))
        return features, timings
