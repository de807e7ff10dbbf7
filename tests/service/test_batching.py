"""Dynamic batching: concurrent requests share network calls, each result equals ``GLFeat.extract`` alone, and the
batching loop isolates and survives failures."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import pytest

from glfeat_contract import wire
from glfeat_service import Settings
from glfeat_service.batcher import Batcher, DeadlineExceeded, NotRunning, Overloaded

from .conftest import WAIT_S, Gate, assert_same_features, encode, make_image, post_all, sample, seeded_model, serve


def test_concurrent_requests_are_batched_and_equal_single_extraction(model):
    # four sizes with one padded network input (160 x 128), four different max_keypoints
    sizes = [(160, 120), (150, 110), (140, 100), (160, 128)]
    images = [make_image(w, h, seed=i) for i, (w, h) in enumerate(sizes)]
    limits = [30, 5000, 200, 50]
    # the batch closes when the 4th image arrives: the long delay only bounds the wait
    with serve(Settings(max_batch_size=4, max_delay_ms=10_000), model=model) as client:
        before = client.get("/metrics").text
        responses = post_all(client, [encode(im) for im in images], [f"?max_keypoints={k}" for k in limits])
        after = client.get("/metrics").text
    assert [r.status_code for r in responses] == [200] * 4
    assert sample(after, "glfeat_batch_size_count") - sample(before, "glfeat_batch_size_count") == 1
    assert sample(after, "glfeat_batch_size_sum") - sample(before, "glfeat_batch_size_sum") == 4
    for r, im, k in zip(responses, images, limits, strict=True):
        assert_same_features(wire.decode_extract(r.content), model.extract(im, max_keypoints=k).numpy())


def test_mixed_sizes_are_bucketed_by_padded_size(model):
    images = [make_image(160, 120, 1), make_image(96, 64, 2), make_image(150, 100, 3), make_image(90, 60, 4)]
    with serve(Settings(max_batch_size=4, max_delay_ms=10_000), model=model) as client:
        before = client.get("/metrics").text
        responses = post_all(client, [encode(im) for im in images])
        after = client.get("/metrics").text
    # one gathered batch, two network calls: 160x128 (two images) and 96x64 (two images)
    assert sample(after, "glfeat_batch_size_count") - sample(before, "glfeat_batch_size_count") == 2
    assert sample(after, "glfeat_batch_size_sum") - sample(before, "glfeat_batch_size_sum") == 4
    assert sample(after, 'glfeat_batch_size_bucket{le="1.0"}') == sample(before, 'glfeat_batch_size_bucket{le="1.0"}')
    for r, im in zip(responses, images, strict=True):
        assert r.status_code == 200
        assert_same_features(wire.decode_extract(r.content), model.extract(im).numpy())


def test_pixel_budget_splits_batches(model):
    images = [make_image(160, 128, i) for i in range(4)]
    budget = 2 * 160 * 128  # two images per batch at most
    with serve(Settings(max_batch_size=8, max_delay_ms=200, max_batch_pixels=budget), model=model) as client:
        before = client.get("/metrics").text
        responses = post_all(client, [encode(im) for im in images])
        after = client.get("/metrics").text
    assert all(r.status_code == 200 for r in responses)
    calls = sample(after, "glfeat_batch_size_count") - sample(before, "glfeat_batch_size_count")
    assert sample(after, "glfeat_batch_size_sum") - sample(before, "glfeat_batch_size_sum") == 4
    assert calls >= 2
    # no call above the budget: everything sits in the buckets le=2
    total = sample(after, 'glfeat_batch_size_bucket{le="+Inf"}')
    assert sample(after, 'glfeat_batch_size_bucket{le="2.0"}') == total


def test_bad_request_does_not_fail_its_neighbours(model):
    good = [make_image(160, 120, i) for i in range(3)]
    bodies = [encode(good[0]), b"\x89PNG\r\n\x1a\nnot really a png", encode(good[1]), encode(good[2])]
    with serve(Settings(max_batch_size=4, max_delay_ms=50), model=model) as client:
        responses = post_all(client, bodies)
        assert client.get("/readyz").status_code == 200
    assert [r.status_code for r in responses] == [200, 400, 200, 200]
    for r, im in zip([responses[0], responses[2], responses[3]], good, strict=True):
        assert_same_features(wire.decode_extract(r.content), model.extract(im).numpy())


def test_batch_request_images_join_one_network_call(model):
    images = [make_image(128, 96, i) for i in range(3)]
    with serve(Settings(max_batch_size=3, max_delay_ms=10_000), model=model) as client:
        before = client.get("/metrics").text
        r = client.post("/extract/batch", content=wire.encode_images([encode(im) for im in images]),
                        headers={"content-type": wire.MSGPACK})  # fmt: skip
        after = client.get("/metrics").text
    assert r.status_code == 200
    assert sample(after, "glfeat_batch_size_count") - sample(before, "glfeat_batch_size_count") == 1
    for res, im in zip(wire.decode_batch(r.content), images, strict=True):
        assert_same_features(res, model.extract(im).numpy())


# ------------------------------------------------------------------------------------- the batcher on its own
def _reciprocals(payloads):
    return [1.0 / p for p in payloads]  # ZeroDivisionError for a 0 in the batch


def _run(coro):
    return asyncio.run(asyncio.wait_for(coro, WAIT_S))


def _recording_batcher(run_batch, sizes: list, max_batch_size: int = 4) -> Batcher:
    """A started batcher over ``run_batch`` that appends each group's size to ``sizes``."""
    batcher = Batcher(
        run_batch, max_batch_size=max_batch_size, max_delay_s=5.0, max_batch_pixels=100, max_queue=16,
        on_batch=lambda size, *_: sizes.append(size),
    )  # fmt: skip
    batcher.start()
    return batcher


