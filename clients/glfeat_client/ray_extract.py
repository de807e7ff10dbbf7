"""Batch extraction past one machine, on Ray Data: images -> per-worker shards -> one hloc ``features.h5``.

::

    from glfeat_client.ray_extract import InProcess, Service, extract_with_ray

    # service mode: each Ray actor holds a GLFeatClient of the servers
    extract_with_ray("images/", "features.h5", mode=Service(["http://gpu0:8000", "http://gpu1:8000"]), resize=1600)
    # in-process mode: each Ray actor loads GLFeat once (one GPU per actor on a GPU cluster, else CPU actors)
    extract_with_ray("images/", "features.h5", mode=InProcess(), actors=8, resize=1600)

A run, driven from this process (:func:`extract_with_ray`):

1. The output file is opened by :class:`~glfeat_client.hloc.FeaturesWriter`, the writer of ``extract_many``, and
   the shards an earlier run left are merged into it (:class:`ShardMerger`): the images it then holds are done and
   skipped, so a run that was stopped (a killed driver, Ctrl-C, an outage) continues where it stopped.
2. The images left become a Ray Dataset of ``name``/``path`` rows, one block per shard (``shard_size`` images).
3. ``map_batches`` over a pool of ``actors`` :class:`ShardWorker` actors, streaming: each batch is extracted (service
   mode: requests to the service; in-process mode: the library in the actor) and written as one shard, an hloc
   ``features.h5`` written under a temporary name and renamed once complete and on disk, so a killed worker never
   leaves a partial shard; Ray restarts the actor and runs the batch again.
4. Each shard is merged into the output file as soon as its batch is reported, then deleted: the file is the one
   ``extract_many`` writes for the same images and options (datasets, dtypes, attributes), and an image in two
   shards (a batch that ran twice) is stored once.

The shards (``<out>.shards/`` unless told) and the images must be on storage every Ray node sees. Ray is imported
only when a run starts: ``pip install "glfeat-client[ray]"``. The in-process mode runs
``glfeat.in_process:InProcessExtractor`` (the library, installed on every node), which this module names by import
path and imports only inside the actors: the client never imports the library.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import math
import os
import pickle
import shutil
import socket
import uuid
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from glfeat_contract import wire

from .batch import ExtractReport, _per_image, in_threads, resolve_images
from .client import DEFAULT_TIMEOUT_S, RetryPolicy, _flatten
from .errors import GLFeatError
from .hloc import ATTR_MODEL, ATTR_OPTIONS, FeaturesWriter, deferred_signals, list_names
from .options import ExtractOptions, split_options

log = logging.getLogger("glfeat_client")

#: Images per shard (one Ray batch, one block of the job dataset, one file).
DEFAULT_SHARD_SIZE = 64
#: Times a batch runs again on a restarted actor after its worker died; then the run stops (Ray Data's default is
#: forever, which an image that kills its worker, by exhausting its memory say, would make a loop).
BATCH_RETRIES = 3
#: The in-process extractor each actor loads: ``module:Class``, built with ``weights``, ``device``, ``precision`` and
#: ``threads`` keywords; ``extract(source, options)`` returns a :class:`glfeat_contract.wire.ExtractResult`.
IN_PROCESS_EXTRACTOR = "glfeat.in_process:InProcessExtractor"
RAY_MISSING = 'the Ray engine needs Ray Data: pip install "glfeat-client[ray]"'
#: What a worker returns, one row per image of its batch, and the statuses of a row.
ROW_COLUMNS = ("name", "status", "shard", "detail", "error")
WRITTEN, SKIPPED, FAILED, STOPPED = "written", "skipped", "failed", "stopped"
#: The columns a Ray Dataset given as input may hold: ``name``, and the sources in the order they are preferred.
SOURCE_COLUMNS = ("bytes", "image", "path")


# ----------------------------------------------------------------------------------------------------- modes
@dataclass(frozen=True)
class Service:
    """Service mode: each actor holds a :class:`~glfeat_client.GLFeatClient` of ``urls``.

    Attributes:
        urls: the servers (every actor spreads its requests over all of them).
        api_key: the API key; None: ``$GLFEAT_API_KEY`` as each actor sees it (set it on the nodes, or in the Ray
            job's ``runtime_env``, rather than here: a key given here travels in the actors' arguments).
        timeout: seconds per request attempt.
        retry: the client's :class:`~glfeat_client.RetryPolicy`.
        requests: requests in flight per actor; None: enough to keep every server's batcher full (``GET /info``),
            divided among the actors.
        cpus: Ray CPUs reserved per actor (reading files, uploading, writing its shards).
    """

    urls: Sequence[str]
    api_key: str | None = field(default=None, repr=False)
    timeout: float = DEFAULT_TIMEOUT_S
    retry: RetryPolicy = field(default_factory=RetryPolicy)
    requests: int | None = None
    cpus: float = 1.0

    def __post_init__(self) -> None:
        urls = tuple(_flatten([self.urls]))  # "a,b" and ["a", "b"] alike, as GLFeatClient takes them
        if not urls:
            raise ValueError("Service needs at least one server URL")
        object.__setattr__(self, "urls", urls)
        if self.requests is not None and self.requests < 1:
            raise ValueError(f"requests must be >= 1 or None, got {self.requests}")

    def check(self, options: ExtractOptions) -> None:
        """Nothing to refuse: every option is the service's."""

    def default_actors(self, cluster: Mapping[str, float]) -> int:
        return len(self.urls)

    def resources(self, cluster: Mapping[str, float]) -> dict[str, float]:
        return {"num_cpus": self.cpus}

    def open(self, options: ExtractOptions, actors: int) -> tuple[Callable, int]:
        """In an actor: ``(extract(source) -> ExtractResult, requests in flight)``."""
        from .client import GLFeatClient

        client = GLFeatClient(self.urls, timeout=self.timeout, retry=self.retry, api_key=self.api_key)
        requests = self.requests or max(1, math.ceil(client.default_concurrency() / actors))
        return (lambda source: client.extract(source, options)), requests


