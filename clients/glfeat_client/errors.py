"""The client's exceptions: one base class, transport failures apart from answers of the service.

::

    GLFeatError                 .attempts, .request_id
    ├── TransportError          no HTTP answer: connection refused or reset, read/connect timeout (retried)
    ├── ResponseError           an answer that is not the wire format this client speaks
    └── ServiceError            an HTTP error answer; .status, .detail, .retry_after, .url
        ├── BadRequest              400 undecodable image, empty or malformed body
        ├── Unauthorized            401 no API key sent, or one the service does not accept (not retried)
        ├── RequestTimeout          408 the request body did not arrive in time (retried)
        ├── PayloadTooLarge         413 body, image or keypoint count over the server's limits
        ├── UnsupportedMediaType    415 image format or content type
        ├── InvalidRequest          422 bad or unknown parameter, malformed feature set
        ├── RateLimited             429 the API key's quota is used up for now (retried, honours Retry-After)
        ├── ServiceUnavailable      503 not ready, shutting down or queue full (retried, honours Retry-After)
        └── DeadlineExceeded        504 the request's deadline passed on the server (retried)

Retried errors are raised only once the retries are spent; ``attempts`` then says how many were made. An error of
a call carries the call's request id (``X-Request-ID``; the one the server echoed when it did), also at the end of
its message: ``... (request id 3f2a...)``, the id to look for in the service's logs.
"""

from __future__ import annotations

#: The environment variable the clients and ``glfeat-client`` read the API key from.
API_KEY_ENV = "GLFEAT_API_KEY"


class GLFeatError(Exception):
    """Base class of every error this client raises.

    Attributes:
        attempts: how many requests were sent before giving up (1 for an error that is not retried).
        request_id: the ``X-Request-ID`` of the call (the server's echo when there was one), or None for an error
            raised outside a call.
    """

    attempts: int = 1
    request_id: str | None = None

    def __str__(self) -> str:
        text = self._text()
        return f"{text} (request id {self.request_id})" if self.request_id else text

    def _text(self) -> str:
        return super().__str__()


class TransportError(GLFeatError):
    """No HTTP answer (connection refused or reset, timeout) from any of the servers tried."""


class ResponseError(GLFeatError):
    """A 2xx answer whose body is not the wire format (wrong content type, version or structure)."""


class ServiceError(GLFeatError):
    """An HTTP error answer of the service.

    Attributes:
        status: the HTTP status code.
        detail: the service's ``detail`` (a string, or FastAPI's list of field errors for 422).
        retry_after: seconds from the ``Retry-After`` header, or None.
        url: the request's URL.
    """

    status: int = 0

    def __init__(self, status: int, detail, retry_after: float | None = None, url: str | None = None):
        super().__init__(status, detail, retry_after, url)
        self.status, self.detail, self.retry_after, self.url = status, detail, retry_after, url

    def _text(self) -> str:
        return f"{self.status} from {self.url or 'the service'}: {self.detail}"


class BadRequest(ServiceError):
    status = 400


class Unauthorized(ServiceError):
    """401: the request carried no API key, or one the service does not accept.

    Attributes:
        key_sent: whether the request carried a key (``Authorization: Bearer ...``); the key itself is never part
            of the error.
    """

    status = 401
    key_sent: bool = False

    def _text(self) -> str:
        if self.key_sent:
            hint = f"the API key was not accepted: check api_key=, ${API_KEY_ENV} or --api-key"
        else:
            hint = f"no API key was sent: pass api_key=, set ${API_KEY_ENV} or give --api-key"
        return f"{super()._text()}; {hint}"


class RequestTimeout(ServiceError):
    """408: the server gave up waiting for the request's body (retried)."""

    status = 408


class PayloadTooLarge(ServiceError):
    status = 413


class UnsupportedMediaType(ServiceError):
    status = 415


class InvalidRequest(ServiceError):
    status = 422


class RateLimited(ServiceError):
    """429: the API key's quota is used up for now; ``retry_after`` says when it allows more (retried)."""

    status = 429


class ServiceUnavailable(ServiceError):
    status = 503


class DeadlineExceeded(ServiceError):
    status = 504


_BY_STATUS: dict[int, type[ServiceError]] = {
    c.status: c for c in (BadRequest, Unauthorized, RequestTimeout, PayloadTooLarge, UnsupportedMediaType,
                          InvalidRequest, RateLimited, ServiceUnavailable, DeadlineExceeded)
}  # fmt: skip

#: HTTP statuses that are worth another try (possibly on another server, after ``Retry-After`` when given).
RETRY_STATUSES = frozenset({408, 429, 502, 503, 504})


def error_for(status: int, detail, retry_after: float | None = None, url: str | None = None) -> ServiceError:
    """The :class:`ServiceError` subclass for an HTTP status (the base class for the others)."""
    return _BY_STATUS.get(status, ServiceError)(status, detail, retry_after, url)
