"""``worker_nice``: the inference and decode threads run at a lower CPU priority than the event loop (Linux)."""

from __future__ import annotations

import sys
import threading

import pytest

from glfeat_service import Settings

from .conftest import encode, make_image, serve

PNG = {"content-type": "image/png"}

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness is Linux's")


def nice_of(tid: int) -> int:
    with open(f"/proc/self/task/{tid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[16])  # field 19 of the whole line; the first two (pid, comm) are left of the split


def test_worker_and_inference_threads_are_niced_and_the_event_loop_is_not():
    loop_nice = nice_of(threading.get_native_id())
    with serve(Settings(max_delay_ms=1.0, worker_nice=7)) as client:
        assert client.post("/extract", content=encode(make_image(64, 48)), headers=PNG).status_code == 200
        runtime = client.app.state.runtime
        workers = [t.native_id for t in runtime.pool._threads]
        inference = [t.native_id for t in runtime.batcher._threads]
        assert workers and inference
        assert {nice_of(tid) for tid in [*workers, *inference]} == {min(loop_nice + 7, 19)}
    assert nice_of(threading.get_native_id()) == loop_nice


def test_by_default_the_workers_are_niced_by_10():
    loop_nice = nice_of(threading.get_native_id())
    with serve(Settings(max_delay_ms=1.0)) as client:
        runtime = client.app.state.runtime
        assert {nice_of(t.native_id) for t in runtime.pool._threads} | {
            nice_of(t.native_id) for t in runtime.batcher._threads
        } == {min(loop_nice + 10, 19)}
    assert nice_of(threading.get_native_id()) == loop_nice


def test_worker_nice_0_leaves_every_thread_as_it_was():
    loop_nice = nice_of(threading.get_native_id())
    with serve(Settings(max_delay_ms=1.0, worker_nice=0)) as client:
        runtime = client.app.state.runtime
        assert {nice_of(t.native_id) for t in runtime.pool._threads} | {
            nice_of(t.native_id) for t in runtime.batcher._threads
        } == {loop_nice}
