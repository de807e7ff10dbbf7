"""The client's exceptions: one base class, transport failures apart from answers of the service.

::

    GLFeatError
    ├── TransportError          no HTTP answer: connection refused or reset, read/connect timeout (retried)
    ├── ResponseError           an answer that is not the wire format this client speaks
    └── ServiceError            an HTTP error answer; .status, .detail, .retry_after, .url
        ├── BadRequest              400 undecodable image, empty or malformed body
        ├── PayloadTooLarge         413 body, image or keypoint count over the server's limits
        ├── UnsupportedMediaType    415 image format or content type
        ├── InvalidRequest          422 bad or unknown parameter, malformed feature set
        ├── ServiceUnavailable      503 not ready, shutting down or queue full (retried, honours Retry-After)
        └── DeadlineExceeded        504 the request's deadline passed on the server (retried)

Retried errors are raised only once the retries are spent; ``attempts`` then says how many were made.
"""

from __future__ import annotations


class GLFeatError(Exception):
    """Base class of every error this client raises."""

    #: how many requests were sent before giving up (1 for an error that is not retried)
    attempts: int = 1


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
        self.status, self.detail, self.retry_after, self.url = status, detail, retry_after, url
        super().__init__(f"{status} from {url or 'the service'}: {detail}")


class BadRequest(ServiceError):
    status = 400


class PayloadTooLarge(ServiceError):
    status = 413


class UnsupportedMediaType(ServiceError):
    status = 415


class InvalidRequest(ServiceError):
    status = 422


class ServiceUnavailable(ServiceError):
    status = 503


class DeadlineExceeded(ServiceError):
    status = 504


_BY_STATUS: dict[int, type[ServiceError]] = {
    c.status: c for c in (BadRequest, PayloadTooLarge, UnsupportedMediaType, InvalidRequest, ServiceUnavailable,
                          DeadlineExceeded)
}  # fmt: skip

#: HTTP statuses that are worth another try (possibly on another server).
RETRY_STATUSES = frozenset({502, 503, 504})


def error_for(status: int, detail, retry_after: float | None = None, url: str | None = None) -> ServiceError:
    """The :class:`ServiceError` subclass for an HTTP status (the base class for the others)."""
    return _BY_STATUS.get(status, ServiceError)(status, detail, retry_after, url)
