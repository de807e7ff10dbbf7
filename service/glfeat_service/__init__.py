"""The GLFeat feature-extraction service: FastAPI, dynamic batching, msgpack wire format, Prometheus metrics.

``glfeat serve`` (or ``python -m glfeat_service``) runs it; :func:`glfeat_service.app.create_app` builds the ASGI app.
``create_app`` and ``Settings`` are imported on first use (``lazy_loader``), so ``glfeat keys`` does not load the app.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import lazy_loader

__getattr__, __dir__, _ = lazy_loader.attach(__name__, submod_attrs={"app": ["create_app"], "settings": ["Settings"]})
__all__ = ["Settings", "create_app"]

if TYPE_CHECKING:
    from .app import create_app
    from .settings import Settings
