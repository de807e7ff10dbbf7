"""The OpenAPI declarations of every endpoint, in one place: the error body (``components.schemas.Error``), what each
status means, the response headers, and the request bodies the endpoints read themselves.

The routers' decorators take ``responses=responses(...)`` and ``openapi_extra=...`` from here, so that the document
lists each status an endpoint can answer and nothing else (``tests/service/test_contract.py`` checks both ways).
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

from glfeat_contract import wire

from .metrics import Metrics

MULTIPART = "multipart/form-data"
OCTET_STREAM = "application/octet-stream"
#: The raw image types ``POST /extract`` accepts as its body (``application/octet-stream`` is sniffed).
IMAGE_TYPES = ("image/jpeg", "image/png", "image/webp", "image/tiff", "image/bmp")


class FieldError(BaseModel):
    """One failed check of a 422: where (``["query", "max_keypoints"]``, ``["body", "features0"]``) and why."""

    type: str
    loc: list[str | int]
    msg: str


class Error(BaseModel):
    """Every error body of the service."""

    detail: str | list[FieldError] = Field(
        description="what was wrong; a 422 carries a list of field errors (FastAPI's validation format)"
    )
    status: int = Field(description="the HTTP status, repeated")
    request_id: str | None = Field(None, description="the request's id, as in the X-Request-ID response header")


def _header(description: str, kind: str = "string") -> dict[str, Any]:
    return {"description": description, "schema": {"type": kind}}


REQUEST_ID = {"X-Request-ID": _header("the request's id: the client's X-Request-ID when valid, else a new one")}
RETRY_AFTER = {"Retry-After": _header("seconds to wait before retrying", "integer")}
WIRE_VERSION = {"X-GLFeat-Wire-Version": _header("the wire format version of the body", "integer")}

#: What each error status means, for the endpoints that read images or feature sets.
REASONS: dict[int, str] = {
    400: "undecodable image (corrupt, truncated, unknown format), empty body, body that is not valid msgpack / JSON; "
    "ambiguous framing (Content-Length with Transfer-Encoding, several Content-Length values)",
    401: "missing or unknown API key (when the server has an API keys file)",
    408: "the body did not arrive within body_timeout_s, or slower than min_body_rate bytes/s after the first 2 s; "
    "the server closes the connection",
    413: "body over max_bytes; image over max_pixels or max_side (read from its header); network input over "
    "max_batch_pixels; too many images or keypoints",
    415: "content type or sniffed image format not supported",
    422: "a bad or unknown query parameter, or a malformed request body (missing field, bad feature set)",
    429: "the API key's image quota is spent (when a rate limit is set); Retry-After says when to try again",
    503: "not ready yet (loading, warming up), shutting down, or more than max_queue images in flight",
    504: "the request's deadline (request_timeout_s from arrival) passed",
}
#: The same statuses on the endpoints that take no body: only the transport checks and the query.
GET_REASONS: dict[int, str] = {
    400: "ambiguous framing (Content-Length with Transfer-Encoding, several Content-Length values)",
    413: "a declared request body (Content-Length) over max_bytes",
    422: "an unknown query parameter (these endpoints take none)",
}
WWW_AUTHENTICATE = {"WWW-Authenticate": _header("the scheme to authenticate with: Bearer")}
CONNECTION = {"Connection": _header("close: the server closes the connection after this answer")}
HEADERS: dict[int, dict[str, Any]] = {401: WWW_AUTHENTICATE, 408: CONNECTION, 429: RETRY_AFTER, 503: RETRY_AFTER}

#: The error statuses of /extract, /extract/batch and /match.
IMAGE_ERRORS = (400, 401, 408, 413, 415, 422, 429, 503, 504)
#: /extract/batch: a deadline that passes is an item error (504 inside a 200), not the request's status.
BATCH_ERRORS = tuple(s for s in IMAGE_ERRORS if s != 504)
#: The error statuses every endpoint without a body can answer.
GET_ERRORS = (400, 413, 422)


def responses(*statuses: int, ok: dict[str, Any] | None = None, why: dict[int, str] | None = None) -> dict:
    """The ``responses=`` of a route: ``ok`` (its 200 entry) and one entry per error status, each with the
    :class:`Error` body, its meaning (``why`` overrides :data:`REASONS`) and headers."""
    reasons = {**REASONS, **(why or {})}
    ok = dict(ok or {})
    out: dict[int | str, Any] = {200: {**ok, "headers": {**REQUEST_ID, **ok.get("headers", {})}}}
    for status in sorted(statuses):
        out[status] = {
            "model": Error,
            "description": reasons[status],
            "headers": {**REQUEST_ID, **HEADERS.get(status, {})},
        }
    return out


def get_responses(*extra: int, ok: dict[str, Any] | None = None, why: dict[int, str] | None = None) -> dict:
    """:func:`responses` for an endpoint without a body: :data:`GET_ERRORS` and ``extra``."""
    return responses(*GET_ERRORS, *extra, ok=ok, why={**GET_REASONS, **(why or {})})


def binary_ok(description: str) -> dict[str, Any]:
    """The 200 entry of an endpoint answering in the wire format: msgpack by default, JSON on ``Accept``."""
    return {
        "description": description,
        "content": {
            wire.MSGPACK: {"schema": {"type": "string", "format": "binary"}},
            wire.JSON: {"schema": {"type": "object"}},
        },
        "headers": WIRE_VERSION,
    }


# ------------------------------------------------------------------------------------------------- request bodies
BINARY = {"type": "string", "format": "binary"}
_ARRAY = {
    "type": "object",
    "description": "a wire array: dtype, shape and (JSON) the values as nested lists, row-major",
    "properties": {
        "dtype": {"type": "string", "enum": sorted(wire.DTYPES)},
        "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}, "maxItems": wire.MAX_NDIM},
        "data": {"type": "array", "items": {}},
    },
    "required": ["dtype", "shape", "data"],
}
_FEATURES = {
    "type": "object",
    "description": "a feature set, e.g. an /extract response as it came",
    "properties": {
        "keypoints": _ARRAY,
        "descriptors": _ARRAY,
        "scores": _ARRAY,
        "image_size": {"type": "array", "items": {"type": "integer", "minimum": 0}, "minItems": 2, "maxItems": 2},
    },
    "required": ["keypoints", "descriptors"],
}


def _multipart(fields: dict[str, Any]) -> dict[str, Any]:
    return {"schema": {"type": "object", "properties": fields, "required": list(fields)}}


def _body(content: dict[str, Any]) -> dict[str, Any]:
    return {"requestBody": {"required": True, "content": content}}


#: ``POST /extract``: the raw image (declared type, or octet-stream to sniff), or the multipart file field ``image``.
EXTRACT_BODY = _body(
    {
        **{t: {"schema": BINARY} for t in (*IMAGE_TYPES, OCTET_STREAM)},
        MULTIPART: _multipart({"image": BINARY}),
    }
)
#: ``POST /extract/batch``: a msgpack list of encoded image files, or multipart file parts (any names, in order).
BATCH_BODY = _body(
    {
        wire.MSGPACK: {"schema": BINARY},
        MULTIPART: _multipart({"images": {"type": "array", "items": BINARY}}),
    }
)
#: ``POST /match``: two images (multipart ``image0``, ``image1``), or two feature sets in msgpack or JSON.
MATCH_BODY = _body(
    {
        MULTIPART: _multipart({"image0": BINARY, "image1": BINARY}),
        wire.MSGPACK: {"schema": BINARY},
        wire.JSON: {
            "schema": {
                "type": "object",
                "properties": {"features0": _FEATURES, "features1": _FEATURES},
                "required": ["features0", "features1"],
            }
        },
    }
)


class Readiness(BaseModel):
    """The body of ``GET /readyz``: ``ready``, or the state it is in (``starting``, ``warming up``, ...)."""

    status: str


def readiness_responses() -> dict:
    """``GET /readyz``: 200 when ready, 503 with its state and ``Retry-After`` before, and the transport checks."""
    out = get_responses(ok={"description": "ready: weights loaded and a warm-up pass done"})
    out[503] = {
        "model": Readiness,
        "description": "not ready: starting, warming up, failed or shutting down",
        "headers": {**REQUEST_ID, **RETRY_AFTER},
    }
    return out


def metrics_responses() -> dict:
    """``GET /metrics``: the Prometheus text exposition, 401 and the transport checks. The route's
    ``response_class`` is a plain ``Response``, so that FastAPI adds no JSON content to its 200."""
    ok = {
        "description": "Prometheus text exposition",
        "content": {Metrics.content_type: {"schema": {"type": "string"}}},
    }
    why = {401: "missing or unknown API key (when the server has an API keys file and metrics_public is off)"}
    return get_responses(401, ok=ok, why=why)
