"""HTTP clients of the GLFeat service: :class:`GLFeatClient` (blocking, thread-safe) and :class:`AsyncGLFeatClient`.

Both speak the wire format of :mod:`glfeat_contract.wire`, spread requests over one or more servers (a fleet of GPU
servers behind no load balancer: each request goes to the reachable server with the fewest requests in flight), and
retry with exponential backoff on 502/503/504 and on connection errors. A server that answers 503 with
``Retry-After`` is left alone for that long while the others take its requests; with nowhere else to go, the client
waits that long. Errors are the classes of :mod:`glfeat_client.errors`.

Example::

    client = GLFeatClient("http://gpu0:8000", "http://gpu1:8000")
    f = client.extract("photo.jpg", max_keypoints=2048)          # Features: keypoints (N, 2), descriptors (N, D)
    m = client.match(f, client.extract("other.jpg"), ratio=0.9)  # MatchResult: matches (M, 2)
    client.extract_many("images/", "features.h5", resize=1024)   # hloc features.h5, resumable
"""

from __future__ import annotations

import asyncio
import random
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import httpx

from glfeat_contract import wire

from .errors import (
    RETRY_STATUSES,
    GLFeatError,
    ResponseError,
    ServiceError,
    TransportError,
    error_for,
)
from .images import ImageSource, Upload, downscaled_upload, map_back, to_upload
from .options import ExtractOptions, MatchOptions, split_options

T = TypeVar("T")

#: One image's features (numpy arrays): the wire format's result class.
Features = wire.ExtractResult

DEFAULT_TIMEOUT_S = 60.0
#: Requests in flight per server when ``GET /info`` cannot say: enough to fill a batch of 8 twice over.
DEFAULT_CONCURRENCY = 16


