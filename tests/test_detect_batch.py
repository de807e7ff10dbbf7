"""Batched detection (one padded batch, a few tensor ops) equals per-image detection exactly."""

from __future__ import annotations

import cv2
import pytest
import torch

import glfeat
from glfeat import inference as inf

#: Images of three sizes that share one padded network input (640 x 480).
SIZES = [(480, 640), (470, 630), (451, 610)]

OPTIONS = [
    {},
    {"max_keypoints": 0},
    {"max_keypoints": 300, "subpixel": False},
    {"detection_threshold": 0.9, "remove_borders": 0},
    {"nms_radius": 0, "remove_borders": 1, "max_keypoints": 2000},
    {"nms_radius": 4, "remove_borders": 6, "subpixel_temperature": 0.5},
    {"detection_threshold": 1.0},  # nothing passes: zero keypoints
]


@pytest.fixture(scope="module")
def batch(alike_model, graffiti) -> tuple[torch.Tensor, torch.Tensor, list[tuple[int, int]]]:
    """Real logits of three differently sized images in one padded batch, and each image's own score map."""
    images = [cv2.resize(graffiti, (w, h), interpolation=cv2.INTER_AREA) for h, w in SIZES]
    tensors = [inf.image_to_tensor(im) for im in images]
    with torch.inference_mode():
        levels = alike_model._levels(inf.pad_batch(tensors), "float32")
        logits = inf.fast_logits(alike_model, levels)
    return logits, torch.stack([torch.sigmoid(m) for m in logits]), SIZES


def per_image(logits, probs, sizes, config):
    return [inf.detect(logits[b, :h, :w], config, probs[b, :h, :w]) for b, (h, w) in enumerate(sizes)]


@pytest.mark.parametrize("options", OPTIONS, ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "default")
def test_detect_batch_equals_detect(batch, options):
    logits, probs, sizes = batch
    config = glfeat.ExtractConfig(**options)
    image, kp, scores = inf.detect_batch(logits, sizes, config, probs)
    assert torch.equal(image, torch.sort(image).values)
    expected = per_image(logits, probs, sizes, config)
    for b, (kp_b, sc_b) in enumerate(expected):
        mine = image == b
        assert torch.equal(kp[mine], kp_b), f"image {b}: keypoints differ"
        assert torch.equal(scores[mine], sc_b), f"image {b}: scores differ"
        h, w = sizes[b]
        if len(kp_b):
            assert float(kp_b[:, 0].max()) <= w - 1 and float(kp_b[:, 1].max()) <= h - 1
    if options.get("detection_threshold") == 1.0:
        assert kp.shape == (0, 2) and scores.shape == (0,)


def test_ties_rank_in_raster_order(batch):
    """Logits quantised to a few values tie everywhere; both paths keep the same tied peaks."""
    logits, _, sizes = batch
    coarse = torch.round(logits * 2) / 2
    config = glfeat.ExtractConfig(max_keypoints=500, nms_radius=1)
    probs = torch.stack([torch.sigmoid(m) for m in coarse])
    image, kp, scores = inf.detect_batch(coarse, sizes, config, probs)
    for b, (kp_b, sc_b) in enumerate(per_image(coarse, probs, sizes, config)):
        assert torch.equal(kp[image == b], kp_b) and torch.equal(scores[image == b], sc_b)


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_batched_extraction_equals_per_image(alike_model, graffiti, precision):
    """The model with batched detection and description gives the per-image path's features bit for bit, for
    mixed sizes in one padded batch, mixed options in one batch and a resized image."""
    images = [cv2.resize(graffiti, (w, h), interpolation=cv2.INTER_AREA) for h, w in SIZES]
    configs = [
        glfeat.ExtractConfig(precision=precision, max_keypoints=1000),
        glfeat.ExtractConfig(precision=precision, max_keypoints=1000, detection_threshold=0.5),
        glfeat.ExtractConfig(precision=precision, max_keypoints=1000),
        glfeat.ExtractConfig(precision=precision, max_keypoints=1000, resize=320),
    ]
    prepared = [alike_model.prepare(im, cfg) for im, cfg in zip([*images, images[0]], configs, strict=True)]
    threads = alike_model.cpu_threads
    try:
        # one thread count for both calls: some CPUs' float32 convolutions round differently with 1 and 2 threads,
        # and the chooser of the default "auto" may pick either
        alike_model.cpu_threads = 1
        alike_model.batched_detection = False
        reference = alike_model.extract_prepared(prepared)
        alike_model.batched_detection = True
        batched = alike_model.extract_prepared(prepared, output_device="cpu")
    finally:
        alike_model.batched_detection = False
        alike_model.cpu_threads = threads
    for ref, got in zip(reference, batched, strict=True):
        assert len(ref) > 0
        assert torch.equal(ref.keypoints, got.keypoints)
        assert torch.equal(ref.scores, got.scores)
        assert torch.equal(ref.descriptors, got.descriptors)
        assert ref.image_size == got.image_size


def test_batched_detection_default_follows_device(random_model):
    assert random_model.device.type == "cpu" and random_model.batched_detection is False