async def _submit_all(batcher: Batcher, payloads) -> list:
    """Each payload's ``Done`` (or exception), submitted at once with one key."""
    deadline = time.monotonic() + WAIT_S
    return await asyncio.gather(*(batcher.submit(p, "k", 1, deadline) for p in payloads), return_exceptions=True)


def test_a_failing_batch_is_retried_one_by_one_and_the_loop_survives():
    sizes = []
    batcher = _recording_batcher(_reciprocals, sizes)
    try:

        async def scenario():
            return await _submit_all(batcher, (1, 0, 2, 4)), await _submit_all(batcher, (5, 8, 10, 20))

        first, second = _run(scenario())
    finally:
        batcher.stop(timeout_s=WAIT_S)
    assert [d.value for d in (first[0], first[2], first[3])] == [1.0, 0.5, 0.25]
    assert isinstance(first[1], ZeroDivisionError)
    assert [d.value for d in second] == [0.2, 0.125, 0.1, 0.05]
    assert sizes == [1, 1, 1, 1, 4]  # the failed group of 4 re-run one by one, then the next batch whole
    assert second[0].batch_size == 4


def test_wrong_result_count_and_callback_errors_do_not_kill_the_loop():
    def broken(payloads):
        return payloads[:-1] if len(payloads) > 1 else payloads

    def bad_callback(*_):
        raise RuntimeError("metrics exploded")

    batcher = Batcher(
        broken, max_batch_size=2, max_delay_s=5.0, max_batch_pixels=10, max_queue=8, on_batch=bad_callback
    )
    batcher.start()
    try:

        async def scenario():
            deadline = time.monotonic() + WAIT_S
            return await asyncio.gather(*(batcher.submit(p, "k", 1, deadline) for p in ("a", "b")))

        done = _run(scenario())
        assert [d.value for d in done] == ["a", "b"]  # isolated after the mismatch
        assert batcher.running
    finally:
        batcher.stop(timeout_s=WAIT_S)


def test_deadline_and_admission_and_shutdown():
    batcher = Batcher(lambda p: p, max_batch_size=2, max_delay_s=0.0, max_batch_pixels=10, max_queue=2)

    async def not_started():
        await batcher.submit(1, "k", 1, time.monotonic() + 1)

    with pytest.raises(NotRunning):
        _run(not_started())
    batcher.start()
    try:
        with batcher.admit(2):
            with pytest.raises(Overloaded) as exc, batcher.admit(1):
                pass
            assert exc.value.retry_after_s >= 1
        with batcher.admit(2):  # released again
            pass

        async def expired():
            return await batcher.submit(1, "k", 1, time.monotonic() - 1.0)

        with pytest.raises(DeadlineExceeded):
            _run(expired())

        async def fine():
            return await batcher.submit(7, "k", 1, time.monotonic() + WAIT_S)

        assert _run(fine()).value == 7
    finally:
        batcher.stop(timeout_s=WAIT_S)
    assert not batcher.running
    with pytest.raises(NotRunning), batcher.admit(1):
        pass


def test_overload_answers_503_and_the_service_recovers():
    model = seeded_model()
    gate = Gate(model)
    settings = Settings(max_batch_size=1, max_delay_ms=0, max_queue=2, warmup=False)
    try:
        with serve(settings, model=model) as client, ThreadPoolExecutor(2) as pool:
            body = encode(make_image(96, 64))
            headers = {"content-type": "image/png"}
            held = pool.submit(client.post, "/extract", content=body, headers=headers)
            assert gate.entered.wait(WAIT_S)  # request 1 is inside the network
            queued = pool.submit(client.post, "/extract", content=body, headers=headers)
            runtime = client.app.state.runtime
            end = time.monotonic() + WAIT_S
            while runtime.batcher.admitted < 2 and time.monotonic() < end:
                time.sleep(0.005)
            refused = client.post("/extract", content=body, headers=headers)  # a third image: over max_queue
            assert refused.status_code == 503
            assert int(refused.headers["retry-after"]) >= 1
            assert "busy" in refused.json()["detail"]
            gate.open()
            assert held.result(WAIT_S).status_code == 200
            assert queued.result(WAIT_S).status_code == 200
            # healthy afterwards
            assert client.get("/readyz").status_code == 200
            assert client.post("/extract", content=body, headers=headers).status_code == 200
            text = client.get("/metrics").text
            assert sample(text, "glfeat_requests_total", endpoint="/extract", status="503") == 1
            assert sample(text, "glfeat_images_in_flight") == 0
    finally:
        gate.remove()