@dataclass(frozen=True)
class RetryPolicy:
    """When and how long to wait before sending a request again.

    Attempt ``k`` (1-based) that failed with a retryable error waits ``backoff_s * 2**(k-1)`` seconds (at most
    ``max_backoff_s``, +/- ``jitter`` of it), or the server's ``Retry-After`` if that is longer (at most
    ``max_retry_after_s``), unless another server is free at once.

    Attributes:
        attempts: requests sent at most for one call (1: no retry).
        backoff_s: the first wait.
        max_backoff_s: the longest exponential wait.
        max_retry_after_s: the longest ``Retry-After`` honoured.
        jitter: relative random spread of each wait, so that many clients do not come back at once.
        statuses: HTTP statuses retried.
        retry_connection_errors: retry when no answer came (refused, reset, timeout).
    """

    attempts: int = 6
    backoff_s: float = 0.2
    max_backoff_s: float = 10.0
    max_retry_after_s: float = 60.0
    jitter: float = 0.2
    statuses: frozenset[int] = RETRY_STATUSES
    retry_connection_errors: bool = True

    def __post_init__(self):
        if isinstance(self.attempts, bool) or not isinstance(self.attempts, int) or self.attempts < 1:
            raise ValueError(f"attempts must be an int >= 1, got {self.attempts!r}")
        for name in ("backoff_s", "max_backoff_s", "max_retry_after_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 <= self.jitter < 1:
            raise ValueError(f"jitter must be in [0, 1), got {self.jitter!r}")

    def backoff(self, attempt: int, rng: random.Random) -> float:
        base = min(self.max_backoff_s, self.backoff_s * 2 ** (attempt - 1))
        return base * (1.0 + self.jitter * (2.0 * rng.random() - 1.0))


NO_RETRY = RetryPolicy(attempts=1)


# ------------------------------------------------------------------------------------------------- server pool
@dataclass
class _Server:
    url: str
    in_flight: int = 0
    available_at: float = 0.0  # time.monotonic() before which it is left alone (Retry-After, connection failure)
    failures: int = 0
    sent: int = 0


class ServerPool:
    """The servers of a client and how busy each is; thread-safe (the async client shares the same code).

    A request goes to the server with the fewest requests in flight among those available now (ties in turn). A
    server that refused a connection is left alone for 0.5 s, doubling with each further failure up to 30 s; one
    that answered 503 for as long as its ``Retry-After`` says.
    """

    def __init__(self, urls: Sequence[str]):
        if isinstance(urls, str):
            urls = [urls]
        cleaned = [u.rstrip("/") for u in urls]
        if not cleaned:
            raise ValueError("give at least one server URL, e.g. http://127.0.0.1:8000")
        for u in cleaned:
            if not u.startswith(("http://", "https://")):
                raise ValueError(f"a server URL starts with http:// or https://, got {u!r}")
        if len(set(cleaned)) != len(cleaned):
            raise ValueError(f"server URLs repeat: {cleaned}")
        self.servers = [_Server(u) for u in cleaned]
        self._lock = threading.Lock()
        self._turn = 0

    @property
    def urls(self) -> list[str]:
        return [s.url for s in self.servers]

    def get(self, url: str) -> _Server:
        """The server of that base URL; ValueError (listing them) for another."""
        for s in self.servers:
            if s.url == url.rstrip("/"):
                return s
        raise ValueError(f"{url!r} is not one of this client's servers: {self.urls}")

    def choose(self) -> tuple[_Server, float]:
        """The server for the next request and how long to wait before sending it (0 when one is available)."""
        now = time.monotonic()
        with self._lock:
            n = len(self.servers)
            order = [self.servers[(self._turn + i) % n] for i in range(n)]
            self._turn = (self._turn + 1) % n
            ready = [s for s in order if s.available_at <= now]
            if ready:
                server = min(ready, key=lambda s: s.in_flight)  # min keeps the first of equals: in turn
                return server, 0.0
            server = min(order, key=lambda s: s.available_at)
            return server, server.available_at - now

    def begin(self, server: _Server) -> None:
        with self._lock:
            server.in_flight += 1
            server.sent += 1

    def end(self, server: _Server, *, ok: bool = True, down: bool = False, retry_after: float | None = None):
        with self._lock:
            server.in_flight -= 1
            now = time.monotonic()
            if down:
                server.failures += 1
                server.available_at = now + min(30.0, 0.5 * 2 ** (server.failures - 1))
            elif retry_after is not None:
                server.available_at = max(server.available_at, now + retry_after)
            elif ok:
                server.failures = 0


# ------------------------------------------------------------------------------------------------------ calls
@dataclass
class _Call:
    """One request, whatever the server: sent again unchanged on a retry."""

    method: str
    path: str
    parse: Callable[[httpx.Response], Any]
    params: dict[str, str] = field(default_factory=dict)
    content: bytes | None = None
    files: dict | None = None
    headers: dict[str, str] = field(default_factory=dict)
    retry: bool = True


def _retry_after(response: httpx.Response) -> float | None:
    value = response.headers.get("retry-after")
    if value is None:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        return None  # an HTTP date: not sent by this service


def _error(response: httpx.Response) -> ServiceError:
    detail: Any = response.text[:500]
    try:
        body = response.json()
        if isinstance(body, dict) and "detail" in body:
            detail = body["detail"]
    except ValueError:
        pass
    return error_for(response.status_code, detail, _retry_after(response), str(response.request.url))


def _wire_body(response: httpx.Response) -> tuple[bytes, str]:
    fmt = wire.format_of(response.headers.get("content-type"))
    if fmt is None:
        raise ResponseError(
            f"{response.request.url}: expected a wire-format body, got {response.headers.get('content-type')!r}"
        )
    return response.content, fmt


def _parse_with(decode: Callable[[bytes, str], T]) -> Callable[[httpx.Response], T]:
    def parse(response: httpx.Response) -> T:
        body, fmt = _wire_body(response)
        try:
            return decode(body, fmt)
        except wire.WireError as err:
            raise ResponseError(f"{response.request.url}: {err}") from None

    return parse


def _json(response: httpx.Response) -> Any:
    try:
        return response.json()
    except ValueError:
        raise ResponseError(f"{response.request.url}: expected JSON, got {response.text[:200]!r}") from None


def _options(options: ExtractOptions | None, kwargs: dict[str, Any]) -> ExtractOptions:
    extract_kw, match_kw = split_options(kwargs)
    if match_kw:
        raise TypeError(f"{sorted(match_kw)} are match options, not extraction options")
    return (options or ExtractOptions()).replace(**extract_kw) if extract_kw else (options or ExtractOptions())


def _prepare(image: ImageSource, options: ExtractOptions) -> Upload:
    if options.downscale_upload:
        return downscaled_upload(image, options.resize)
    return to_upload(image)


def _finish(features: Features, upload: Upload) -> Features:
    """Keypoints of a client-downscaled upload back in pixels of the original image."""
    if upload.scale is None:
        return features
    features.keypoints = map_back(features.keypoints, upload.scale)
    features.image_size = upload.original_size
    return features


def _extract_call(upload: Upload, options: ExtractOptions) -> _Call:
    # a client-downscaled image has exactly ``resize`` as its long edge: the server's resize is then a no-op, and a
    # smaller image is still enlarged by the server as it would be without downscale_upload
    return _Call(
        "POST",
        "/extract",
        _parse_with(wire.decode_extract),
        params=options.query(),
        content=upload.data,
        headers={"content-type": upload.content_type, "accept": wire.MSGPACK},
    )


def _batch_call(uploads: list[Upload], options: ExtractOptions) -> _Call:
    return _Call(
        "POST",
        "/extract/batch",
        _parse_with(wire.decode_batch),
        params=options.query(),
        content=wire.encode_images([u.data for u in uploads]),
        headers={"content-type": wire.MSGPACK, "accept": wire.MSGPACK},
    )


def _match_features_call(f0: Features, f1: Features, options: MatchOptions) -> _Call:
    return _Call(
        "POST",
        "/match",
        _parse_with(wire.decode_match),
        params=options.query(),
        content=wire.encode_match_request(f0, f1),
        headers={"content-type": wire.MSGPACK, "accept": wire.MSGPACK},
    )


def _match_images_call(u0: Upload, u1: Upload, eopts: ExtractOptions, mopts: MatchOptions) -> _Call:
    return _Call(
        "POST",
        "/match",
        _parse_with(wire.decode_match),
        # descriptor_dtype concerns extract responses only: /match answers with matches
        params={**{k: v for k, v in eopts.query().items() if k != "descriptor_dtype"}, **mopts.query()},
        files={"image0": ("image0", u0.data, u0.content_type), "image1": ("image1", u1.data, u1.content_type)},
        headers={"accept": wire.MSGPACK},
    )


def _is_features(x) -> bool:
    return isinstance(x, wire.ExtractResult)


class _Base:
    """What the blocking and the async client share: servers, retry decisions, request construction."""

    def __init__(
        self,
        urls: Sequence[str],
        *,
        timeout: float | httpx.Timeout = DEFAULT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
        headers: Mapping[str, str] | None = None,
        seed: int | None = None,
    ):
        self.pool = ServerPool(urls)
        self.retry = retry or RetryPolicy()
        self.timeout = (
            timeout if isinstance(timeout, httpx.Timeout) else httpx.Timeout(timeout, connect=min(10.0, timeout))
        )
        self.headers = dict(headers or {})
        self._rng = random.Random(seed)
        self._rng_lock = threading.Lock()

    @property
    def urls(self) -> list[str]:
        return self.pool.urls

    def __repr__(self) -> str:
        return f"{type(self).__name__}({', '.join(map(repr, self.urls))})"

    def _outcome(self, call: _Call, server: _Server, attempt: int, response=None, exc=None):
        """``(result, error, wait)``: the parsed result, or the error and whether to retry after ``wait`` s."""
        if exc is not None:
            self.pool.end(server, down=True)
            err = TransportError(f"{call.method} {server.url}{call.path}: {type(exc).__name__}: {exc}")
            retry = self.retry.retry_connection_errors and call.retry
            return None, err, self._wait(attempt) if retry else None
        if response.is_success:
            self.pool.end(server, ok=True)
            return call.parse(response), None, None
        err = _error(response)
        retryable = call.retry and response.status_code in self.retry.statuses
        ra = None if err.retry_after is None else min(err.retry_after, self.retry.max_retry_after_s)
        self.pool.end(server, ok=False, retry_after=ra if retryable else None)
        return None, err, self._wait(attempt) if retryable else None

    def _wait(self, attempt: int) -> float | None:
        if attempt >= self.retry.attempts:
            return None
        with self._rng_lock:
            return self.retry.backoff(attempt, self._rng)

    def _request_kwargs(self, call: _Call, server: _Server) -> dict[str, Any]:
        return {
            "method": call.method,
            "url": server.url + call.path,
            "params": call.params or None,
            "content": call.content,
            "files": call.files,
            "headers": {**self.headers, **call.headers},
            "timeout": self.timeout,
        }

    @staticmethod
    def _concurrency_from(infos: list[dict | None]) -> int:
        total = 0
        for info in infos:
            batching = (info or {}).get("batching") or {}
            size, queue = batching.get("max_batch_size"), batching.get("max_queue")
            if isinstance(size, int) and size > 0:
                # two batches per server: one running, one gathering, so the batcher never waits on the network
                n = 2 * size
                total += min(n, queue - 1) if isinstance(queue, int) and queue > 1 else n
            else:
                total += DEFAULT_CONCURRENCY
        return max(1, total)


# ------------------------------------------------------------------------------------------------ blocking client
class GLFeatClient(_Base):
    """A blocking client; thread-safe (one connection pool shared by all threads). Use it as a context manager or
    call :meth:`close`.

    Args:
        *urls: one or more server base URLs (``http://host:port``), or one list of them.
        timeout: seconds per request attempt (or an ``httpx.Timeout``).
        retry: the :class:`RetryPolicy` (``NO_RETRY`` to fail at once).
        headers: extra headers on every request (e.g. an auth token for a proxy in front).
        max_connections: the connection pool's size (at least the concurrency you use).
        seed: seed of the backoff jitter (reproducible waits).
    """

    def __init__(
        self,
        *urls: str | Sequence[str],
        timeout: float | httpx.Timeout = DEFAULT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
        headers: Mapping[str, str] | None = None,
        max_connections: int = 128,
        seed: int | None = None,
    ):
        super().__init__(_flatten(urls), timeout=timeout, retry=retry, headers=headers, seed=seed)
        limits = httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections)
        self._http = httpx.Client(limits=limits, trust_env=False)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> GLFeatClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _send(self, call: _Call, server_url: str | None = None):
        attempt = 0
        while True:
            attempt += 1
            if server_url is None:
                server, wait = self.pool.choose()
                if wait > 0:
                    time.sleep(wait)
            else:
                server = self.pool.get(server_url)
            self.pool.begin(server)
            try:
                response = self._http.request(**self._request_kwargs(call, server))
            except httpx.TransportError as exc:
                result, err, backoff = self._outcome(call, server, attempt, exc=exc)
            except BaseException:
                self.pool.end(server, ok=False)
                raise
            else:
                result, err, backoff = self._outcome(call, server, attempt, response=response)
            if err is None:
                return result
            if backoff is None:
                err.attempts = attempt
                raise err
            time.sleep(backoff)

    # -------------------------------------------------------------------------------------------- endpoints
    def extract(self, image: ImageSource, options: ExtractOptions | None = None, **kwargs) -> Features:
        """Keypoints and descriptors of one image (a path, encoded bytes, or a (H, W[, 3]) uint8 array).

        Options are an :class:`ExtractOptions` and/or its fields as keywords (``max_keypoints=2048``). Keypoints
        are (x, y) in pixels of the original image as displayed (EXIF orientation applied).
        """
        opts = _options(options, kwargs)
        upload = _prepare(image, opts)
        return _finish(self._send(_extract_call(upload, opts)), upload)

    def extract_batch(self, images: Sequence[ImageSource], options: ExtractOptions | None = None, **kwargs):
        """Several images in one ``/extract/batch`` request (at most the server's ``max_batch_images``); results
        in order. One bad image fails the request: prefer :meth:`extract_many` for folders."""
        opts = _options(options, kwargs)
        uploads = [_prepare(im, opts) for im in images]
        results = self._send(_batch_call(uploads, opts))
        return [_finish(r, u) for r, u in zip(results, uploads, strict=True)]

    def extract_many(
        self,
        images,
        out=None,
        options: ExtractOptions | None = None,
        *,
        root=None,
        concurrency: int | None = None,
        progress: bool = True,
        on_error: str = "skip",
        overwrite: bool = False,
        on_result: Callable[[str, Features], None] | None = None,
        **kwargs,
    ):
        """Many images with bounded concurrency, optionally into an hloc ``features.h5`` (resumable).

        Args:
            images: a folder (every image under it; names are paths relative to it), a list of paths (names relative
                to ``root``, else file names), or a mapping name -> image (path, bytes or array).
            out: None to return the features, or the path of an hloc ``features.h5`` to write (see
                :class:`glfeat_client.hloc.FeaturesWriter`): names already in it are skipped, so an interrupted
                run continues where it stopped; results are written by this thread alone, one image at a time.
            options, **kwargs: extraction options (as :meth:`extract`).
            concurrency: requests in flight; default from each server's ``GET /info`` (two batches' worth per
                server, so that the server's batcher always has a full batch waiting).
            progress: show a tqdm progress bar (stderr).
            on_error: ``"skip"``: an image the service rejects (400/413/415/422) is reported and the rest goes on;
                ``"raise"``: stop at the first. Servers that stay unreachable or overloaded past the retries stop
                the run either way (what was written stays written).
            overwrite: start ``out`` afresh instead of continuing it.
            on_result: called with ``(name, features)`` after each image is stored (in the caller's thread).

        Returns:
            ``dict[name, Features]`` when ``out`` is None, else an :class:`glfeat_client.batch.ExtractReport`.
        """
        from . import batch

        opts = _options(options, kwargs)
        jobs = batch.resolve_images(images, root)
        if concurrency is None:
            concurrency = self.default_concurrency()
        return batch.run_threaded(
            lambda src: self.extract(src, opts), jobs, out, opts, concurrency, progress, on_error, overwrite, on_result
        )

    def match(
        self, a, b, options: MatchOptions | None = None, *, extract_options: ExtractOptions | None = None, **kwargs
    ):
        """Matches between two images or two feature sets (:class:`Features`, e.g. from :meth:`extract`).

        Two images go in one multipart request (extraction options apply to both); two feature sets as msgpack; an
        image with a feature set is extracted first. Keywords may be match or extraction options.

        Returns:
            :class:`glfeat_contract.wire.MatchResult`: matches (M, 2) index pairs, match_scores (M,), and with
            ``geometry`` the model matrix and inlier mask.
        """
        extract_kw, match_kw = split_options(kwargs)
        eopts = (extract_options or ExtractOptions()).replace(**extract_kw)
        mopts = (options or MatchOptions()).replace(**match_kw)
        if not _is_features(a) and not _is_features(b) and not eopts.downscale_upload:
            return self._send(_match_images_call(to_upload(a), to_upload(b), eopts, mopts))
        f0 = a if _is_features(a) else self.extract(a, eopts)
        f1 = b if _is_features(b) else self.extract(b, eopts)
        return self._send(_match_features_call(f0, f1, mopts))

    def info(self, url: str | None = None) -> dict:
        """``GET /info`` of ``url`` (one of this client's servers) or of any server."""
        return self._send(_Call("GET", "/info", _json), url)

    def health(self) -> dict[str, str]:
        """Each server's state without retries: ``"ready"``, its not-ready state (e.g. ``"warming up"``), or
        ``"unreachable"``."""
        out = {}
        for s in self.pool.servers:
            try:
                r = self._http.get(s.url + "/readyz", timeout=self.timeout, headers=self.headers)
                out[s.url] = "ready" if r.status_code == 200 else str(_safe_json(r).get("status", r.status_code))
            except httpx.TransportError:
                out[s.url] = "unreachable"
        return out

    def wait_ready(self, timeout_s: float = 120.0, every_s: float = 0.2) -> None:
        """Block until every server is ready.

        Raises:
            TransportError: not all ready within ``timeout_s`` (the message lists each state).
        """
        end = time.monotonic() + timeout_s
        while True:
            states = self.health()
            if all(v == "ready" for v in states.values()):
                return
            if time.monotonic() >= end:
                raise TransportError(f"servers not ready after {timeout_s:g} s: {states}")
            time.sleep(every_s)

    def default_concurrency(self) -> int:
        """Requests in flight that keep every server's batcher full (from each ``GET /info``)."""
        infos = []
        for s in self.pool.servers:
            try:
                infos.append(self._send(_Call("GET", "/info", _json, retry=False), s.url))
            except GLFeatError:
                infos.append(None)
        return self._concurrency_from(infos)


