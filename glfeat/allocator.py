"""Keep freed heap memory inside the process (glibc malloc), so that each inference reuses warm pages.

Every CPU extraction allocates and frees tens of megabytes of feature maps (at 640x480 one 16-channel float32 map
is 20 MB). glibc serves blocks above its mmap threshold with fresh ``mmap`` pages and unmaps them at ``free``, so the
next image faults every page in again and the kernel zeroes it (``bench/allocator.py`` measures what that costs).
Raising the mmap threshold to glibc's maximum and the trim threshold keeps that memory in the heap for the next
image, and one heap for all threads keeps it there when several threads extract (a thread's own glibc heap is
unmapped piece by piece as it empties). The price is that the process keeps its peak heap (it stays reusable, for
any size).

Process-wide, and on by default for CPU inference: :meth:`glfeat.GLFeat.from_pretrained` on the CPU, the service
and the ``glfeat`` commands call :func:`retain_unless_disabled` (``GLFEAT_RETAIN_FREED_MEMORY=0`` keeps glibc's
defaults). It does nothing off glibc (macOS, musl, Windows).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["retain_freed_memory"]

# glibc's malloc.h
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
#: glibc's largest mmap threshold on 64-bit systems (HEAP_MAX / 2 = 32 MiB); larger blocks are always mmapped
MMAP_THRESHOLD_MAX = 32 * 1024 * 1024


def retain_freed_memory(
    trim_threshold: int = 1 << 30, mmap_threshold: int = MMAP_THRESHOLD_MAX, arenas: int | None = 1
) -> bool:
    """Tell glibc malloc to keep freed blocks up to ``mmap_threshold`` bytes in the heap, to return heap memory
    to the system only when more than ``trim_threshold`` bytes are free at its top, and to serve every thread
    from at most ``arenas`` heaps (None: glibc's default, eight per core).

    One heap is what lets several inference threads reuse warm memory: glibc gives each new thread a heap of its own
    (an *arena*) made of 64 MiB mappings, and unmaps a mapping whenever everything in it is freed, which one
    extraction's feature maps do; the next image then faults every page in again. The process's main heap is only
    given back above ``trim_threshold``. The limit holds for threads whose first allocation comes after this call
    (call it before starting them) and once glibc has made its eighth arena it no longer changes.

    Returns:
        True when both settings were applied; False off Linux/glibc or when glibc refused a value.

    Raises:
        ValueError: a threshold is not a positive number of bytes, or ``mmap_threshold`` exceeds glibc's maximum.
    """
    for name, value in (("trim_threshold", trim_threshold), ("mmap_threshold", mmap_threshold)):
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise ValueError(f"{name} must be a positive number of bytes, got {value!r}")
    if arenas is not None and (not isinstance(arenas, int) or isinstance(arenas, bool) or arenas <= 0):
        raise ValueError(f"arenas must be a positive number of heaps or None, got {arenas!r}")
    if mmap_threshold > MMAP_THRESHOLD_MAX:
        raise ValueError(
            f"mmap_threshold must be at most {MMAP_THRESHOLD_MAX} bytes, glibc's limit; got {mmap_threshold}"
        )
    libc = _glibc()
    if libc is None:
        return False
    ok_trim = libc.mallopt(_M_TRIM_THRESHOLD, min(trim_threshold, 2**31 - 1))
    ok_mmap = libc.mallopt(_M_MMAP_THRESHOLD, mmap_threshold)
    ok_arenas = arenas is None or libc.mallopt(_M_ARENA_MAX, arenas)
    return bool(ok_trim) and bool(ok_mmap) and bool(ok_arenas)


def retain_unless_disabled(enabled: bool | None = None) -> bool:
    """What the commands and loading call at start-up: :func:`retain_freed_memory` when ``enabled``; ``None``
    (default): unless ``GLFEAT_RETAIN_FREED_MEMORY`` is ``0`` / ``false`` / ``no`` / ``off``. Returns whether it was
    applied."""
    if enabled is None:
        enabled = os.environ.get("GLFEAT_RETAIN_FREED_MEMORY", "1").strip().lower() not in {"0", "false", "no", "off"}
    return retain_freed_memory() if enabled else False


def _glibc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.gnu_get_libc_version  # noqa: B018 - only glibc has it (musl does not)
    except (OSError, AttributeError):
        return None
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    libc.mallopt.restype = ctypes.c_int
    return libc
