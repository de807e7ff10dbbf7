"""HTTP clients of the GLFeat service: :class:`GLFeatClient` (blocking, thread-safe) and :class:`AsyncGLFeatClient`.

Both speak the wire format of :mod:`glfeat_contract.wire`, spread requests over one or more servers (a fleet of GPU
servers behind no load balancer: each request goes to the reachable server with the fewest requests in flight), and
retry with exponential backoff on 408/429/502/503/504 and on connection errors. A server that answers 429 or 503 with
``Retry-After`` is left alone for that long while the others take its requests; with nowhere else to go, the client
waits that long. A server that refuses connections is probed again about every second (each server on its own), so
work resumes within a second of it coming back; a call gives up on connecting after ``give_up_unreachable_s`` (8 s)
while no server has ever answered, after ``give_up_down_s`` (60 s) once one has. Errors are the classes of
:mod:`glfeat_client.errors`.

Every request carries ``Authorization: Bearer <key>`` when the client has an API key (``api_key=``, else
``$GLFEAT_API_KEY``) and ``X-Request-ID``: one uuid4 hex id per call, the same on each of its retries, which are told
apart by ``X-Request-Attempt`` (1, 2, ...). The errors of a call carry its id (``request_id``, and at the end of the
message), preferring the one the server echoed; the key appears in no repr, log line or error message.

Example::

    client = GLFeatClient("http://gpu0:8000", "http://gpu1:8000")
    f = client.extract("photo.jpg", max_keypoints=2048)          # Features: keypoints (N, 2), descriptors (N, D)
    m = client.match(f, client.extract("other.jpg"), ratio=0.9)  # MatchResult: matches (M, 2)
    client.extract_many("images/", "features.h5", resize=1024)   # hloc features.h5, resumable

How one call goes, the same in both clients: the public method builds a :class:`_Call` (the request, and how its
answer becomes the result: decoding, keypoints mapped back to the original image), and the client's ``_send`` carries
it out by following an :class:`_Exchange`. The exchange does no I/O: it picks the server, tells ``_send`` to sleep or
to send a request, and decides from each answer whether it is the result, worth another attempt after a backoff, or
the error to raise. ``_send`` only does what it is told, with ``httpx.Client`` and ``time.sleep`` in
:class:`GLFeatClient` and with ``httpx.AsyncClient`` and ``asyncio.sleep`` in :class:`AsyncGLFeatClient`.
"""

from __future__ import annotations

import asyncio
import logging
import os
import random
import re
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import httpx

from glfeat_contract import wire

from .batch import resolve_images, run_async, run_threaded
from .errors import (
    API_KEY_ENV,
    RETRY_STATUSES,
    GLFeatError,
    ResponseError,
    ServiceError,
    TransportError,
    Unauthorized,
    error_for,
)
from .images import ImageSource, Upload, downscaled_upload, map_back, to_upload
from .options import ExtractOptions, MatchOptions, split_options

T = TypeVar("T")

log = logging.getLogger("glfeat_client")

#: One image's features (numpy arrays): the wire format's result class.
Features = wire.ExtractResult

DEFAULT_TIMEOUT_S = 60.0
#: Requests in flight per server when ``GET /info`` cannot say: enough to fill a batch of 8 twice over.
DEFAULT_CONCURRENCY = 16
#: A request id the service accepts (and echoes); the client's own are uuid4 hex.
REQUEST_ID = re.compile(r"[A-Za-z0-9._-]{1,128}")
#: An API key as it can travel in a header: printable ASCII, no spaces.
_TOKEN = re.compile(r"[\x21-\x7e]+")