# ----------------------------------------------------------------------------------------------------- async client
class AsyncGLFeatClient(_Base):
    """The asyncio twin of :class:`GLFeatClient` (same arguments, same methods, awaited). Use ``async with`` or
    ``await client.aclose()``."""

    def __init__(
        self,
        *urls: str | Sequence[str],
        timeout: float | httpx.Timeout = DEFAULT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
        headers: Mapping[str, str] | None = None,
        max_connections: int = 128,
        seed: int | None = None,
    ):
        super().__init__(_flatten(urls), timeout=timeout, retry=retry, headers=headers, seed=seed)
        limits = httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections)
        self._http = httpx.AsyncClient(limits=limits, trust_env=False)

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncGLFeatClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def _send(self, call: _Call, server_url: str | None = None):
        attempt = 0
        while True:
            attempt += 1
            if server_url is None:
                server, wait = self.pool.choose()
                if wait > 0:
                    await asyncio.sleep(wait)
            else:
                server = self.pool.get(server_url)
            self.pool.begin(server)
            try:
                response = await self._http.request(**self._request_kwargs(call, server))
            except httpx.TransportError as exc:
                result, err, backoff = self._outcome(call, server, attempt, exc=exc)
            except BaseException:  # cancelled
                self.pool.end(server, ok=False)
                raise
            else:
                result, err, backoff = self._outcome(call, server, attempt, response=response)
            if err is None:
                return result
            if backoff is None:
                err.attempts = attempt
                raise err
            await asyncio.sleep(backoff)

    async def extract(self, image: ImageSource, options: ExtractOptions | None = None, **kwargs) -> Features:
        """As :meth:`GLFeatClient.extract`."""
        opts = _options(options, kwargs)
        upload = await asyncio.to_thread(_prepare, image, opts)
        return _finish(await self._send(_extract_call(upload, opts)), upload)

    async def extract_batch(self, images: Sequence[ImageSource], options: ExtractOptions | None = None, **kwargs):
        """As :meth:`GLFeatClient.extract_batch`."""
        opts = _options(options, kwargs)
        uploads = await asyncio.to_thread(lambda: [_prepare(im, opts) for im in images])
        results = await self._send(_batch_call(uploads, opts))
        return [_finish(r, u) for r, u in zip(results, uploads, strict=True)]

    async def extract_many(
        self,
        images,
        out=None,
        options: ExtractOptions | None = None,
        *,
        root=None,
        concurrency: int | None = None,
        progress: bool = True,
        on_error: str = "skip",
        overwrite: bool = False,
        on_result: Callable[[str, Features], None] | None = None,
        **kwargs,
    ):
        """As :meth:`GLFeatClient.extract_many` (the h5 file is written from the event loop's thread)."""
        from . import batch

        opts = _options(options, kwargs)
        jobs = batch.resolve_images(images, root)
        if concurrency is None:
            concurrency = await self.default_concurrency()
        return await batch.run_async(
            lambda src: self.extract(src, opts), jobs, out, opts, concurrency, progress, on_error, overwrite, on_result
        )

    async def match(
        self, a, b, options: MatchOptions | None = None, *, extract_options: ExtractOptions | None = None, **kwargs
    ):
        """As :meth:`GLFeatClient.match`."""
        extract_kw, match_kw = split_options(kwargs)
        eopts = (extract_options or ExtractOptions()).replace(**extract_kw)
        mopts = (options or MatchOptions()).replace(**match_kw)
        if not _is_features(a) and not _is_features(b) and not eopts.downscale_upload:
            u0, u1 = await asyncio.to_thread(lambda: (to_upload(a), to_upload(b)))
            return await self._send(_match_images_call(u0, u1, eopts, mopts))
        f0, f1 = await asyncio.gather(
            _ready(a) if _is_features(a) else self.extract(a, eopts),
            _ready(b) if _is_features(b) else self.extract(b, eopts),
        )
        return await self._send(_match_features_call(f0, f1, mopts))

    async def info(self, url: str | None = None) -> dict:
        return await self._send(_Call("GET", "/info", _json), url)

    async def health(self) -> dict[str, str]:
        async def one(s: _Server) -> str:
            try:
                r = await self._http.get(s.url + "/readyz", timeout=self.timeout, headers=self.headers)
            except httpx.TransportError:
                return "unreachable"
            return "ready" if r.status_code == 200 else str(_safe_json(r).get("status", r.status_code))

        states = await asyncio.gather(*(one(s) for s in self.pool.servers))
        return dict(zip(self.urls, states, strict=True))

    async def wait_ready(self, timeout_s: float = 120.0, every_s: float = 0.2) -> None:
        end = time.monotonic() + timeout_s
        while True:
            states = await self.health()
            if all(v == "ready" for v in states.values()):
                return
            if time.monotonic() >= end:
                raise TransportError(f"servers not ready after {timeout_s:g} s: {states}")
            await asyncio.sleep(every_s)

    async def default_concurrency(self) -> int:
        async def one(s: _Server):
            try:
                return await self._send(_Call("GET", "/info", _json, retry=False), s.url)
            except GLFeatError:
                return None

        return self._concurrency_from(list(await asyncio.gather(*(one(s) for s in self.pool.servers))))


async def _ready(value):
    return value


def _safe_json(response: httpx.Response) -> dict:
    try:
        body = response.json()
    except ValueError:
        return {}
    return body if isinstance(body, dict) else {}


def _flatten(urls: Iterable) -> list[str]:
    out: list[str] = []
    for u in urls:
        if isinstance(u, str):
            out.extend(p for p in u.replace(",", " ").split() if p)
        else:
            out.extend(_flatten(u))
    return out