# ----------------------------------------------------------------------------------- several inference threads
def test_consumers_run_their_own_batches_at_once():
    """Two inference threads: while one is held inside its network call, the other still runs the next batch."""
    release = __import__("threading").Event()
    entered = []

    def run(payloads):
        entered.append(tuple(payloads))
        if payloads == ["hold"]:
            assert release.wait(WAIT_S)
        return payloads

    batcher = Batcher(run, max_batch_size=4, max_delay_s=0.0, max_batch_pixels=100, max_queue=16, consumers=2)
    batcher.start()
    try:
        assert len(batcher._threads) == 2 and batcher.running

        async def scenario():
            deadline = time.monotonic() + WAIT_S
            held = asyncio.ensure_future(batcher.submit("hold", "k", 1, deadline))
            while not entered:
                await asyncio.sleep(0.005)
            # the first thread is inside its call: these run on the other one, before the first is released
            rest = await asyncio.gather(*(batcher.submit(p, "k", 1, deadline) for p in ("a", "b", "c")))
            assert not held.done()
            release.set()
            return [(await held).value, *(d.value for d in rest)]

        assert _run(scenario()) == ["hold", "a", "b", "c"]
    finally:
        release.set()
        batcher.stop(timeout_s=WAIT_S)
    assert not batcher.running


def test_consumers_run_every_job_once_with_its_own_result():
    calls = []

    def run(payloads):
        calls.append(len(payloads))
        time.sleep(0.001)
        return [p * 2 for p in payloads]

    batcher = Batcher(run, max_batch_size=8, max_delay_s=0.002, max_batch_pixels=10**6, max_queue=512, consumers=3)
    batcher.start()
    try:

        async def scenario():
            deadline = time.monotonic() + WAIT_S
            return await asyncio.gather(*(batcher.submit(i, "k", 1, deadline) for i in range(300)))

        done = _run(scenario())
    finally:
        batcher.stop(timeout_s=WAIT_S)
    assert [d.value for d in done] == [2 * i for i in range(300)]
    assert sum(calls) == 300 and max(calls) <= 8 and batcher.network_calls == len(calls)


def test_on_cpu_each_inference_worker_is_a_batcher_thread(model):
    with serve(Settings(inference_workers=2, max_delay_ms=1.0), model=model) as client:
        runtime = client.app.state.runtime
        assert runtime.consumers == 2 and len(runtime.batcher._threads) == 2
        images = [make_image(160, 120, seed=s) for s in range(6)]
        responses = post_all(client, [encode(im) for im in images])
        for image, r in zip(images, responses, strict=True):
            assert r.status_code == 200, r.text
            assert_same_features(wire.decode_extract(r.content), model.extract(image).numpy())
        # one image per network call: a gathered batch yields each image's features as they come
        items = [runtime.decode_and_prepare(encode(im), "image/png", runtime.config()) for im in images[:2]]
        streamed = runtime._predict(items)
        assert isinstance(streamed, Iterator)
        for image, features in zip(images[:2], streamed, strict=True):
            assert_same_features(features, model.extract(image).numpy())


def test_a_streamed_group_answers_each_job_as_its_result_exists():
    """``run_batch`` yielding results one by one: the first job's answer does not wait for the group's last."""
    release = __import__("threading").Event()
    sizes = []

    def run(payloads):
        for p in payloads:
            if p == "hold":
                assert release.wait(WAIT_S)
            yield p.upper()

    batcher = _recording_batcher(run, sizes, max_batch_size=2)
    try:

        async def scenario():
            deadline = time.monotonic() + WAIT_S
            first = asyncio.ensure_future(batcher.submit("a", "k", 1, deadline))
            held = asyncio.ensure_future(batcher.submit("hold", "k", 1, deadline))
            done = await first  # answered while the second job of its group is still running
            assert not held.done() and sizes == []
            release.set()
            return done, await held

        first, second = _run(scenario())
    finally:
        release.set()
        batcher.stop(timeout_s=WAIT_S)
    assert (first.value, second.value) == ("A", "HOLD")
    assert first.batch_size == second.batch_size == 2 and first.inference_s <= second.inference_s
    assert sizes == [2]  # one group in the metrics, counted before its last answer


def test_a_streamed_group_that_fails_midway_reruns_only_its_unanswered_jobs():
    ran = []

    def run(payloads):
        for p in payloads:
            ran.append(p)
            yield 1.0 / p

    sizes = []
    batcher = _recording_batcher(run, sizes)
    try:
        results = _run(_submit_all(batcher, (1, 2, 0, 4)))
        assert batcher.running
    finally:
        batcher.stop(timeout_s=WAIT_S)
    assert [results[0].value, results[1].value, results[3].value] == [1.0, 0.5, 0.25]
    assert isinstance(results[2], ZeroDivisionError)
    assert ran == [1, 2, 0, 0, 4]  # the two answered jobs ran once; the rest one by one
    assert sizes == [2, 1, 1]  # the answered part, then the failing job and the last one alone