@dataclass(frozen=True)
class RetryPolicy:
    """When and how long to wait before sending a request again.

    Attempt ``k`` (1-based) that failed with a retryable error waits ``backoff_s * 2**(k-1)`` seconds (at most
    ``max_backoff_s``, +/- ``jitter`` of it), or the server's ``Retry-After`` if that is longer (at most
    ``max_retry_after_s``), unless another server is free at once.

    A connection that could not be made (refused, connect timeout, unknown host) is retried by time instead: the
    server is probed again after ``backoff_s``, doubling up to ``max_refused_backoff_s``, for as long as the call
    has been unable to connect for less than ``give_up_unreachable_s`` (no server of the client has answered yet:
    a wrong URL or a service not started fails fast) or ``give_up_down_s`` (an outage or restart of a server that
    answered before). These attempts do not count against ``attempts``.

    Attributes:
        attempts: requests sent at most for one call on retryable answers and failures after connecting
            (1: no retry at all, connection failures included).
        backoff_s: the first wait.
        max_backoff_s: the longest exponential wait.
        max_retry_after_s: the longest ``Retry-After`` honoured.
        jitter: relative random spread of each wait, so that many clients do not come back at once.
        statuses: HTTP statuses retried.
        retry_connection_errors: retry when no answer came (refused, reset, timeout).
        max_refused_backoff_s: the longest wait before probing a server that could not be connected to.
        give_up_unreachable_s: how long a call tries to connect while no server has ever answered.
        give_up_down_s: how long a call tries to connect once some server of the client has answered.
    """

    attempts: int = 6
    backoff_s: float = 0.2
    max_backoff_s: float = 10.0
    max_retry_after_s: float = 60.0
    jitter: float = 0.2
    statuses: frozenset[int] = RETRY_STATUSES
    retry_connection_errors: bool = True
    max_refused_backoff_s: float = 1.0
    give_up_unreachable_s: float = 8.0
    give_up_down_s: float = 60.0

    def __post_init__(self):
        if isinstance(self.attempts, bool) or not isinstance(self.attempts, int) or self.attempts < 1:
            raise ValueError(f"attempts must be an int >= 1, got {self.attempts!r}")
        for name in (
            "backoff_s", "max_backoff_s", "max_retry_after_s", "max_refused_backoff_s", "give_up_unreachable_s",
            "give_up_down_s",
        ):  # fmt: skip
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 <= self.jitter < 1:
            raise ValueError(f"jitter must be in [0, 1), got {self.jitter!r}")

    def backoff(self, attempt: int, rng: random.Random) -> float:
        base = min(self.max_backoff_s, self.backoff_s * 2 ** (attempt - 1))
        return base * (1.0 + self.jitter * (2.0 * rng.random() - 1.0))

    def connect_window(self, reached: bool) -> float:
        """How long a call tries to connect: whether some server of the client has answered decides which limit."""
        return self.give_up_down_s if reached else self.give_up_unreachable_s


NO_RETRY = RetryPolicy(attempts=1)


# ------------------------------------------------------------------------------------------------- server pool
@dataclass
class _Server:
    url: str
    in_flight: int = 0
    available_at: float = 0.0  # time.monotonic() before which it is left alone (Retry-After, connection failure)
    failures: int = 0  # failed probes of the current outage (requests sent after the previous failure was seen)
    sent: int = 0
    reached: bool = False  # it has answered at least once
    down_since: float | None = None  # time.monotonic() of the first failure of the current outage
    announced: bool = False  # the current outage was logged
    failed_at: float = -1.0  # time.monotonic() of the latest failure


class ServerPool:
    """The servers of a client and how busy each is; thread-safe (the async client shares the same code).

    A request goes to the server with the fewest requests in flight among those available now (ties in turn). Each
    server keeps its own standing: one that could not be connected to is left alone for ``policy.backoff_s``,
    doubling with each further failed probe up to ``policy.max_refused_backoff_s`` (a refused connection is cheap
    to try again), and up to ``policy.max_backoff_s`` after other failures (reset, read timeout); one that
    answered 429 or 503 for as long as its ``Retry-After`` says. Failures of requests that were already under way
    when the server was seen failing do not count as further probes. The first failure of an outage logs one
    warning (``cannot reach URL: ...; retrying for N s``), the first answer after it one info line.
    """

    def __init__(self, urls: Sequence[str], policy: RetryPolicy | None = None):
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
        self.policy = policy or RetryPolicy()
        self._lock = threading.Lock()
        self._turn = 0

    @property
    def reached(self) -> bool:
        """Whether any of the servers has answered (an HTTP answer, whatever its status) since this pool began."""
        return any(s.reached for s in self.servers)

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

    def end(
        self,
        server: _Server,
        *,
        ok: bool = True,
        down: bool = False,
        retry_after: float | None = None,
        refused: bool = False,
        sent_at: float | None = None,
        reason: str = "",
        retrying: bool = True,
    ):
        """A request to ``server`` is over: ``down`` when no answer came (``refused``: no connection could be made;
        ``sent_at``: when it was sent; ``reason``: the failure for the log; ``retrying``: whether its call tries
        again), else it answered (``ok``: 2xx)."""
        policy, notice = self.policy, None
        with self._lock:
            server.in_flight -= 1
            now = time.monotonic()
            if down:
                if server.down_since is None:
                    server.down_since = now
                if retrying and not server.announced:
                    server.announced = True
                    window = policy.connect_window(any(s.reached for s in self.servers))
                    notice = (server.url, reason or "no answer", window)
                if sent_at is None or sent_at >= server.failed_at:  # a new probe, not one of a burst already seen
                    server.failures += 1
                server.failed_at = now
                cap = policy.max_refused_backoff_s if refused else policy.max_backoff_s
                wait = min(cap, policy.backoff_s * 2 ** (server.failures - 1))
                server.available_at = max(server.available_at, now + wait)
            elif sent_at is not None or ok or retry_after is not None:  # an HTTP answer
                if server.down_since is not None:
                    log.info("%s answers again after %.1f s", server.url, now - server.down_since)
                server.reached, server.down_since, server.failures, server.announced = True, None, 0, False
                if retry_after is not None:
                    server.available_at = max(server.available_at, now + retry_after)
        if notice is not None:
            log.warning("cannot reach %s: %s; retrying for %g s", *notice)


