"""Where an image is decoded: on the CPU default by the inference thread that runs it (the header checked before the
queue), with batched network calls in the worker pool; the answers are the same either way."""

from __future__ import annotations

import threading

import pytest

from glfeat.config import ExtractConfig
from glfeat_contract import wire
from glfeat_service import Settings, decode, pipeline

from .conftest import assert_same_features, encode, make_image, post_all, serve


def _recording_decoder(monkeypatch) -> list[str]:
    """The names of the threads that decode request images' pixels (the real decoder runs)."""
    names: list[str] = []
    decode_pixels = pipeline.decode_pixels

    def recording(*args, **kwargs):
        names.append(threading.current_thread().name)
        return decode_pixels(*args, **kwargs)

    monkeypatch.setattr(pipeline, "decode_pixels", recording)  # the one decoding step, wherever it runs
    return names


@pytest.mark.parametrize(
    ("settings", "thread"),
    [(Settings(inference_workers=2, max_delay_ms=1.0), "glfeat-inference"),  # the CPU default
     (Settings(network_batch_size=2, max_delay_ms=1.0), "glfeat-worker")],  # batched network calls
)  # fmt: skip
def test_images_are_decoded_where_they_run_and_answered_alike(model, monkeypatch, settings, thread):
    names = _recording_decoder(monkeypatch)
    images = [make_image(160, 120, seed=s) for s in range(4)] + [make_image(97, 61, seed=9)]
    with serve(settings, model=model) as client:
        assert client.app.state.runtime.decode_on_inference is (thread == "glfeat-inference")
        names.clear()  # the warm-up's images are prepared in the pool
        responses = post_all(client, [encode(im) for im in images], "?max_keypoints=300")
    for image, r in zip(images, responses, strict=True):
        assert r.status_code == 200, r.text
        got = wire.decode_extract(r.content)
        assert_same_features(got, model.extract(image, max_keypoints=300).numpy())
        assert got.timings["decode_ms"] > 0 and got.timings["inference_ms"] >= 0
        assert got.timings["total_ms"] >= got.timings["decode_ms"] + got.timings["inference_ms"]
    assert len(names) == len(images) and all(name.startswith(thread) for name in names), names


@pytest.mark.parametrize(
    ("settings", "thread"),
    [(Settings(), "glfeat-inference"), (Settings(network_batch_size=2), "glfeat-worker")],
)  # fmt: skip
def test_an_image_refused_by_its_header_is_never_decoded(model, monkeypatch, settings, thread):
    """A decompression bomb and a network input over the budget get their 413 from the header alone; an image
    whose data is broken gets its 400 from the thread that decodes it, and the service goes on."""
    names = _recording_decoder(monkeypatch)
    settings = settings.model_copy(update={"max_pixels": 100 * 100, "max_batch_pixels": 128 * 128})
    with serve(settings, model=model) as client:
        names.clear()
        bomb = client.post("/extract", content=encode(make_image(120, 110)), headers={"content-type": "image/png"})
        over = client.post("/extract?scales=1,0.75", content=encode(make_image(96, 96)),
                           headers={"content-type": "image/png"})  # fmt: skip
        assert names == []
        broken = encode(make_image(64, 48))
        broken = broken[: len(broken) // 2]  # the header is whole, the pixel data is cut
        cut = client.post("/extract", content=broken, headers={"content-type": "image/png"})
        fine = client.post("/extract", content=encode(make_image(64, 48)), headers={"content-type": "image/png"})
    assert bomb.status_code == 413 and "exceeds the limit" in bomb.json()["detail"]
    assert over.status_code == 413 and "multi-scale network inputs" in over.json()["detail"]
    assert cut.status_code == 400, cut.text
    assert fine.status_code == 200
    assert len(names) == 2 and all(name.startswith(thread) for name in names), names


@pytest.mark.parametrize("resize", [None, 100, 333])
@pytest.mark.parametrize("scales", [(1.0,), (1.0, 0.71, 0.5), (0.3, 1.7)])
@pytest.mark.parametrize("size", [(97, 61), (640, 480), (33, 200)])
def test_network_input_pixels_from_the_header_equal_the_prepared_inputs(model, size, resize, scales):
    """The batcher's pixel count of an image queued encoded is the one its prepared inputs will have."""
    config = ExtractConfig(resize=resize, scales=scales)
    prepared = pipeline.prepare(model, make_image(*size), config)
    assert decode.network_input_pixels(*size, resize, scales) == prepared.pixels
