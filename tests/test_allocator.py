"""glfeat.allocator: glibc keeps freed feature-map memory, so repeated large allocations stop faulting pages in."""

from __future__ import annotations

import ctypes.util
import os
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


# two threads, each allocating, touching and freeing 5 maps of 24 MiB at once (more than one 64 MiB heap of a
# thread's own arena holds) 10 times over; prints the page faults of both threads
THREAD_FAULTS = textwrap.dedent(
    """
    import resource, sys, threading
    import numpy as np
    from glfeat.allocator import retain_freed_memory
    assert retain_freed_memory(arenas=None if sys.argv[1] == "glibc-arenas" else 1)
    faults, both = [], threading.Barrier(2)
    def work():
        def one_round():
            maps = [np.ones(24 << 20, np.uint8) for _ in range(5)]
            del maps
        maps = [np.ones(24 << 20, np.uint8) for _ in range(5)]
        both.wait()  # the first touch of both threads' peak at once, not counted
        del maps
        both.wait()
        before = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt
        for _ in range(10):
            one_round()
        faults.append(resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - before)
    threads = [threading.Thread(target=work) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    print(sum(faults))
    """
)


@needs_glibc
def test_threads_share_one_heap_that_keeps_freed_memory():
    """What several inference threads (the service's CPU workers, ``extract_batch(workers=...)``) do: with a heap
    per thread, glibc unmaps each freed mapping and every round faults its pages in again."""
    own_arenas = int(subprocess.run([sys.executable, "-c", THREAD_FAULTS, "glibc-arenas"], capture_output=True,
                                    text=True, check=True).stdout)  # fmt: skip
    one_heap = int(subprocess.run([sys.executable, "-c", THREAD_FAULTS, "one"], capture_output=True, text=True,
                                  check=True).stdout)  # fmt: skip
    assert own_arenas > 5_000  # of 307,200 pages each thread touches
    assert one_heap * 10 < own_arenas


# the shipped model on the CPU, extract_batch on two worker threads: minor page faults per image
WORKER_FAULTS = textwrap.dedent(
    """
    import resource
    import numpy as np
    import torch
    import glfeat
    model = glfeat.GLFeat.from_pretrained("default", device="cpu")
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    image = np.repeat(np.repeat(rng.integers(0, 256, (60, 80, 3), dtype=np.uint8), 8, axis=0), 8, axis=1)
    for _ in range(3):  # the heap grows to the peak of two threads' interleaved maps, not counted
        model.extract_batch([image] * 6, batch_size=1, workers=2)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(2):  # calls of the same size: a call prepares all its images first
        model.extract_batch([image] * 6, batch_size=1, workers=2)
    print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 12)
    """
)


@needs_glibc
def test_from_pretrained_keeps_worker_threads_from_faulting_their_maps_in():
    """What a user gets by default: ``from_pretrained`` on the CPU sets the allocator up before anything allocates,
    so the worker threads of ``extract_batch`` reuse warm memory (``GLFEAT_RETAIN_FREED_MEMORY=0``: glibc's own)."""

    def faults(env: dict[str, str]) -> float:
        run = subprocess.run([sys.executable, "-c", WORKER_FAULTS], capture_output=True, text=True, check=True,
                             env={**os.environ, **env})  # fmt: skip
        return float(run.stdout.strip().splitlines()[-1])

    glibc_default = faults({"GLFEAT_RETAIN_FREED_MEMORY": "0"})
    default = faults({})
    assert glibc_default > 1000, glibc_default  # a 640x480 extraction's maps come to tens of MB
    assert default * 4 < glibc_default, (default, glibc_default)


def test_bad_arena_counts_are_rejected():
    for arenas in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="arenas"):
            allocator.retain_freed_memory(arenas=arenas)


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


@needs_glibc
def test_an_explicit_switch_wins_over_the_environment(monkeypatch):
    monkeypatch.setenv("GLFEAT_RETAIN_FREED_MEMORY", "0")
    assert allocator.retain_unless_disabled(True) is True
    monkeypatch.setenv("GLFEAT_RETAIN_FREED_MEMORY", "1")
    assert allocator.retain_unless_disabled(False) is False


@pytest.mark.parametrize("setting", [True, False])
def test_the_service_setting_reaches_loading(monkeypatch, setting):
    """``--no-retain-freed-memory`` is passed to ``GLFeat.from_pretrained``, whatever the environment says."""
    pytest.importorskip("glfeat_service")
    from glfeat_service.runtime import load_model
    from glfeat_service.settings import Settings

    calls = []
    monkeypatch.setattr(allocator, "retain_freed_memory", lambda **kwargs: calls.append(kwargs) or True)
    monkeypatch.setenv("GLFEAT_RETAIN_FREED_MEMORY", "0" if setting else "1")
    load_model(Settings(device="cpu", retain_freed_memory=setting))
    assert calls == ([{}] if setting else [])