# ------------------------------------------------------------------------------------------------------ calls
@dataclass
class _Call:
    """One request, whatever the server (sent again unchanged on a retry), and ``parse``: its 2xx answer -> result."""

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


def _error(response: httpx.Response, body: dict, secret: str | None) -> ServiceError:
    """The error of an error answer (``body``: its JSON object, or ``{}``), without ``secret`` in it."""
    detail = _scrub(body["detail"] if "detail" in body else response.text[:500], secret)
    error = error_for(response.status_code, detail, _retry_after(response), str(response.request.url))
    if isinstance(error, Unauthorized):
        error.key_sent = "authorization" in response.request.headers
    return error


def _echoed_id(response: httpx.Response, body: dict | None = None) -> str | None:
    """The request id the server answered with (``X-Request-ID``, else an error body's ``request_id``), if valid."""
    value = response.headers.get("x-request-id")
    if value is None and body is not None:
        value = body.get("request_id")
    return value if isinstance(value, str) and REQUEST_ID.fullmatch(value) else None


def _scrub(value: Any, secret: str | None) -> Any:
    """``value`` with ``secret`` blanked out where it is a string (a server that quotes the key back)."""
    if secret and isinstance(value, str) and secret in value:
        return value.replace(secret, "[api key]")
    return value


def _resolve_api_key(api_key: str | None, headers: Mapping[str, str]) -> str | None:
    """The token to send: ``api_key``, else ``$GLFEAT_API_KEY``; none when ``headers`` has its own Authorization or
    the key is empty."""
    if any(k.lower() == "authorization" for k in headers):
        if api_key:
            raise ValueError("give api_key= or an Authorization header in headers=, not both")
        return None
    token = (os.environ.get(API_KEY_ENV, "") if api_key is None else api_key).strip()
    if not token:
        return None
    if not _TOKEN.fullmatch(token):
        source = "api_key" if api_key is not None else f"${API_KEY_ENV}"
        raise ValueError(f"{source} must be printable ASCII without spaces: a token as issued, without 'Bearer'")
    return token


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


def _safe_json(response: httpx.Response) -> dict:
    try:
        body = response.json()
    except ValueError:
        return {}
    return body if isinstance(body, dict) else {}


def _options(options: ExtractOptions | None, kwargs: dict[str, Any]) -> ExtractOptions:
    extract_kw, match_kw = split_options(kwargs)
    if match_kw:
        raise TypeError(f"{sorted(match_kw)} are match options, not extraction options")
    return (options or ExtractOptions()).replace(**extract_kw) if extract_kw else (options or ExtractOptions())


def _match_options(
    options: MatchOptions | None, extract_options: ExtractOptions | None, kwargs: dict[str, Any]
) -> tuple[ExtractOptions, MatchOptions]:
    extract_kw, match_kw = split_options(kwargs)
    return (extract_options or ExtractOptions()).replace(**extract_kw), (options or MatchOptions()).replace(**match_kw)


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


# The call builders below that take images read them (and downscale them with ``downscale_upload``): the async
# client runs them in a thread.
def _extract_call(image: ImageSource, options: ExtractOptions) -> _Call:
    """``POST /extract`` of one image; the result's keypoints are in pixels of the original image."""
    upload = _prepare(image, options)
    decode = _parse_with(wire.decode_extract)
    # a client-downscaled image has exactly ``resize`` as its long edge: the server's resize is then a no-op, and a
    # smaller image is still enlarged by the server as it would be without downscale_upload
    return _Call(
        "POST",
        "/extract",
        lambda response: _finish(decode(response), upload),
        params=options.query(),
        content=upload.data,
        headers={"content-type": upload.content_type, "accept": wire.MSGPACK},
    )


