"""Inference processes: on the CPU, each inference thread hands the images it runs to a process of its own.

An inference thread in the server process shares the interpreter lock with the event loop and the worker pool: a
torch operation gives the lock up while it computes and takes it back when it returns (some operations also in
between), so the cores wait whenever the HTTP side runs Python at that moment. In a process of its own an image's
decoding, preparing and extraction never wait for the HTTP side, nor the HTTP side for them. The inference thread
keeps everything else it did (gathering batches, deadlines, the speed estimate, metrics) and only waits for its
process, which runs the same code as the thread would (:func:`glfeat_service.pipeline.decode_and_predict`) with the
same model and the same torch threads, so the features are the same.

Transfer: the encoded image, its options and its checked header go down a pipe; the features come back through
a block of shared memory sized for ``max_keypoints`` keypoints (the pipe carries only their count and timings) and
are copied out once. The block is an anonymous memory file (Linux ``memfd_create``) whose descriptor goes to the
process over the pipe: it has no name to leak and no ``/dev/shm`` size limit, and it is freed with the last
process that maps it.

Failures: an image the decoder refuses comes back as its :class:`~glfeat_service.decode.ImageError` (same status,
same message); any other error in the process fails that image alone, its traceback in the server log. A process
that dies (killed, out of memory) is replaced, and the image it was running (or was about to) goes to the
replacement; an image during which two processes die in turn fails alone (500). The processes ignore SIGINT and
SIGTERM (the server drains and closes them) and exit when their pipe closes, so none outlives the server.
"""

from __future__ import annotations

import contextlib
import logging
import mmap
import multiprocessing
import os
import signal
import threading
import traceback
from multiprocessing import reduction
from typing import Any

import numpy as np

from glfeat.features import Features

from .decode import ImageError

log = logging.getLogger("glfeat.service")

#: Whether this system has what the processes need (Linux: anonymous memory files); elsewhere threads run the images.
AVAILABLE = hasattr(os, "memfd_create")
#: Seconds a new inference process may take to import torch, load the model and warm up.
START_TIMEOUT_S = 120.0
#: Seconds a closing process gets to exit before it is killed.
CLOSE_TIMEOUT_S = 10.0
_F32 = np.dtype(np.float32).itemsize


class InferenceProcessError(RuntimeError):
    """The inference process failed on an image (it raised, or it died); the image fails alone (500)."""


def _layout(max_keypoints: int, dim: int) -> tuple[int, int, int]:
    """Byte offsets of keypoints and scores in the shared block, and its size (descriptors first)."""
    keypoints_at = max_keypoints * dim * _F32
    scores_at = keypoints_at + max_keypoints * 2 * _F32
    return keypoints_at, scores_at, scores_at + max_keypoints * _F32


