"""Time bounds on reading a request body: :class:`BodyTimeMiddleware` (pure ASGI).

A request whose body trickles in holds whatever the handler took before reading it (an admission slot, a worker)
for as long as the client likes. This middleware bounds the read: the whole body must arrive within ``timeout_s``
of the request's arrival and, after ``grace_s``, at an average of at least ``min_rate`` bytes per second since
arrival. A request that falls behind is answered **408** with the documented error body and ``Connection: close``
(the server closes the connection once that answer is out), and the handler's pending read gets
``http.disconnect``, so it lets go of everything at once.

Only reads of the body are timed: a handler that never reads its body is not affected, and once the body is
complete every later ``receive`` passes through unchanged.
"""

from __future__ import annotations

import asyncio

from .errors import error_response


class BodyTimeMiddleware:
    """Pure ASGI middleware: 408 and a closed connection for a body that arrives too slowly.

    Args:
        app: the ASGI app to wrap.
        timeout_s: the whole body must have arrived this long after the request did.
        min_rate: bytes per second, averaged from the request's arrival, that the body must keep up after
            ``grace_s`` (0: no rate bound).
        grace_s: how long a body may lag behind ``min_rate`` at its start (connection set-up, a client's first
            write).
    """

    def __init__(self, app, timeout_s: float, min_rate: float, grace_s: float = 2.0) -> None:
        self.app = app
        self.timeout_s = timeout_s
        self.min_rate = min_rate
        self.grace_s = grace_s

    def _deadline(self, start: float, received: int) -> float:
        """The loop time at which a body with ``received`` bytes so far falls behind a bound."""
        deadline = start + self.timeout_s
        if self.min_rate > 0:
            deadline = min(deadline, start + max(self.grace_s, received / self.min_rate))
        return deadline

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        loop = asyncio.get_running_loop()
        start = loop.time()
        received = 0
        complete = False
        timed_out = False
        response_started = False
        answered = False  # the 408 went out

        async def timed_receive():
            nonlocal received, complete, timed_out, answered
            if complete:
                return await receive()
            if timed_out:
                return {"type": "http.disconnect"}
            remaining = self._deadline(start, received) - loop.time()
            try:
                if remaining <= 0:
                    raise TimeoutError
                message = await asyncio.wait_for(receive(), remaining)
            except TimeoutError:
                timed_out = True
                if not response_started:
                    detail = (
                        f"the request body did not arrive in time: {received} bytes in {loop.time() - start:.1f} s "
                        f"(the whole body must arrive within {self.timeout_s:g} s, at {self.min_rate:g} bytes/s "
                        f"or more after the first {self.grace_s:g} s)"
                    )
                    answered = True
                    await error_response(408, detail, {"Connection": "close"})(scope, receive, guarded_send)
                return {"type": "http.disconnect"}
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                complete = not message.get("more_body", False)
            else:
                complete = True
            return message

        async def guarded_send(message):
            nonlocal response_started
            if message["type"] == "http.response.start":
                response_started = True
            await send(message)

        async def app_send(message):
            if answered:  # the 408 is the answer; whatever the handler says after its disconnect goes nowhere
                return
            await guarded_send(message)

        await self.app(scope, timed_receive, app_send)