@dataclass(frozen=True)
class InProcess:
    """In-process mode: each actor loads the model once and extracts its batches itself.

    Attributes:
        weights: a shipped weights name or a checkpoint path (that every node can read).
        precision: the library's compute precision (``float32`` is the exact reference); None: its default.
        gpus: GPUs per actor (0.5: two actors share a GPU, overlapping one's decoding with the other's network);
            None: 1 on a cluster with GPUs, else 0 (CPU actors).
        cpus: Ray CPUs per actor; a CPU actor runs that many torch threads.
        extractor: ``module:Class`` of the extractor (:data:`IN_PROCESS_EXTRACTOR`).
    """

    weights: str = "default"
    precision: str | None = None
    gpus: float | None = None
    cpus: float = 1.0
    extractor: str = IN_PROCESS_EXTRACTOR

    def __post_init__(self) -> None:
        if os.path.isfile(self.weights):  # a checkpoint: the same absolute path on every node
            object.__setattr__(self, "weights", str(Path(self.weights).resolve()))
        if self.gpus is not None and self.gpus < 0:
            raise ValueError(f"gpus must be >= 0 or None, got {self.gpus}")
        if self.cpus <= 0:
            raise ValueError(f"cpus must be > 0, got {self.cpus}")
        if ":" not in self.extractor:
            raise ValueError(f"extractor must be 'module:Class', got {self.extractor!r}")

    def check(self, options: ExtractOptions) -> None:
        if options.downscale_upload:
            raise ValueError("downscale_upload is a service-mode option (nothing is uploaded in-process); leave it off")

    def gpus_per_actor(self, cluster: Mapping[str, float]) -> float:
        return self.gpus if self.gpus is not None else (1.0 if cluster.get("GPU", 0) > 0 else 0.0)

    def default_actors(self, cluster: Mapping[str, float]) -> int:
        gpus = self.gpus_per_actor(cluster)
        if gpus > 0:
            return max(1, int(cluster.get("GPU", 0) / gpus))
        return max(1, int(cluster.get("CPU", 1) / self.cpus))

    def resources(self, cluster: Mapping[str, float]) -> dict[str, float]:
        return {"num_cpus": self.cpus, "num_gpus": self.gpus_per_actor(cluster)}

    def open(self, options: ExtractOptions, actors: int) -> tuple[Callable, int]:
        """In an actor: load the extractor (on the actor's GPU, or the CPU with ``cpus`` threads)."""
        import ray  # in an actor, Ray is there

        gpus = ray.get_runtime_context().get_assigned_resources().get("GPU", 0)
        extractor = _load(self.extractor)(
            weights=self.weights,
            device=None if gpus else "cpu",  # a CPU actor on a GPU node must not take the GPU
            precision=self.precision,
            threads=None if gpus else max(1, int(self.cpus)),
        )
        return (lambda source: extractor.extract(source, options)), 1


