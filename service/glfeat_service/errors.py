"""Error types and their HTTP answers. Every error body is JSON: ``{"detail": "...", "status": <code>, "request_id"}``
(``openapi.Error``); no body names an exception class, an object, an address or a path.

| condition | status |
| --- | --- |
| undecodable image or body (not msgpack / JSON), empty body, ambiguous framing, body cut off | 400 |
| missing or unknown API key (a keys file is set) | 401 |
| request body not complete within ``body_timeout_s`` or slower than ``min_body_rate`` (``Connection: close``) | 408 |
| request body, image bytes or pixels over a limit (decompression bombs from the header) | 413 |
| unsupported content type or image format | 415 |
| bad or unknown parameter, malformed feature set | 422 |
| the API key's image quota is spent (``Retry-After``) | 429 |
| not ready yet, shutting down, or too many images in flight (``Retry-After``) | 503 |
| request deadline passed | 504 |
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from glfeat_contract.wire import MalformedBody, WireError

from .batcher import DeadlineExceeded, NotRunning, Overloaded
from .decode import ImageError
from .logs import current_request_id

log = logging.getLogger("glfeat.service")


class ServiceError(Exception):
    """An error with its HTTP status (and optional headers, e.g. ``Retry-After``)."""

    def __init__(self, status: int, detail: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.headers = headers or {}


class BodyTooLarge(ServiceError):
    def __init__(self, limit: int) -> None:
        super().__init__(413, f"request body exceeds the limit of {limit} bytes")


def bad_parameter(name: str, message: str, location: str = "query") -> RequestValidationError:
    """A 422 in FastAPI's own validation format, for checks that depend on settings."""
    return RequestValidationError([{"type": "value_error", "loc": (location, name), "msg": message, "input": None}])


def error_response(status: int, detail, headers: dict[str, str] | None = None) -> JSONResponse:
    """The documented error body: ``{"detail", "status", "request_id"}``."""
    body = {"detail": detail, "status": status, "request_id": current_request_id()}
    return JSONResponse(body, status_code=status, headers=headers)


def install(app: FastAPI) -> None:
    """Register the handlers that map the service's exceptions to HTTP answers."""

    @app.exception_handler(ServiceError)
    async def _service(_: Request, exc: ServiceError):
        return error_response(exc.status, exc.detail, exc.headers)

    @app.exception_handler(ImageError)
    async def _image(_: Request, exc: ImageError):
        return error_response(exc.status, exc.detail)

    @app.exception_handler(MalformedBody)
    async def _malformed(_: Request, exc: MalformedBody):
        return error_response(400, str(exc))

    @app.exception_handler(WireError)
    async def _wire(_: Request, exc: WireError):
        return error_response(422, str(exc))

    @app.exception_handler(Overloaded)
    async def _overloaded(_: Request, exc: Overloaded):
        return error_response(503, str(exc), {"Retry-After": str(exc.retry_after_s)})

    @app.exception_handler(NotRunning)
    async def _not_running(_: Request, exc: NotRunning):
        return error_response(503, str(exc), {"Retry-After": "1"})

    @app.exception_handler(DeadlineExceeded)
    async def _deadline(_: Request, exc: DeadlineExceeded):
        return error_response(504, str(exc))

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError):
        errors = [{k: v for k, v in e.items() if k in ("type", "loc", "msg")} for e in exc.errors()]
        return error_response(422, errors)

    @app.exception_handler(ClientDisconnect)
    async def _disconnected(_: Request, exc: ClientDisconnect):  # nobody reads this answer; it is counted as a 400
        return error_response(400, "the connection closed before the request body was complete")

    @app.exception_handler(Exception)
    async def _internal(_: Request, exc: Exception):  # a fault of the service: its traceback goes to the log only
        return error_response(500, "internal server error")

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException):
        return error_response(exc.status_code, str(exc.detail), getattr(exc, "headers", None))


class BodyLimitMiddleware:
    """Pure ASGI middleware: 413 for a body over ``max_bytes``, by its Content-Length before reading anything, or
    while it streams in (chunked uploads)."""

    def __init__(self, app, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    length = -1
                if length < 0:
                    await error_response(400, "invalid Content-Length header")(scope, receive, send)
                    return
                if length > self.max_bytes:
                    await error_response(413, f"request body of {length} bytes exceeds the limit of {self.max_bytes}")(
                        scope, receive, send
                    )
                    return
        seen = 0

        async def limited_receive():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise BodyTooLarge(self.max_bytes)
            return message

        await self.app(scope, limited_receive, send)