class InferenceProcess:
    """One inference process and its pipe and shared block; :meth:`run` is called from one thread at a time.

    Args:
        checkpoint: the model as :meth:`glfeat.GLFeat.checkpoint` gives it (the process loads it on the CPU).
        max_keypoints: most keypoints of one result (the server's ``max_keypoints_limit``).
        precision: the server's resolved precision (the warm-up's).
        threads: torch intra-op threads of the process.
        nice: niceness added to the server's (Linux), as for the inference threads; a replacement started from a
            lowered inference thread gets the same.
        retain_freed_memory: see :mod:`glfeat.allocator`.
        log_level, log_format: the server's logging (:func:`glfeat_service.logs.configure`).
    """

    def __init__(
        self,
        checkpoint: dict,
        *,
        max_keypoints: int,
        precision: str,
        threads: int = 1,
        nice: int = 0,
        retain_freed_memory: bool = True,
        log_level: str = "info",
        log_format: str = "text",
    ) -> None:
        self.dim = int(checkpoint["config"]["descriptor_dim"])
        self.max_keypoints = max_keypoints
        niceness = min(os.getpriority(os.PRIO_PROCESS, os.getpid()) + nice, 19) if hasattr(os, "getpriority") else 0
        self._args = (checkpoint, precision, threads, niceness, retain_freed_memory, log_level, log_format)
        self._keypoints_at, self._scores_at, size = _layout(max_keypoints, self.dim)
        self._size = size
        self._fd = os.memfd_create("glfeat-features", os.MFD_CLOEXEC)
        os.ftruncate(self._fd, size)
        self._block = mmap.mmap(self._fd, size)
        self._process: multiprocessing.process.BaseProcess | None = None
        self._conn = None
        self._lock = threading.Lock()
        self.started = 0  # processes started so far (replacements included)
        self.sent = 0  # images sent to them

    @property
    def pid(self) -> int | None:
        return self._process.pid if self._process is not None else None

    def start(self) -> None:
        """Start the process (returns at once; :meth:`wait_ready` waits for it)."""
        ctx = multiprocessing.get_context("spawn")  # never fork a process that holds torch threads
        parent, child = ctx.Pipe()
        self._process = ctx.Process(
            target=_main, args=(child, self._size, self.max_keypoints, *self._args), daemon=True,
            name="glfeat-inference",
        )  # fmt: skip
        self._process.start()
        child.close()
        self._conn = parent
        reduction.send_handle(parent, self._fd, self._process.pid)
        self.started += 1

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Block until the process has loaded the model and warmed up; ``RuntimeError`` when it cannot."""
        if not self._conn.poll(timeout_s):
            self._kill()
            raise RuntimeError(f"the inference process did not start within {timeout_s:.0f} s")
        try:
            reply = self._conn.recv()
        except (EOFError, OSError):
            code = self._process.exitcode if self._process is not None else None
            raise RuntimeError(f"the inference process exited while starting (exit code {code})") from None
        if reply[0] != "ready":
            self._kill()
            raise RuntimeError(f"the inference process failed to start:\n{reply[1]}")

    def run(self, data: bytes, config: Any, header: tuple) -> Any:
        """Decode, prepare and extract one image in the process: ``(features, decode seconds)``, or the exception
        that fails the image (an :class:`ImageError` or :class:`InferenceProcessError`). When the process dies
        meanwhile the image goes to its replacement, once."""
        job = (data, config, header)
        with self._lock:
            for attempt in (1, 2):
                if self._process is None or not self._process.is_alive():
                    self._replace("it had exited")
                try:
                    self._conn.send(job)
                    self.sent += 1
                    return self._result(self._conn.recv())
                except (EOFError, OSError):
                    self._process.join(1.0)
                    code = self._process.exitcode
                    self._replace(f"it died (exit code {code}) while running an image (attempt {attempt} of 2)")
            return InferenceProcessError(f"two inference processes died in turn while running this image ({code})")

    def _result(self, reply: tuple) -> Any:
        kind = reply[0]
        if kind == "image error":
            return ImageError(reply[1], reply[2])
        if kind == "error":
            log.error("inference process error:\n%s", reply[1])
            return InferenceProcessError(reply[1].strip().splitlines()[-1])
        _, count, image_size, decode_s = reply
        buf, dim = self._block, self.dim
        features = Features(
            keypoints=np.frombuffer(buf, np.float32, count * 2, self._keypoints_at).reshape(count, 2).copy(),
            scores=np.frombuffer(buf, np.float32, count, self._scores_at).copy(),
            descriptors=np.frombuffer(buf, np.float32, count * dim, 0).reshape(count, dim).copy(),
            image_size=tuple(image_size),
        )
        return features, decode_s

    def _replace(self, why: str) -> None:
        log.error("inference process %s: %s; starting a new one", self.pid, why)
        self._kill()
        self.start()
        self.wait_ready()

    def _kill(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._process is not None:
            if self._process.is_alive():
                self._process.kill()
            self._process.join(CLOSE_TIMEOUT_S)
            self._process = None

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> None:
        """Ask the process to exit (killed after ``timeout_s``) and free the shared block."""
        with self._lock:
            if self._conn is not None:
                with contextlib.suppress(OSError):
                    self._conn.send(None)
            if self._process is not None:
                self._process.join(timeout_s)
            self._kill()
            self._block.close()
            if self._fd >= 0:
                os.close(self._fd)
                self._fd = -1


def _main(conn, block_size: int, max_keypoints: int, checkpoint: dict, precision: str, threads: int, niceness: int,
          retain: bool, log_level: str, log_format: str) -> None:  # fmt: skip
    """The inference process: load the model, warm up, then decode, prepare and extract images until the pipe
    closes or ``None`` arrives."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the server stops us
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    fd = reduction.recv_handle(conn)
    block = mmap.mmap(fd, block_size)
    os.close(fd)  # the mapping keeps the memory
    try:
        if retain:
            from glfeat.allocator import retain_freed_memory

            retain_freed_memory()
        if hasattr(os, "setpriority"):
            with contextlib.suppress(OSError):  # below the inherited niceness needs a privilege: keep that one
                os.setpriority(os.PRIO_PROCESS, 0, niceness)
        import torch

        import glfeat
        from glfeat.config import ExtractConfig

        from . import logs, pipeline

        logs.configure(log_level, log_format)
        torch.set_num_threads(threads)
        model = glfeat.GLFeat.from_checkpoint(checkpoint).eval()
        model.cpu_threads = threads
        dim = model.config.descriptor_dim
        keypoints_at, scores_at, _ = _layout(max_keypoints, dim)
        warm = pipeline.prepare(model, pipeline.warmup_image(), ExtractConfig(precision=precision))
        pipeline.predict(model, [warm], 1, 1)
    except Exception:
        conn.send(("failed", traceback.format_exc()))
        return
    conn.send(("ready", None))
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            break
        if job is None:
            break
        data, config, header = job
        try:
            outcome = pipeline.decode_and_predict(model, data, header, config)
            if isinstance(outcome, ImageError):
                reply = ("image error", outcome.status, outcome.detail)
            else:
                features, decode_s = outcome
                count = len(features)
                if count > max_keypoints:
                    raise ValueError(f"{count} keypoints exceed the shared block's {max_keypoints}")
                buf = block
                np.frombuffer(buf, np.float32, count * dim, 0)[:] = features.descriptors.reshape(-1)
                np.frombuffer(buf, np.float32, count * 2, keypoints_at)[:] = features.keypoints.reshape(-1)
                np.frombuffer(buf, np.float32, count, scores_at)[:] = features.scores
                reply = ("ok", count, tuple(int(v) for v in features.image_size), decode_s)
        except Exception:
            reply = ("error", traceback.format_exc())
        try:
            conn.send(reply)
        except OSError:
            break
    block.close()