def _batch_call(images: Sequence[ImageSource], options: ExtractOptions) -> _Call:
    """``POST /extract/batch`` of several images; per image in their order, its result as :func:`_extract_call`'s
    or its :class:`wire.ItemError`."""
    uploads = [_prepare(im, options) for im in images]
    decode = _parse_with(wire.decode_batch)

    def parse(response: httpx.Response) -> list[Features | wire.ItemError]:
        items = decode(response)
        if len(items) != len(uploads):
            raise ResponseError(f"{response.request.url}: {len(items)} results for {len(uploads)} images")
        pairs = zip(items, uploads, strict=True)
        return [item if isinstance(item, wire.ItemError) else _finish(item, u) for item, u in pairs]

    return _Call(
        "POST",
        "/extract/batch",
        parse,
        params=options.query(),
        content=wire.encode_images([u.data for u in uploads]),
        headers={"content-type": wire.MSGPACK, "accept": wire.MSGPACK},
    )


def _is_features(x) -> bool:
    return isinstance(x, wire.ExtractResult)


def _match_by_images(a, b, eopts: ExtractOptions) -> bool:
    """Whether ``match(a, b)`` is one multipart request of two images; else each image is extracted first (as a
    client-downscaled one must be, to map its keypoints back) and the two feature sets are sent."""
    return not _is_features(a) and not _is_features(b) and not eopts.downscale_upload


def _match_images_call(a: ImageSource, b: ImageSource, eopts: ExtractOptions, mopts: MatchOptions) -> _Call:
    u0, u1 = to_upload(a), to_upload(b)
    return _Call(
        "POST",
        "/match",
        _parse_with(wire.decode_match),
        # descriptor_dtype concerns extract responses only: /match answers with matches
        params={**{k: v for k, v in eopts.query().items() if k != "descriptor_dtype"}, **mopts.query()},
        files={"image0": ("image0", u0.data, u0.content_type), "image1": ("image1", u1.data, u1.content_type)},
        headers={"accept": wire.MSGPACK},
    )


def _match_features_call(f0: Features, f1: Features, mopts: MatchOptions) -> _Call:
    return _Call(
        "POST",
        "/match",
        _parse_with(wire.decode_match),
        params=mopts.query(),
        content=wire.encode_match_request(f0, f1),
        headers={"content-type": wire.MSGPACK, "accept": wire.MSGPACK},
    )


def _info_call(retry: bool = True) -> _Call:
    return _Call("GET", "/info", _json, retry=retry)


def _readiness(answer: httpx.Response | httpx.TransportError) -> str:
    """A server's state from its ``GET /readyz`` answer: ``"ready"``, its not-ready state, or ``"unreachable"``."""
    if isinstance(answer, httpx.TransportError):
        return "unreachable"
    if answer.status_code == 200:
        return "ready"
    return str(_safe_json(answer).get("status", answer.status_code))


#: ``GET /readyz``: sent once to each server by ``health``, without an exchange (no retries, no pool bookkeeping).
_READYZ = _Call("GET", "/readyz", _readiness, retry=False)


def _all_ready(states: dict[str, str], end: float, timeout_s: float) -> bool:
    """Whether every server is ready; TransportError (listing each state) once ``time.monotonic()`` passed ``end``."""
    if all(v == "ready" for v in states.values()):
        return True
    if time.monotonic() >= end:
        raise TransportError(f"servers not ready after {timeout_s:g} s: {states}")
    return False


def _concurrency_from(infos: list[dict | None]) -> int:
    """Requests in flight that keep every server's batcher full, from each server's ``GET /info`` (None: unknown)."""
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


def _reason(exc: httpx.TransportError) -> str:
    """A transport failure in a few words: ``connection refused``, ``connect timed out``, ... (no class names)."""
    text = str(exc).strip()
    if isinstance(exc, httpx.ConnectTimeout):
        return "connect timed out"
    if isinstance(exc, httpx.ConnectError):
        lowered = text.lower()
        if "refused" in lowered:
            return "connection refused"
        if "name or service not known" in lowered or "nodename nor servname" in lowered or "getaddrinfo" in lowered:
            return "unknown host"
        return f"cannot connect ({text})" if text else "cannot connect"
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _unreachable_text(pool: ServerPool, server: _Server, reason: str, waited: float, retried: bool) -> str:
    """The message of a call that gave up connecting."""
    where = server.url if len(pool.servers) == 1 else "any of " + ", ".join(pool.urls)
    text = f"cannot reach {where}: {reason}"
    if retried:
        text += f"; gave up after {waited:.1f} s"
    if not pool.reached:
        text += " (no server has answered yet: is the service running, and is the URL right?)"
    return text


