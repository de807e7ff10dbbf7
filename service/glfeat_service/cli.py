"""``glfeat serve`` / ``python -m glfeat_service``: flags mirror the :class:`~glfeat_service.settings.Settings` fields.

Every flag is optional; an unset flag keeps the ``GLFEAT_*`` environment value or the default.
"""

from __future__ import annotations

import argparse
import logging
import sys
import types
import typing
from typing import Any, Literal

from . import logs
from .settings import Settings


def _flag_type(annotation: Any) -> tuple[Any, list | None]:
    """The argparse ``type`` and ``choices`` for a settings annotation (``X | None`` unwrapped)."""
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        annotation = next(a for a in args if a is not type(None))
        args = typing.get_args(annotation)
    if typing.get_origin(annotation) is Literal:
        return str, list(args)
    return annotation, None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="glfeat serve",
        description="Run the GLFeat feature-extraction service (FastAPI + uvicorn, dynamic batching). "
        "Each flag is also an environment variable GLFEAT_<NAME>, e.g. --max-batch-size = GLFEAT_MAX_BATCH_SIZE.",
        argument_default=argparse.SUPPRESS,
    )
    for name, field in Settings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        help_text = f"{field.description or name} (env GLFEAT_{name.upper()}, default {field.default!r})"
        kind, choices = _flag_type(field.annotation)
        if kind is bool:
            parser.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, help=help_text)
        else:
            parser.add_argument(flag, dest=name, type=kind, choices=choices, help=help_text)
    return parser


def parse_settings(argv: list[str] | None = None) -> Settings:
    """Settings from the environment, overridden by the flags in ``argv``."""
    args = build_parser().parse_args(argv)
    return Settings(**vars(args))


def serve(settings: Settings) -> int:
    """Load the model, then run uvicorn until SIGINT/SIGTERM (in-flight requests finish first)."""
    import uvicorn

    from glfeat.allocator import retain_freed_memory

    from .app import create_app
    from .auth import AccessConfigError, check_startup, is_loopback
    from .framing import H11Protocol
    from .quota import parse_rate_limit
    from .runtime import StartupError, load_model

    logs.configure(settings.log_level, settings.log_format)
    if settings.retain_freed_memory and retain_freed_memory():
        logging.getLogger("glfeat.service").info("malloc keeps freed memory (glfeat.allocator)")
    try:
        check_startup(settings)  # keys file, open access off loopback, rate limit: before the model loads
        parse_rate_limit(settings.rate_limit)
        model = load_model(settings)  # fail here, before binding the port, with a clear message
        app = create_app(settings, model=model)
    except (StartupError, AccessConfigError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if not settings.api_keys_file and not is_loopback(settings.host):
        logging.getLogger("glfeat.service").warning(
            "serving WITHOUT API keys on %s (--allow-unauthenticated): anyone who can reach it can use it",
            settings.host,
        )
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        log_config=None,  # uvicorn's loggers go through the root handler of logs.configure (request ids, JSON)
        access_log=False,  # the service writes its own access line per request, with its request id and key id
        lifespan="on",
        timeout_graceful_shutdown=int(settings.request_timeout_s) + 5,
        http=H11Protocol,  # h11, answering requests it cannot parse with the JSON error body
        server_header=False,
        headers=[("Server", "glfeat")],  # no server name or version
    )
    server = uvicorn.Server(config)
    server.run()
    return 0 if server.started else 1


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``glfeat serve``; returns the exit status."""
    try:
        settings = parse_settings(argv)
    except ValueError as err:  # pydantic's ValidationError is a ValueError
        print(f"error: invalid settings:\n{err}", file=sys.stderr)
        return 2
    return serve(settings)
