"""Per-image batch results through the client, and outages: a real loopback proxy in front of the real service stops
listening for a while (connections refused) and comes back, or nothing listens at all."""

from __future__ import annotations

import logging
import shutil
import threading
import time

import numpy as np
import pytest

from glfeat_client import GLFeatClient, ItemError, RetryPolicy, TransportError, wire
from glfeat_client.hloc import list_names

BROKEN = b"\xff\xd8\xff\xe0 not really a jpeg"


def same(a: wire.ExtractResult, b: wire.ExtractResult) -> bool:
    return np.array_equal(a.keypoints, b.keypoints) and np.array_equal(a.descriptors, b.descriptors)


@pytest.fixture
def folder(photos, tmp_path):
    """Four real photos and one file that is no image, in one folder."""
    d = tmp_path / "images"
    d.mkdir()
    for p in photos[:4]:
        shutil.copy(p, d / p.name)
    (d / "broken.jpg").write_bytes(BROKEN)
    return d


# ------------------------------------------------------------------------------------------------ batch items
def test_extract_batch_gives_an_item_error_for_a_bad_image(client, photos):
    singles = [client.extract(p, max_keypoints=128) for p in photos[:2]]
    items = client.extract_batch([photos[0], BROKEN, photos[1]], max_keypoints=128)
    assert len(items) == 3
    assert same(items[0], singles[0]) and same(items[2], singles[1])
    bad = items[1]
    assert isinstance(bad, ItemError) and bad.status == 400 and bad.index == 1
    assert "decode" in bad.detail.lower() or "jpeg" in bad.detail.lower(), bad.detail
    with pytest.raises(AttributeError, match="batch item 1 failed with 400"):
        _ = bad.keypoints
    every = client.extract_batch([BROKEN, BROKEN])
    assert [(i.index, i.status) for i in every] == [(0, 400), (1, 400)]


def test_extract_many_records_a_bad_file_and_writes_the_rest(client, folder, tmp_path):
    out = tmp_path / "features.h5"
    report = client.extract_many(folder, out, max_keypoints=128, concurrency=2, progress=False)
    assert list(report.failed) == ["broken.jpg"] and report.failed["broken.jpg"].startswith("400")
    assert len(report.written) == 4 and "broken.jpg" not in list_names(out)


def test_a_failed_batch_item_counts_as_a_rejected_image(client, photos):
    """extract_many over a function that answers with batch items: an ItemError is a rejected image, not a failed
    run (``on_error="skip"``), and stops it with ``on_error="raise"``."""
    from glfeat_client.batch import run_threaded
    from glfeat_client.errors import BadRequest
    from glfeat_client.options import ExtractOptions

    jobs = [("good", photos[0]), ("bad", photos[1])]

    def extract(src):
        return client.extract(src, max_keypoints=64) if src == photos[0] else ItemError(400, "cannot decode", 1)

    got = run_threaded(extract, jobs, None, ExtractOptions(), 1, False, "skip", False)
    assert list(got) == ["good"]
    with pytest.raises(BadRequest, match="cannot decode"):
        run_threaded(extract, jobs, None, ExtractOptions(), 1, False, "raise", False)


# ------------------------------------------------------------------------------------------------------ outages
def test_a_batch_resumes_soon_after_the_server_comes_back(url, photos, make_proxy, tmp_path):
    """The proxy stops listening after the third image for 1.5 s: every image is still written, the requests that
    met the outage were retried (X-Request-Attempt > 1) and got through with a handful of probes each."""
    proxy = make_proxy(url)
    stored = []
    paused = threading.Event()

    def on_result(name, _features):
        stored.append(name)
        if len(stored) == 3 and not paused.is_set():
            paused.set()
            proxy.pause_for(1.5)

    retry = RetryPolicy(give_up_down_s=30.0)
    with GLFeatClient(proxy.url, retry=retry) as c:
        report = c.extract_many(
            photos[:8], tmp_path / "f.h5", max_keypoints=64, concurrency=2, progress=False, on_result=on_result
        )
        server = c.pool.servers[0]
    assert paused.is_set() and report.complete and len(report.written) == 8
    after = [h for h in proxy.after_resume() if h.get("x-request-attempt")]
    attempts = [int(h["x-request-attempt"]) for h in after]
    assert after and max(attempts) >= 2  # the requests that met the outage came again once it was over
    # probes every 0.2, 0.4, 0.8, 1.0 s: about five attempts cover a 1.5 s outage; far fewer than a long back-off
    assert max(attempts) <= 12, attempts
    assert server.failures == 0 and server.down_since is None  # the outage is over for the pool too


def test_no_server_at_start_fails_fast_with_a_clear_message(cli, dead_url, photos, tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for p in photos[:3]:
        shutil.copy(p, images / p.name)
    out = tmp_path / "out" / "features.h5"
    r = cli(
        "extract", images, "--out", out, "--url", dead_url, "--no-progress", "--give-up-unreachable", "2",
        timeout=60,
    )  # fmt: skip
    assert r.returncode == 3, r.stderr
    lines = r.stderr.strip().splitlines()
    assert f"cannot reach {dead_url}: connection refused; retrying for 2 s" in lines[0]
    assert any(
        line.startswith(f"error: cannot reach {dead_url}: connection refused; gave up after") for line in lines
    ), r.stderr
    assert "is the service running" in r.stderr
    assert not out.exists()  # no empty features file left behind


def test_give_up_unreachable_bounds_a_call(photos, dead_url, caplog):
    retry = RetryPolicy(give_up_unreachable_s=0.5)
    with (
        GLFeatClient(dead_url, retry=retry) as c,
        caplog.at_level(logging.WARNING, "glfeat_client"),
        pytest.raises(TransportError) as err,
    ):
        c.extract(photos[0])
    assert str(err.value).startswith(f"cannot reach {dead_url}: connection refused; gave up after")
    assert err.value.attempts >= 2  # probed again before giving up
    notices = [r.getMessage() for r in caplog.records if "cannot reach" in r.getMessage()]
    assert notices == [f"cannot reach {dead_url}: connection refused; retrying for 0.5 s"]


def test_a_dead_server_beside_a_live_one_is_probed_on_its_own(url, dead_url, photos):
    """Each server has its own standing: the dead one is held back briefly (at most max_refused_backoff_s) and the
    live one takes the work without waiting."""
    with GLFeatClient(dead_url, url, retry=RetryPolicy(max_refused_backoff_s=0.5)) as c:
        got = c.extract_many(photos[:6], max_keypoints=64, concurrency=3, progress=False)
        dead, live = c.pool.get(dead_url), c.pool.get(url)
        assert len(got) == 6 and live.sent >= 6 and live.failures == 0 and live.reached
        assert dead.failures >= 1 and not dead.reached
        assert dead.available_at - time.monotonic() <= 0.5 + 1e-3