# --------------------------------------------------------------------------------------------------- exchange
@dataclass(frozen=True)
class _Sleep:
    """Wait this long, then ask the exchange for its next step."""

    seconds: float


@dataclass(frozen=True)
class _Send:
    """Send this request (keyword arguments of ``httpx.Client.request``) and hand its answer to the exchange."""

    request: dict[str, Any]


@dataclass(frozen=True)
class _Done:
    """The call's result: the exchange is over."""

    result: Any


class _Exchange:
    """One call from its first attempt to its result, without I/O: it decides, the client's ``_send`` acts.

    ``_send`` asks :meth:`next_step` what to do: ``_Sleep`` (sleep, then ask again), ``_Send`` (send the request
    and hand :meth:`receive` the response, or the ``httpx.TransportError`` when none came; :meth:`abandon` when the
    sending itself is interrupted or cancelled) or ``_Done`` (return the result). :meth:`receive` raises the call's
    error once it is final: not retryable, or the attempts are spent (``attempts`` then says how many were made).

    Each attempt goes to ``server_url`` when given, else to the server :meth:`ServerPool.choose` picks, after the
    wait it asks for; each answer updates that server's standing in the pool (in flight, down, ``Retry-After``).
    """

    def __init__(self, client: _Client, call: _Call, server_url: str | None = None):
        self.client, self.call, self.server_url = client, call, server_url
        self.request_id = uuid.uuid4().hex  # X-Request-ID of every attempt
        self.attempt = 0  # attempts begun
        self.server: _Server | None = None  # the server of the attempt under way, once chosen
        self.in_flight = False  # its request was handed out and is not answered yet
        self.decided: _Sleep | _Done | None = None  # what the last answer calls for
        self.sent_at = 0.0  # time.monotonic() when the request in flight was handed out
        self.unreachable_since: float | None = None  # first connection failure since the last answer
        self.retried = 0  # attempts that count against RetryPolicy.attempts (not connection failures)

    def next_step(self) -> _Sleep | _Send | _Done:
        if self.in_flight:
            raise RuntimeError("the request in flight has no answer yet: receive() or abandon() it first")
        step, self.decided = self.decided, None
        if step is not None:
            return step
        pool = self.client.pool
        if self.server is None:  # a new attempt: where to, and after how long
            self.attempt += 1
            if self.server_url is None:
                self.server, wait = pool.choose()
            else:
                self.server = pool.get(self.server_url)
                wait = self.server.available_at - time.monotonic() if self.attempt > 1 else 0.0
            if wait > 0 and self.unreachable_since is not None:  # the last probe comes when the call would give up
                end = self.unreachable_since + self.client.retry.connect_window(pool.reached)
                wait = min(wait, max(0.0, end - time.monotonic()))
            if wait > 0:
                return _Sleep(wait)
        pool.begin(self.server)
        self.in_flight = True
        self.sent_at = time.monotonic()
        return _Send(self.client._request(self.call, self.server, self.request_id, self.attempt))

    def receive(self, answer: httpx.Response | httpx.TransportError) -> None:
        """The answer to the request in flight: the result, another attempt after a backoff, or the error (raised)."""
        call, pool, policy, server = self.call, self.client.pool, self.client.retry, self.server
        secret = self.client._api_key
        self.server, self.in_flight = None, False
        if isinstance(answer, httpx.TransportError):
            refused = isinstance(answer, httpx.ConnectError | httpx.ConnectTimeout)
            reason = _scrub(_reason(answer), secret)
            retryable = policy.retry_connection_errors and call.retry and policy.attempts > 1
            pool.end(server, down=True, refused=refused, sent_at=self.sent_at, reason=reason, retrying=retryable)
            if refused:
                now = time.monotonic()
                self.unreachable_since = self.unreachable_since or now
                waited, window = now - self.unreachable_since, policy.connect_window(pool.reached)
                if retryable and waited < window - 1e-3:
                    log.debug(
                        "%s %s%s: %s on attempt %d, probing again (request id %s)",
                        call.method, server.url, call.path, reason, self.attempt, self.request_id,
                    )  # fmt: skip
                    return  # the pool holds the server back a moment: that is the wait
                error: GLFeatError = TransportError(_unreachable_text(pool, server, reason, waited, retryable))
                error.request_id, error.attempts = self.request_id, self.attempt
                raise error
            error = TransportError(_scrub(f"{call.method} {server.url}{call.path}: {reason}", secret))
            error.request_id = self.request_id
            what = type(answer).__name__
        elif answer.is_success:
            self.unreachable_since = None
            pool.end(server, ok=True, sent_at=self.sent_at)
            try:
                self.decided = _Done(call.parse(answer))
            except GLFeatError as err:
                err.request_id, err.attempts = _echoed_id(answer) or self.request_id, self.attempt
                raise
            return
        else:
            body = _safe_json(answer)
            error = _error(answer, body, secret)
            error.request_id = _echoed_id(answer, body) or self.request_id
            retryable = call.retry and answer.status_code in policy.statuses
            wait = None if error.retry_after is None else min(error.retry_after, policy.max_retry_after_s)
            self.unreachable_since = None
            pool.end(server, ok=False, retry_after=wait if retryable else None, sent_at=self.sent_at)
            what = str(answer.status_code)
        self.retried += 1
        backoff = self.client._backoff(self.retried) if retryable else None
        if backoff is None:
            error.attempts = self.attempt
            raise error
        log.debug(
            "%s %s%s: %s on attempt %d (%d of %d counted), again in %.2f s (request id %s)",
            call.method, server.url, call.path, what, self.attempt, self.retried, policy.attempts, backoff,
            error.request_id,
        )  # fmt: skip
        self.decided = _Sleep(backoff)

    def abandon(self) -> None:
        """The request in flight will get no answer: the caller was interrupted or cancelled while sending it."""
        self.client.pool.end(self.server, ok=False)
        self.server, self.in_flight = None, False