Mode = Service | InProcess


def _load(path: str):
    module, _, name = path.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except ImportError as err:
        raise ImportError(
            f"in-process mode runs {path} in every Ray actor: install the glfeat library on every node "
            f"({err}), or give server URLs (service mode)"
        ) from err


# ---------------------------------------------------------------------------------------------------- shards
def default_shard_dir(out: str | os.PathLike) -> Path:
    """Where the shards of ``out`` go unless told: ``<out>.shards/`` beside it."""
    out = Path(out)
    return out.with_name(out.name + ".shards")


class ShardSet:
    """A folder of shards: each one hloc ``features.h5`` holding one batch, complete once named ``*.h5``.

    A shard is written as ``.<stem>.h5.tmp`` and renamed when every image is in it and it is on disk, so the folder
    never holds a partial ``*.h5``: what a killed worker leaves is a temporary, which no reader counts.
    """

    SUFFIX, TEMPORARY = ".h5", ".h5.tmp"

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)

    def files(self) -> list[Path]:
        """The complete shards, sorted by name."""
        return sorted(self.folder.glob("*" + self.SUFFIX)) if self.folder.is_dir() else []

    def write(self, stem: str, results: Iterable[tuple[str, wire.ExtractResult]], options: ExtractOptions) -> Path:
        """Store ``results`` as the shard ``<stem>.h5`` (temporary name, flush, fsync, rename)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        final = self.folder / (stem + self.SUFFIX)
        temporary = self.folder / ("." + stem + self.TEMPORARY)
        with FeaturesWriter(temporary, options=options, overwrite=True) as writer:
            for name, result in results:
                writer.write(name, result)
        with open(temporary, "rb") as f:
            os.fsync(f.fileno())
        os.replace(temporary, final)
        return final

    def remove_temporary(self) -> None:
        """Delete what killed workers left (call it only while no worker of this folder runs)."""
        for path in self.folder.glob(".*" + self.TEMPORARY) if self.folder.is_dir() else []:
            path.unlink(missing_ok=True)

    def clear(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


class ShardMerger:
    """Merges shards into an open :class:`~glfeat_client.hloc.FeaturesWriter`, one shard at a time.

    Each image of a shard that the file does not hold yet is copied by HDF5 itself (``H5Ocopy``: the datasets, bytes,
    dtypes and layout that ``FeaturesWriter`` wrote in the shard, without a round trip through numpy), then the file
    is flushed once per shard, with Ctrl-C / SIGTERM held until it is; reopening drops what an interruption left
    incomplete, as for any ``FeaturesWriter`` file. An image in two shards (a batch that ran twice) is stored once.

    Args:
        writer: the output file, opened with the run's options.
        keep_shards: keep each shard once merged (default: delete it).
    """

    def __init__(self, writer: FeaturesWriter, keep_shards: bool = False):
        self.writer, self.keep_shards = writer, keep_shards

    def merge(self, path: Path) -> list[str]:
        """Merge one complete shard; returns the names it added.

        Raises:
            ValueError: the shard holds features of other options or of another model than the file.
        """
        import h5py

        if not path.is_file():  # merged (and deleted) already
            return []
        names = [n for n in list_names(path) if n not in self.writer]
        with h5py.File(path, "r") as shard, deferred_signals():
            _check_same(shard, self.writer, path)
            file = self.writer.file
            if names and ATTR_MODEL in shard.attrs and ATTR_MODEL not in file.attrs:
                file.attrs[ATTR_MODEL] = shard.attrs[ATTR_MODEL]
            for name in names:
                file.copy(shard[name], file, name=name)
            file.flush()
        self.writer.names.update(names)
        if not self.keep_shards:
            path.unlink()
        return names

    def merge_all(self, shards: ShardSet) -> list[str]:
        """Merge every complete shard of ``shards`` (and remove the folder once it is empty)."""
        added = [name for path in shards.files() for name in self.merge(path)]
        if not self.keep_shards:
            with contextlib.suppress(OSError):
                shards.folder.rmdir()  # only when empty
        return added


def _check_same(shard, writer: FeaturesWriter, path: Path) -> None:
    file = writer.file
    if shard.attrs.get(ATTR_OPTIONS) != file.attrs.get(ATTR_OPTIONS):
        raise ValueError(
            f"shard {path} was written with options {shard.attrs.get(ATTR_OPTIONS)}, {writer.path} with "
            f"{file.attrs.get(ATTR_OPTIONS)}; use the same options, or remove {path.parent} (overwrite)"
        )
    have, model = file.attrs.get(ATTR_MODEL), shard.attrs.get(ATTR_MODEL)
    if have is not None and model is not None and have != model:
        raise ValueError(f"shard {path} holds features of model {model}, but {writer.path} holds features of {have}")


def merge_shards(
    shard_dir: str | os.PathLike,
    out: str | os.PathLike,
    options: ExtractOptions | None = None,
    *,
    keep_shards: bool = False,
) -> list[str]:
    """Merge the complete shards of ``shard_dir`` into the hloc ``features.h5`` ``out`` (resumable: names already
    in ``out`` are skipped, so a merge that was stopped is continued by running it again). :func:`extract_with_ray`
    merges as the shards come; this is for shards left by a run that did not finish.

    Args:
        options: the run's options (checked against every shard and ``out``); None: those of the first shard.
        keep_shards: keep each shard after merging it (default: delete it, and the folder once empty).

    Returns:
        The names added to ``out``, in merge order.
    """
    shards = ShardSet(shard_dir)
    files = shards.files()
    if not files:
        return []
    if options is None:
        from .hloc import read_options

        options = read_options(files[0])
    with _features_file(out, options, overwrite=False) as writer:
        return ShardMerger(writer, keep_shards).merge_all(shards)


@contextlib.contextmanager
def _features_file(out: Path, options: ExtractOptions, overwrite: bool):
    """The output's :class:`FeaturesWriter`; a file this call created is removed again when nothing was stored in it
    (as ``extract_many`` does), also after an error."""
    fresh = overwrite or not Path(out).exists()
    writer = FeaturesWriter(out, options=options, overwrite=overwrite)
    try:
        yield writer
    finally:
        writer.close()
        if fresh and not writer.names:
            Path(out).unlink(missing_ok=True)


# ---------------------------------------------------------------------------------------------------- worker
def _rows(batch: Mapping[str, Any], root: str | None) -> list[tuple[str, Any]]:
    """``(name, source)`` of each row of a batch: ``name`` (else the ``path`` relative to ``root``, else its file
    name) and the first of ``bytes``, ``image``, ``path``."""
    column = next((c for c in SOURCE_COLUMNS if c in batch), None)
    if column is None:
        raise ValueError(f"image rows need one of the columns {SOURCE_COLUMNS} (got {sorted(batch)})")
    if "name" in batch:
        names = [str(n) for n in batch["name"]]
    elif "path" in batch:
        names = [_name_of(str(p), root) for p in batch["path"]]
    else:
        raise ValueError(f"rows without a 'path' column need a 'name' column (got {sorted(batch)})")
    return list(zip(names, list(batch[column]), strict=True))


def _name_of(path: str, root: str | None) -> str:
    if root is None:
        return Path(path).name
    return Path(os.path.relpath(path, root)).as_posix()


def extract_jobs(
    extract: Callable, jobs: Sequence[tuple[str, Any]], requests: int
) -> tuple[list[tuple[str, wire.ExtractResult]], dict[str, str], GLFeatError | None]:
    """Extract ``jobs`` with ``requests`` in flight.

    Returns:
        ``(results in job order, name -> reason of each image that failed alone, the error that stopped the rest)``:
        an error of one image (400, 413, an unreadable file, ...) fails that image, as in ``extract_many``; a
        :class:`GLFeatError` that is not (servers unreachable past the retries, 401, ...) stops the batch.
    """
    results: dict[str, wire.ExtractResult] = {}
    failed: dict[str, str] = {}

    def handle(job, future) -> None:
        exc = future.exception()
        if exc is None:
            results[job[0]] = future.result()
            return
        reason = _per_image(exc)
        if reason is None:
            raise exc
        log.warning("skipped %s: %s", job[0], reason)
        failed[job[0]] = reason

    stop = None
    try:
        in_threads(jobs, requests, lambda job: extract(job[1]), handle, name="glfeat-ray")
    except GLFeatError as exc:
        stop = exc
    return [(n, results[n]) for n, _ in jobs if n in results], failed, stop


class ShardWorker:
    """The callable class of the actor pool: extracts one batch per call and writes it as one shard.

    Each call returns one row per image (:data:`ROW_COLUMNS`): ``name``, ``status`` (written, skipped, failed or
    stopped), ``shard`` (the file it was written to), ``detail`` (why it failed) and ``error`` (the pickled error that
    stopped the batch, on its stopped rows; it is raised in the driver as it was raised here).
    """

    def __init__(
        self,
        mode: Mode,
        options: ExtractOptions,
        shard_dir: str,
        actors: int,
        root: str | None = None,
        skip: frozenset[str] = frozenset(),
    ):
        self.extract, self.requests = mode.open(options, actors)
        self.options, self.root, self.skip = options, root, skip
        self.shards = ShardSet(shard_dir)
        # host and pid say which worker wrote a shard; the token keeps a restarted worker's names new
        self.worker_id = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.batches = 0

    def __call__(self, batch: Mapping[str, Any]) -> dict[str, np.ndarray]:
        jobs = _rows(batch, self.root)
        todo = [job for job in jobs if job[0] not in self.skip]
        results, failed, stop = extract_jobs(self.extract, todo, self.requests)
        shard = ""
        if results:
            shard = str(self.shards.write(f"{self.worker_id}-{self.batches:06d}", results, self.options))
            self.batches += 1
        written = {name for name, _ in results}
        error = pickle.dumps(stop) if stop is not None else b""
        rows = []
        for name, _ in jobs:
            if name in self.skip:
                rows.append((name, SKIPPED, "", "", b""))
            elif name in written:
                rows.append((name, WRITTEN, shard, "", b""))
            elif name in failed:
                rows.append((name, FAILED, "", failed[name], b""))
            else:
                rows.append((name, STOPPED, "", str(stop), error))
        columns = zip(*rows, strict=True) if rows else [()] * len(ROW_COLUMNS)
        return {key: np.array(values, dtype=object) for key, values in zip(ROW_COLUMNS, columns, strict=True)}


# ---------------------------------------------------------------------------------------------------- driver
def _import_ray():
    try:
        import ray
        import ray.data
    except ImportError as err:
        raise ImportError(RAY_MISSING) from err
    return ray


@contextlib.contextmanager
def _ray_cluster(ray, address: str | None):
    """The Ray cluster of this process if it has one, else ``ray.init(address)`` (None: ``$RAY_ADDRESS``, a
    running local cluster, else a new local one) until the block ends."""
    if ray.is_initialized():
        yield
        return
    ray.init(address=address)
    try:
        yield
    finally:
        ray.shutdown()


def _job_dataset(ray, images, root, done: set[str], shard_size: int):
    """``(dataset of the rows to do, names skipped, images in all)``; a Ray Dataset input is filtered by the workers
    (``skipped`` and the total are then known at the end)."""
    if isinstance(images, ray.data.Dataset):
        return images, None, None
    jobs = resolve_images(images, root)
    if not all(isinstance(source, str | os.PathLike) for _, source in jobs):
        raise TypeError("the Ray engine reads images from files: give a folder, a list of paths or a Ray Dataset")
    todo = [{"name": name, "path": str(Path(source).resolve())} for name, source in jobs if name not in done]
    skipped = [name for name, _ in jobs if name in done]
    if not todo:
        return None, skipped, len(jobs)
    blocks = math.ceil(len(todo) / shard_size)
    return ray.data.from_items(todo, override_num_blocks=blocks), skipped, len(jobs)


def _run_workers(ray, dataset, mode: Mode, options, shards: ShardSet, actors: int, shard_size: int, skip, root):
    """Stream the dataset through the actor pool; yields the workers' row batches as they finish."""
    cluster = ray.cluster_resources()
    with warnings.catch_warnings():
        # Ray 2.61 deprecates remote arguments of map_batches (removal planned for 2.64) and names no replacement
        # yet for max_task_retries, without which a batch is retried forever
        warnings.filterwarnings("ignore", "`ray_remote_args` is deprecated", DeprecationWarning)
        pipeline = dataset.map_batches(
            ShardWorker,
            fn_constructor_kwargs={
                "mode": mode,
                "options": options,
                "shard_dir": str(shards.folder.resolve()),
                "actors": actors,
                "root": None if root is None else str(Path(root).resolve()),
                "skip": frozenset(skip),
            },
            batch_size=shard_size,
            batch_format="numpy",
            compute=ray.data.ActorPoolStrategy(size=actors),
            max_task_retries=BATCH_RETRIES,
            **mode.resources(cluster),
        )
    yield from pipeline.iter_batches(batch_size=None, batch_format="numpy")


