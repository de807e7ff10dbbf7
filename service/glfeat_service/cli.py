"""``glfeat serve`` / ``python -m glfeat_service``: flags mirror the :class:`~glfeat_service.settings.Settings` fields.

Every flag is optional; an unset flag keeps the ``GLFEAT_*`` environment value or the default.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import logging
import signal
import sys
import types
import typing
from collections.abc import Callable
from typing import Any, Literal

import uvicorn

from . import logs
from .settings import Settings

log = logging.getLogger("glfeat.service")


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


class DeviceError(ValueError):
    """The ``device`` setting names a device this process cannot use; the message says which and why."""


def check_device(device: str | None) -> None:
    """Raise :class:`DeviceError` unless ``device`` (``cpu``, ``cuda`` or ``cuda:N``; None: automatic) is usable."""
    if device is None:
        return
    import torch

    flag = f"--device {device}"
    try:
        parsed = torch.device(device)
    except (RuntimeError, ValueError):
        parsed = None
    if parsed is None or parsed.type not in ("cpu", "cuda"):
        raise DeviceError(f"{flag}: unknown device; use cpu, cuda or cuda:N")
    if parsed.type == "cpu":
        return
    if torch.version.cuda is None and getattr(torch.version, "hip", None) is None:
        raise DeviceError(f"{flag}: this torch build has no CUDA support (torch {torch.__version__}); use --device cpu")
    count = torch.cuda.device_count()
    if count == 0:
        raise DeviceError(
            f"{flag}: no CUDA device is visible (torch {torch.__version__}, CUDA {torch.version.cuda}); "
            "check the driver and CUDA_VISIBLE_DEVICES, or use --device cpu"
        )
    if parsed.index is not None and parsed.index >= count:
        devices = "cuda:0" if count == 1 else f"cuda:0 to cuda:{count - 1}"
        raise DeviceError(f"{flag}: there {'is' if count == 1 else 'are'} {count} CUDA device(s) ({devices})")


def freeze_startup_objects() -> int:
    """Collect once, then move every object alive (modules, the model, the app) to the collector's permanent
    generation: a full collection later looks only at objects made while serving, instead of pausing every thread
    (the GIL) for the ~10^5 objects of the loaded process. Returns how many objects are frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


class DrainingServer(uvicorn.Server):
    """uvicorn's server with a grace period before its graceful shutdown.

    The first SIGTERM or SIGINT calls ``on_drain`` (``/readyz`` turns 503) and keeps the port open, serving every
    request, for ``grace_s`` seconds, so that load balancers and probes see the 503 and stop routing here. Then
    uvicorn's shutdown runs: the port closes, in-flight requests finish (bounded by ``timeout_graceful_shutdown``),
    the lifespan ends. A second signal during the grace period ends the grace at once; a SIGINT during the drain
    cancels what is still running (uvicorn's forced exit). Signals are not re-raised after the shutdown, so the
    process exits with status 0.
    """

    def __init__(self, config: uvicorn.Config, grace_s: float, on_drain: Callable[[], None]) -> None:
        super().__init__(config)
        self.grace_s = grace_s
        self.on_drain = on_drain
        self.draining = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._grace_timer: asyncio.TimerHandle | None = None

    async def serve(self, sockets=None) -> None:
        self._loop = asyncio.get_running_loop()
        await super().serve(sockets)

    async def startup(self, sockets=None) -> None:
        await super().startup(sockets)  # the lifespan's start-up (the model loaded), then the listening sockets
        if self.started:
            log.info("start-up objects kept out of garbage collection: %d (gc.freeze)", freeze_startup_objects())

    def handle_exit(self, sig: int, frame: types.FrameType | None) -> None:
        # a signal handler: set flags only; the logging and the drain callback run on the event loop
        if self.should_exit:
            if sig == signal.SIGINT:
                self.force_exit = True
            return
        if self.draining or self.grace_s <= 0 or self._loop is None or not self.started:
            self.should_exit = True
            self._soon(self._stopping, sig)
            return
        self.draining = True
        self._soon(self._begin_drain, sig)

    def _soon(self, callback, *args) -> None:
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(callback, *args)

    def _begin_drain(self, sig: int) -> None:
        self.on_drain()
        if self.should_exit:  # a second signal came first
            return
        log.info(
            "%s: /readyz answers 503; still serving for %.3g s, then draining in-flight requests",
            signal.Signals(sig).name,
            self.grace_s,
        )
        self._grace_timer = asyncio.get_running_loop().call_later(self.grace_s, self._end_grace)

    def _end_grace(self) -> None:
        self.should_exit = True

    def _stopping(self, sig: int) -> None:
        if self._grace_timer is not None:
            self._grace_timer.cancel()
        self.on_drain()
        log.info("%s: no longer accepting connections; draining in-flight requests", signal.Signals(sig).name)


def serve(settings: Settings) -> int:
    """Load the model, then run uvicorn until SIGINT/SIGTERM: ``/readyz`` turns 503 for ``shutdown_grace_s`` while
    requests are still served, then the port closes and in-flight requests finish. Returns 0 after that drain."""
    from glfeat.allocator import retain_freed_memory

    from .app import create_app
    from .auth import AccessConfigError, check_startup, is_loopback
    from .framing import H11Protocol
    from .quota import parse_rate_limit
    from .runtime import StartupError, load_model

    # first, before anything allocates: every thread started from here on shares one heap that keeps freed memory
    retained = settings.retain_freed_memory and retain_freed_memory()
    try:
        check_device(settings.device)  # a device torch cannot use: one line, before anything else is said or loaded
    except DeviceError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    logs.configure(settings.log_level, settings.log_format)
    if retained:
        logging.getLogger("glfeat.service").info("malloc keeps freed memory in one heap (glfeat.allocator)")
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
    server = DrainingServer(config, grace_s=settings.shutdown_grace_s, on_drain=app.state.runtime.begin_drain)
    server.run()
    return 0 if server.started else 1


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``glfeat serve``; returns the exit status."""
    try:
        settings = parse_settings(argv)
    except ValueError as err:  # pydantic's ValidationError is a ValueError
        print(f"error: invalid settings:\n{err}", file=sys.stderr)
        return 2
    try:
        return serve(settings)
    except KeyboardInterrupt:  # Ctrl-C before the server took over the signals (e.g. while the model loads)
        print("interrupted", file=sys.stderr)
        return 130