# ---------------------------------------------------------------------------------------------------- clients
class _Client:
    """What the blocking and the async client share: their servers, retry policy and request defaults, and the
    requests of each call. A subclass names its ``_transport`` and carries out calls with it (``_send``)."""

    _transport: type[httpx.Client] | type[httpx.AsyncClient]

    def __init__(
        self,
        *urls: str | Sequence[str],
        timeout: float | httpx.Timeout = DEFAULT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
        headers: Mapping[str, str] | None = None,
        max_connections: int = 128,
        seed: int | None = None,
        api_key: str | None = None,
    ):
        self.retry = retry or RetryPolicy()
        self.pool = ServerPool(_flatten(urls), self.retry)
        self.timeout = (
            timeout if isinstance(timeout, httpx.Timeout) else httpx.Timeout(timeout, connect=min(10.0, timeout))
        )
        self.headers = dict(headers or {})
        self._api_key = _resolve_api_key(api_key, self.headers)
        self._rng = random.Random(seed)
        self._rng_lock = threading.Lock()
        limits = httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections)
        self._http = self._transport(limits=limits, trust_env=False)

    @property
    def urls(self) -> list[str]:
        return self.pool.urls

    @property
    def has_api_key(self) -> bool:
        """Whether requests carry an API key (``Authorization: Bearer ...``)."""
        return self._api_key is not None

    def __repr__(self) -> str:
        key = ", api_key='***'" if self._api_key else ""
        return f"{type(self).__name__}({', '.join(map(repr, self.urls))}{key})"

    def _request(self, call: _Call, server: _Server, request_id: str | None = None, attempt: int = 1) -> dict[str, Any]:
        """The keyword arguments of ``httpx.Client.request`` (and ``AsyncClient.request``) that send attempt
        ``attempt`` of ``call`` (a fresh request id when none is given). The headers are an ``httpx.Headers``,
        whose repr hides the key."""
        headers = httpx.Headers({**self.headers, **call.headers})
        if self._api_key is not None:
            headers["authorization"] = f"Bearer {self._api_key}"
        headers["x-request-id"] = request_id or uuid.uuid4().hex
        headers["x-request-attempt"] = str(attempt)
        return {
            "method": call.method,
            "url": server.url + call.path,
            "params": call.params or None,
            "content": call.content,
            "files": call.files,
            "headers": headers,
            "timeout": self.timeout,
        }

    def _backoff(self, attempt: int) -> float | None:
        """The wait after failed attempt ``attempt`` before the next, or None when it was the last one allowed."""
        if attempt >= self.retry.attempts:
            return None
        with self._rng_lock:
            return self.retry.backoff(attempt, self._rng)


