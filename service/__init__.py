"""The GLFeat feature-extraction service: FastAPI, dynamic batching, msgpack wire format, Prometheus metrics.

``glfeat serve`` (or ``python -m service``) runs it; :func:`service.app.create_app` builds the ASGI app.
"""

from .app import create_app
from .settings import Settings

__all__ = ["Settings", "create_app"]
