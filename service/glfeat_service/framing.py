"""Request framing and the HTTP parser's own answers.

* :class:`FramingMiddleware` (pure ASGI): 400 with the error body and ``Connection: close`` for a request whose body
  length is ambiguous. h11 (uvicorn's parser) reads a request with both ``Content-Length`` and
  ``Transfer-Encoding: chunked`` by its chunks and hands both headers on; a proxy in front that goes by the
  ``Content-Length`` would see another request boundary (request smuggling), so such a request is refused here and
  its connection closed. Several ``Content-Length`` headers, a list value and a transfer coding other than
  ``chunked`` are refused too (h11 already refuses most of them; other servers may not).
* :class:`H11Protocol`: uvicorn's h11 protocol whose answer to a request it cannot parse (bad request line, header
  or chunk framing) is the documented JSON error body instead of plain text. ``glfeat serve`` runs uvicorn with it.
"""

from __future__ import annotations

import json

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol as _UvicornH11Protocol

from .errors import error_response

#: The ``detail`` of a request the HTTP parser refused (no request id: it never reached the app).
PARSE_ERROR = "invalid HTTP request: malformed request line, header or body framing"


def framing_problem(headers) -> str | None:
    """Why the ASGI ``headers`` of a request leave its body length ambiguous, or None when they do not."""
    lengths = [value for name, value in headers if name == b"content-length"]
    codings = [value for name, value in headers if name == b"transfer-encoding"]
    if lengths and codings:
        return "ambiguous framing: a request may not have both Content-Length and Transfer-Encoding"
    if len(lengths) > 1 or any(b"," in value for value in lengths):
        return "ambiguous framing: several Content-Length values"
    if len(codings) > 1 or any(value.strip().lower() != b"chunked" for value in codings):
        return "unsupported Transfer-Encoding: only a single 'chunked' is accepted"
    return None


class FramingMiddleware:
    """Pure ASGI middleware: refuse a request with ambiguous body framing before anything reads its body."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http":
            problem = framing_problem(scope.get("headers", ()))
            if problem is not None:
                await error_response(400, problem, {"Connection": "close"})(scope, receive, send)
                return
        await self.app(scope, receive, send)


class H11Protocol(_UvicornH11Protocol):
    """uvicorn's h11 protocol, answering unparseable requests with ``{"detail", "status": 400, "request_id": null}``
    (and the server's default headers: ``Server``, ``Date``) instead of a plain-text line. A request whose head was
    fine but whose body framing breaks (a bad chunk) is already with the app: it is then treated as disconnected."""

    def send_400_response(self, msg: str) -> None:
        body = json.dumps({"detail": PARSE_ERROR, "status": 400, "request_id": None}).encode()
        headers = [
            *self.server_state.default_headers,
            (b"content-type", b"application/json"),
            (b"content-length", str(len(body)).encode()),
            (b"connection", b"close"),
        ]
        try:
            for event in (h11.Response(status_code=400, headers=headers, reason=b"Bad Request"), h11.Data(data=body)):
                self.transport.write(self.conn.send(event))
            self.transport.write(self.conn.send(h11.EndOfMessage()))
        except h11.LocalProtocolError:  # a response had already begun: nothing more can be said on this connection
            pass
        self.transport.close()
        if self.cycle is not None and not self.cycle.response_complete:
            # the body of a request already handed to the app was malformed: its answer goes nowhere (as when the
            # client disconnects), and a read of the body gets http.disconnect
            self.cycle.disconnected = True
            self.cycle.message_event.set()
