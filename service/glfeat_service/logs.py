"""Request ids and log lines.

Every request has an id: the caller's ``X-Request-ID`` when it is 1 to 128 characters of ``[A-Za-z0-9._-]``, else a
new one (uuid4, hex). ``asgi-correlation-id``'s middleware keeps it in a context variable for the request's duration
and echoes it on every response; the log filter puts it on every log record made while the request runs (also in
the worker pool, which runs a request's steps in a copy of its context; batches of several requests on the
inference thread log without one), and error bodies carry it as ``request_id``.

Log lines are text (``... [request id] logger: message``) or, for log shippers, one JSON object per line
(``{"time", "level", "logger", "message", "request_id"}`` plus ``exc_info`` when there is one).
"""

from __future__ import annotations

import json
import logging
import re
import sys
import uuid

from asgi_correlation_id import CorrelationIdFilter, correlation_id

HEADER = "X-Request-ID"
_VALID = re.compile(r"[A-Za-z0-9._-]{1,128}")
TEXT_FORMAT = "%(asctime)s %(levelname)s [%(correlation_id)s] %(name)s: %(message)s"


def valid_request_id(value: str) -> bool:
    """Whether a caller's id may be kept: 1 to 128 characters of letters, digits, ``.``, ``_`` and ``-``."""
    return _VALID.fullmatch(value) is not None


def new_request_id() -> str:
    return uuid.uuid4().hex


def current_request_id() -> str | None:
    """The id of the request being handled in this context, or None outside a request."""
    return correlation_id.get()


class JsonFormatter(logging.Formatter):
    """One JSON object per record."""

    def format(self, record: logging.LogRecord) -> str:
        line = {
            "time": self.formatTime(record, "%Y-%m-%dT%H:%M:%S%z"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
            "request_id": getattr(record, "correlation_id", None),
        }
        if record.exc_info:
            line["exc_info"] = self.formatException(record.exc_info)
        return json.dumps(line, ensure_ascii=False)


def configure(level: str, fmt: str = "text") -> None:
    """The root logger writes to stderr, each record with its request id (``-`` outside requests), as text or JSON."""
    handler = logging.StreamHandler(sys.stderr)
    handler.addFilter(CorrelationIdFilter(default_value="-"))
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(TEXT_FORMAT))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
