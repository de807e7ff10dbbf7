"""The GLFeat feature-extraction service: FastAPI, dynamic batching, msgpack wire format, Prometheus metrics.

``glfeat serve`` (or ``python -m glfeat_service``) runs it; :func:`glfeat_service.app.create_app` builds the ASGI app.
``create_app`` and ``Settings`` are imported on first use (PEP 562), so ``glfeat keys`` does not load the app.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__all__ = ["Settings", "create_app"]

_SOURCES = {"create_app": ".app", "Settings": ".settings"}

if TYPE_CHECKING:
    from .app import create_app
    from .settings import Settings


def __getattr__(name: str):
    try:
        source = _SOURCES[name]
    except KeyError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    value = getattr(importlib.import_module(source, __name__), name)
    globals()[name] = value
    return value