def extract_with_ray(
    images,
    out: str | os.PathLike,
    options: ExtractOptions | None = None,
    *,
    mode: Mode | None = None,
    actors: int | None = None,
    shard_size: int = DEFAULT_SHARD_SIZE,
    shard_dir: str | os.PathLike | None = None,
    root: str | os.PathLike | None = None,
    address: str | None = None,
    progress: bool = True,
    overwrite: bool = False,
    keep_shards: bool = False,
    **kwargs,
) -> ExtractReport:
    """Extract many images on a Ray cluster into one hloc ``features.h5`` (resumable), as ``extract_many`` would.

    Args:
        images: a folder (names: paths relative to it), a list of paths (names relative to ``root``, else file
            names), or a Ray Dataset with a ``bytes`` (encoded file), ``image`` (RGB array) or ``path`` column and
            a ``name`` column (without it, names come from ``path`` as for a list; ``read_binary_files(...,
            include_paths=True)`` gives both).
        out: the ``features.h5`` to write or continue.
        options, **kwargs: extraction options (:class:`ExtractOptions`, presets included).
        mode: :class:`Service` or :class:`InProcess` (the default).
        actors: the actor pool's size; None: one per server (service mode), per GPU or per ``cpus`` CPUs
            (in-process mode).
        shard_size: images per batch and per shard: what a killed worker redoes, and one file per that many images.
        shard_dir: the shards' folder (default ``<out>.shards/``), on storage every node sees.
        root: names of a list of paths (or of a Dataset's ``path`` column) are relative to it.
        address: the Ray cluster (``ray.init(address)``) when this process is not connected to one yet.
        progress: Ray Data's progress bars.
        overwrite: start ``out`` and the shards afresh.
        keep_shards: keep the shards after merging them.

    Returns:
        An :class:`~glfeat_client.batch.ExtractReport`: ``written`` holds the images extracted by this run.

    Raises:
        GLFeatError: the error that stopped a worker (servers unreachable, API key refused...); what was
            extracted is merged first, and a rerun continues.
        ValueError: bad arguments, or ``out`` or the shards hold features of other options.
        ImportError: Ray is not installed.
    """
    extract_kw, match_kw = split_options(kwargs)
    if match_kw:
        raise TypeError(f"{sorted(match_kw)} are match options, not extraction options")
    opts = (options or ExtractOptions()).replace(**extract_kw)
    mode = mode if mode is not None else InProcess()
    mode.check(opts)
    if shard_size < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    if actors is not None and actors < 1:
        raise ValueError(f"actors must be >= 1, got {actors}")
    ray = _import_ray()
    ray.data.DataContext.get_current().enable_progress_bars = progress
    out = Path(out)
    shards = ShardSet(shard_dir if shard_dir is not None else default_shard_dir(out))
    if overwrite:
        shards.clear()
    outcome = _Outcome()
    with _features_file(out, opts, overwrite) as writer:
        merger = ShardMerger(writer, keep_shards)
        merger.merge_all(shards)  # what an earlier run left is done
        shards.remove_temporary()
        try:
            with _ray_cluster(ray, address):
                _extract(ray, images, root, mode, opts, shards, actors or None, shard_size, merger, outcome)
        except Exception:
            merger.merge_all(shards)  # what the workers finished stays done
            raise
        merger.merge_all(shards)  # a shard whose worker was killed after writing it (its batch ran again)
        shards.remove_temporary()
    return outcome.report(out)


