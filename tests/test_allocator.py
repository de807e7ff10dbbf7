"""glfeat.allocator: glibc keeps freed feature-map memory, so repeated large allocations stop faulting pages in."""

from __future__ import annotations

import ctypes.util
import subprocess
import sys
import textwrap

import pytest

from glfeat import allocator

GLIBC = sys.platform.startswith("linux") and allocator._glibc() is not None
needs_glibc = pytest.mark.skipif(not GLIBC, reason="glibc malloc only")

# 20 rounds of allocating, touching and freeing maps of 16, 8 and 16 MiB (a 16-channel float32 map at 640x480 is 20 MB),
# as one extraction does: freeing them leaves more free memory at the heap's top than glibc's (dynamic) trim
# threshold, and glibc gives it back to the kernel
FAULTS = textwrap.dedent(
    """
    import resource, sys
    import numpy as np
    from glfeat.allocator import retain_freed_memory
    if sys.argv[1] == "retain":
        assert retain_freed_memory()
    def one_round():
        a, b, c = np.ones(1 << 24, np.uint8), np.ones(1 << 23, np.uint8), np.ones(1 << 24, np.uint8)
        del a, b, c
    one_round()  # first touch of the heap, not counted
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        one_round()
    print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    """
)


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", FAULTS, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


@needs_glibc
def test_retained_memory_is_reused_without_page_faults():
    default, retained = _faults("default"), _faults("retain")
    assert default > 2000  # of 204,800 pages touched, those glibc gave back fault in again
    assert retained < 200  # the same pages reused warm


@needs_glibc
def test_applies_on_glibc():
    assert ctypes.util.find_library("c")
    assert allocator.retain_freed_memory() is True


@pytest.mark.parametrize(
    "kwargs",
    [{"trim_threshold": 0}, {"mmap_threshold": -1}, {"mmap_threshold": allocator.MMAP_THRESHOLD_MAX + 1},
     {"trim_threshold": 1.5}, {"trim_threshold": True}],
)  # fmt: skip
def test_bad_thresholds_are_rejected(kwargs):
    with pytest.raises(ValueError, match="threshold"):
        allocator.retain_freed_memory(**kwargs)


@pytest.mark.parametrize("value", ["0", "false", "Off", "no"])
def test_environment_turns_the_commands_call_off(monkeypatch, value):
    monkeypatch.setenv("GLFEAT_RETAIN_FREED_MEMORY", value)
    assert allocator.retain_unless_disabled() is False


@needs_glibc
def test_environment_default_is_on(monkeypatch):
    monkeypatch.delenv("GLFEAT_RETAIN_FREED_MEMORY", raising=False)
    assert allocator.retain_unless_disabled() is True
