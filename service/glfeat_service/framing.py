"""Request framing and the HTTP parser's own answers.

* :class:`FramingMiddleware` (pure ASGI): 400 with the error body and ``Connection: close`` for a request whose body
  length is ambiguous. h11 (uvicorn's parser) reads a request with both ``Content-Length`` and
  ``Transfer-Encoding: chunked`` by its chunks and hands both headers on; a proxy in front that goes by the
  ``Content-Length`` would see another request boundary (request smuggling), so such a request is refused here and
  its connection closed. Several ``Content-Length`` headers, a list value and a transfer coding other than
  ``chunked`` are refused too (h11 already refuses most of them; other servers may not).
* :class:`H11Protocol`: uvicorn's h11 protocol whose answer to a request it cannot parse (bad request line, header
  or chunk framing) is the documented JSON error body instead of plain text, and which closes a connection whose
  client is still sending its body in two steps (:class:`LingeringTransport`). ``glfeat serve`` runs uvicorn with
  it.
"""

from __future__ import annotations

import asyncio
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


#: how long a connection closed in the middle of its request body keeps reading (and dropping) what the client sends
LINGER_S = 2.0


class LingeringTransport:
    """A connection's transport whose :meth:`close`, while the client is still sending its request body (an answer
    such as 408 went out before the body was complete), first ends only the server's side: the answer is followed by
    a FIN, whatever the client sends next is read and dropped, and the socket closes when the client closes its side
    or after :data:`LINGER_S`. Closing a socket that holds unread bytes makes the kernel send a reset, which can
    destroy the answer on its way to the client. Everything else is the wrapped transport's."""

    def __init__(self, transport: asyncio.Transport, still_sending) -> None:
        self._transport = transport
        self._still_sending = still_sending
        self._timer: asyncio.TimerHandle | None = None

    def __getattr__(self, name: str):
        return getattr(self._transport, name)

    @property
    def lingering(self) -> bool:
        return self._timer is not None

    def close(self) -> None:
        transport = self._transport
        if self._timer is not None or transport.is_closing():
            return
        if not self._still_sending() or not transport.can_write_eof():
            transport.close()
            return
        transport.write_eof()  # a FIN once the answer is out
        transport.resume_reading()  # flow control may have paused it
        self._timer = asyncio.get_running_loop().call_later(LINGER_S, self.abort_linger)

    def abort_linger(self) -> None:
        """End the lingering now: the client closed its side, the time is up, or the connection is gone."""
        if self._timer is not None:
            self._timer.cancel()
        self._transport.close()


class H11Protocol(_UvicornH11Protocol):
    """uvicorn's h11 protocol, answering unparseable requests with ``{"detail", "status": 400, "request_id": null}``
    (and the server's default headers: ``Server``, ``Date``) instead of a plain-text line. A request whose head was
    fine but whose body framing breaks (a bad chunk) is already with the app: it is then treated as disconnected.

    Its transport is a :class:`LingeringTransport`: a connection closed while its client is still sending the request
    body drops what arrives after the answer until the client closes or :data:`LINGER_S` passes."""

    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self.transport = LingeringTransport(transport, lambda: self.conn.their_state is h11.SEND_BODY)

    def data_received(self, data: bytes) -> None:
        if self.transport.lingering:
            return  # the rest of a body that has been answered already
        super().data_received(data)

    def eof_received(self) -> None:
        if self.transport.lingering:
            self.transport.abort_linger()

    def connection_lost(self, exc: Exception | None) -> None:
        if self.transport.lingering:
            self.transport.abort_linger()
        super().connection_lost(exc)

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