def _extract(ray, images, root, mode: Mode, options, shards: ShardSet, actors, shard_size, merger, outcome) -> None:
    """Steps 2 and 3 of a run: the jobs not done yet through the actor pool, each shard merged as it comes."""
    done = set(merger.writer.names)
    dataset, skipped, total = _job_dataset(ray, images, root, done, shard_size)
    outcome.skipped, outcome.total = list(skipped or []), total
    if dataset is None:
        return
    pool = actors or mode.default_actors(ray.cluster_resources())
    skip = done if skipped is None else ()  # a Ray Dataset input: its workers skip what is done
    for batch in _run_workers(ray, dataset, mode, options, shards, pool, shard_size, skip, root):
        for shard in outcome.add(batch):
            merger.merge(Path(shard))


class _Outcome:
    """The workers' rows gathered in the driver, as an :class:`ExtractReport`."""

    def __init__(self):
        self.written: dict[str, None] = {}  # ordered, once each
        self.failed: dict[str, str] = {}
        self.skipped: list[str] = []
        self.total: int | None = None

    def add(self, batch: Mapping[str, np.ndarray]) -> list[str]:
        """Record a batch of rows; returns the shards its images were written to.

        Raises:
            GLFeatError: the error that stopped a worker, as it raised it.
        """
        shards: dict[str, None] = {}
        for name, status, shard, detail, error in zip(*(batch[c] for c in ROW_COLUMNS), strict=True):
            name = str(name)
            if status == WRITTEN:
                self.written[name] = None
                self.failed.pop(name, None)
                shards[str(shard)] = None
            elif status == FAILED and name not in self.written:
                self.failed[name] = str(detail)
            elif status == SKIPPED:
                self.skipped.append(name)
            elif status == STOPPED:
                raise pickle.loads(error)
        return list(shards)

    def report(self, out: Path) -> ExtractReport:
        total = self.total if self.total is not None else len(set(self.written) | set(self.failed) | set(self.skipped))
        return ExtractReport(
            path=out, total=total, written=list(self.written), skipped=self.skipped, failed=dict(self.failed)
        )