class GLFeatClient(_Client):
    """A blocking client; thread-safe (one connection pool shared by all threads). Use it as a context manager or
    call :meth:`close`.

    Args:
        *urls: one or more server base URLs (``http://host:port``), or one list of them.
        timeout: seconds per request attempt (or an ``httpx.Timeout``).
        retry: the :class:`RetryPolicy` (``NO_RETRY`` to fail at once).
        headers: extra headers on every request. An ``Authorization`` header here is sent as given, instead of
            the API key (giving both is an error).
        max_connections: the connection pool's size (at least the concurrency you use).
        seed: seed of the backoff jitter (reproducible waits).
        api_key: the service's API key, sent as ``Authorization: Bearer <api_key>`` on every request; None: the
            environment variable ``GLFEAT_API_KEY`` if set; ``""``: none even then. A missing or refused key raises
            :class:`~glfeat_client.errors.Unauthorized` (not retried).

    Request ids: every call sends ``X-Request-ID`` (uuid4 hex), one id per call, the same on each of its retries,
    with ``X-Request-Attempt`` numbering them (1, 2, ...). Every error a call raises carries the id as
    ``request_id`` and at the end of its message, preferring the one the server echoed; ``attempts`` says how many
    requests it made.
    """

    _transport = httpx.Client

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> GLFeatClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------- transport
    def _send(self, call: _Call, server_url: str | None = None):
        """``call``'s result: its :class:`_Exchange` says when to sleep and what to send, this does it."""
        exchange = _Exchange(self, call, server_url)
        while True:
            step = exchange.next_step()
            if isinstance(step, _Done):
                return step.result
            if isinstance(step, _Sleep):
                time.sleep(step.seconds)
                continue
            try:
                answer = self._answer(step.request)
            except BaseException:  # interrupted (e.g. Ctrl-C) while waiting for the answer
                exchange.abandon()
                raise
            exchange.receive(answer)

    def _answer(self, request: dict[str, Any]) -> httpx.Response | httpx.TransportError:
        """The response to a request, or the transport's error when none came (refused, reset, timed out)."""
        try:
            return self._http.request(**request)
        except httpx.TransportError as exc:
            return exc

    # -------------------------------------------------------------------------------------------- endpoints
    def extract(self, image: ImageSource, options: ExtractOptions | None = None, **kwargs) -> Features:
        """Keypoints and descriptors of one image (a path, encoded bytes, or a (H, W[, 3]) uint8 array).

        Options are an :class:`ExtractOptions` and/or its fields as keywords (``max_keypoints=2048``). Keypoints
        are (x, y) in pixels of the original image as displayed (EXIF orientation applied).
        """
        return self._send(_extract_call(image, _options(options, kwargs)))

    def extract_batch(
        self, images: Sequence[ImageSource], options: ExtractOptions | None = None, **kwargs
    ) -> list[Features | wire.ItemError]:
        """Several images in one ``/extract/batch`` request (at most the server's ``max_batch_images``).

        Returns:
            One item per image, in order: its :class:`Features`, or a :class:`glfeat_contract.wire.ItemError`
            (``status``, ``detail``, ``index``) when the service rejected that image alone (400 undecodable, 413,
            415, 504 past the deadline, ...); such items are not retried, and reading features of one raises an
            AttributeError that quotes it. Check with ``isinstance(item, wire.ItemError)``. What concerns the whole
            request (connection, 401, 429, 503, too many images, a bad option) raises as :meth:`extract` does.
        """
        return self._send(_batch_call(images, _options(options, kwargs)))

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
                ``"raise"``: stop at the first. Servers that stay unreachable, overloaded or over quota (429) past
                the retries, and a missing or refused API key (401), stop the run either way (what was written
                stays written).
            overwrite: start ``out`` afresh instead of continuing it.
            on_result: called with ``(name, features)`` after each image is stored (in the caller's thread).

        Returns:
            ``dict[name, Features]`` when ``out`` is None, else an :class:`glfeat_client.batch.ExtractReport`.
        """
        opts = _options(options, kwargs)
        jobs = resolve_images(images, root)
        if concurrency is None:
            concurrency = self.default_concurrency()
        return run_threaded(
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
        eopts, mopts = _match_options(options, extract_options, kwargs)
        if _match_by_images(a, b, eopts):
            return self._send(_match_images_call(a, b, eopts, mopts))
        f0, f1 = (x if _is_features(x) else self.extract(x, eopts) for x in (a, b))
        return self._send(_match_features_call(f0, f1, mopts))

    def info(self, url: str | None = None) -> dict:
        """``GET /info`` of ``url`` (one of this client's servers) or of any server."""
        return self._send(_info_call(), url)

    def health(self) -> dict[str, str]:
        """Each server's state without retries: ``"ready"``, its not-ready state (e.g. ``"warming up"``), or
        ``"unreachable"``."""
        return {s.url: _readiness(self._answer(self._request(_READYZ, s))) for s in self.pool.servers}

    def wait_ready(self, timeout_s: float = 120.0, every_s: float = 0.2) -> None:
        """Block until every server is ready.

        Raises:
            TransportError: not all ready within ``timeout_s`` (the message lists each state).
        """
        end = time.monotonic() + timeout_s
        while not _all_ready(self.health(), end, timeout_s):
            time.sleep(every_s)

    def default_concurrency(self) -> int:
        """Requests in flight that keep every server's batcher full (from each ``GET /info``)."""
        infos = []
        for url in self.urls:
            try:
                infos.append(self._send(_info_call(retry=False), url))
            except GLFeatError:
                infos.append(None)
        return _concurrency_from(infos)


class AsyncGLFeatClient(_Client):
    """The asyncio twin of :class:`GLFeatClient` (same arguments, same methods, awaited). Use ``async with`` or
    ``await client.aclose()``."""

    _transport = httpx.AsyncClient

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncGLFeatClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    # ------------------------------------------------------------------------------------------- transport
    async def _send(self, call: _Call, server_url: str | None = None):
        """As :meth:`GLFeatClient._send`, awaiting the sends and sleeps."""
        exchange = _Exchange(self, call, server_url)
        while True:
            step = exchange.next_step()
            if isinstance(step, _Done):
                return step.result
            if isinstance(step, _Sleep):
                await asyncio.sleep(step.seconds)
                continue
            try:
                answer = await self._answer(step.request)
            except BaseException:  # cancelled while waiting for the answer
                exchange.abandon()
                raise
            exchange.receive(answer)

    async def _answer(self, request: dict[str, Any]) -> httpx.Response | httpx.TransportError:
        try:
            return await self._http.request(**request)
        except httpx.TransportError as exc:
            return exc

    # -------------------------------------------------------------------------------------------- endpoints
    async def extract(self, image: ImageSource, options: ExtractOptions | None = None, **kwargs) -> Features:
        """As :meth:`GLFeatClient.extract`."""
        call = await asyncio.to_thread(_extract_call, image, _options(options, kwargs))
        return await self._send(call)

    async def extract_batch(
        self, images: Sequence[ImageSource], options: ExtractOptions | None = None, **kwargs
    ) -> list[Features | wire.ItemError]:
        """As :meth:`GLFeatClient.extract_batch` (one result or :class:`wire.ItemError` per image, in order)."""
        call = await asyncio.to_thread(_batch_call, images, _options(options, kwargs))
        return await self._send(call)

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
        opts = _options(options, kwargs)
        jobs = resolve_images(images, root)
        if concurrency is None:
            concurrency = await self.default_concurrency()
        return await run_async(
            lambda src: self.extract(src, opts), jobs, out, opts, concurrency, progress, on_error, overwrite, on_result
        )

    async def match(
        self, a, b, options: MatchOptions | None = None, *, extract_options: ExtractOptions | None = None, **kwargs
    ):
        """As :meth:`GLFeatClient.match` (images that are extracted first are extracted concurrently)."""
        eopts, mopts = _match_options(options, extract_options, kwargs)
        if _match_by_images(a, b, eopts):
            return await self._send(await asyncio.to_thread(_match_images_call, a, b, eopts, mopts))
        f0, f1 = await asyncio.gather(*(self._features(x, eopts) for x in (a, b)))
        return await self._send(_match_features_call(f0, f1, mopts))

    async def _features(self, x, options: ExtractOptions) -> Features:
        return x if _is_features(x) else await self.extract(x, options)

    async def info(self, url: str | None = None) -> dict:
        """As :meth:`GLFeatClient.info`."""
        return await self._send(_info_call(), url)

    async def health(self) -> dict[str, str]:
        """As :meth:`GLFeatClient.health` (all servers asked at once)."""
        answers = await asyncio.gather(*(self._answer(self._request(_READYZ, s)) for s in self.pool.servers))
        return {s.url: _readiness(a) for s, a in zip(self.pool.servers, answers, strict=True)}

    async def wait_ready(self, timeout_s: float = 120.0, every_s: float = 0.2) -> None:
        """As :meth:`GLFeatClient.wait_ready`."""
        end = time.monotonic() + timeout_s
        while not _all_ready(await self.health(), end, timeout_s):
            await asyncio.sleep(every_s)

    async def default_concurrency(self) -> int:
        """As :meth:`GLFeatClient.default_concurrency` (all servers asked at once)."""

        async def info(url: str) -> dict | None:
            try:
                return await self._send(_info_call(retry=False), url)
            except GLFeatError:
                return None

        return _concurrency_from(list(await asyncio.gather(*map(info, self.urls))))


def _flatten(urls: Iterable) -> list[str]:
    out: list[str] = []
    for u in urls:
        if isinstance(u, str):
            out.extend(p for p in u.replace(",", " ").split() if p)
        else:
            out.extend(_flatten(u))
    return out
