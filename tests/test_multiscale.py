"""Multi-scale extraction (``ExtractConfig.scales``): one single-scale extraction per scale, merged by score."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import glfeat
from glfeat import inference as inf

from .test_inference import assert_same_features

SCALES = (1.0, 0.7071, 0.5)


def _by_hand(model, image, scales, max_keypoints):
    """Each scale by itself through the public API (a resized float image), mapped back and merged by score."""
    full = inf.image_to_tensor(image)
    kps, scores, descs = [], [], []
    for s in scales:
        small, (sx, sy) = inf.resize_by(full, s)
        f = model.extract(small, max_keypoints=max_keypoints).numpy()
        kps.append((f.keypoints + 0.5) * np.array([sx, sy], np.float32) - 0.5)
        scores.append(f.scores)
        descs.append(f.descriptors)
    order = np.argsort(-np.concatenate(scores), kind="stable")[:max_keypoints]
    h, w = image.shape[:2]
    return glfeat.Features(
        np.concatenate(kps)[order], np.concatenate(scores)[order], np.concatenate(descs)[order], (w, h)
    )


def test_multi_scale_is_the_merge_of_single_scale_extractions(alike_model, photo_small):
    got = alike_model.extract(photo_small, max_keypoints=1500, scales=SCALES).numpy()
    assert len(got) == 1500
    assert np.all(np.diff(got.scores) <= 0), "best first"
    assert_same_features(got, _by_hand(alike_model, photo_small, SCALES, 1500))
    h, w = photo_small.shape[:2]
    assert got.keypoints.min() >= -0.5 and got.keypoints[:, 0].max() <= w - 0.5 and got.keypoints[:, 1].max() <= h - 0.5


def test_multi_scale_keeps_keypoints_of_every_scale(alike_model, graffiti):
    """With no cap, every scale's keypoints are there (coarser ones in original pixels, spread over the image)."""
    single = [alike_model.extract(graffiti, max_keypoints=0, scales=(s,)) for s in SCALES]
    merged = alike_model.extract(graffiti, max_keypoints=0, scales=SCALES)
    assert len(merged) == sum(len(f) for f in single)
    half = single[2].numpy().keypoints
    h, w = graffiti.shape[:2]
    assert half[:, 0].max() > 0.9 * w and half[:, 1].max() > 0.9 * h


def test_multi_scale_fast_path_equals_dense_path(random_model, photo_small):
    fast = random_model.extract(photo_small, max_keypoints=3000, scales=(1.0, 0.5), precision="float32")
    dense = random_model.extract_dense(photo_small, max_keypoints=3000, scales=(1.0, 0.5), precision="float32")
    assert_same_features(fast, dense)


def test_batches_mix_single_and_multi_scale_images(alike_model, photo_small, graffiti):
    cfg = glfeat.ExtractConfig
    configs = [cfg(max_keypoints=800, scales=SCALES), cfg(max_keypoints=800),
               cfg(max_keypoints=600, scales=(0.5, 1.5)), cfg(max_keypoints=700)]  # fmt: skip
    images = [photo_small, photo_small, graffiti, graffiti[:300, :400]]
    items = [alike_model.prepare(im, cfg) for im, cfg in zip(images, configs, strict=True)]
    assert items[0].pixels == sum(p.pixels for p in items[0].parts) > items[1].pixels
    for workers in (1, 2):
        got = alike_model.extract_prepared(items, workers=workers)
        for image, cfg, f in zip(images, configs, got, strict=True):
            assert_same_features(f, alike_model.extract(image, config=cfg))


def test_a_single_coarse_scale_is_like_resizing(alike_model, graffiti):
    """scales=(0.5,) runs the network on the half-size image only, like resize= does (up to rounding of sides)."""
    h, w = graffiti.shape[:2]
    a = alike_model.extract(graffiti, max_keypoints=1000, scales=(0.5,)).numpy()
    b = alike_model.extract(graffiti, max_keypoints=1000, resize=max(h, w) // 2).numpy()
    assert a.image_size == b.image_size == (w, h)
    np.testing.assert_allclose(a.keypoints, b.keypoints, atol=1e-3)


@pytest.mark.parametrize("scales", [(), (0.0,), (-1.0,), (5.0,), (1.0, 1.0), "1", (True,), 1.0, (float("nan"),)])
def test_bad_scales_are_rejected(scales):
    with pytest.raises(ValueError, match="scale"):
        glfeat.ExtractConfig(scales=scales)


def test_scales_are_stored_as_a_tuple_of_floats():
    cfg = glfeat.ExtractConfig(scales=[1, 0.5])
    assert cfg.scales == (1.0, 0.5) and isinstance(cfg.scales, tuple)
    assert hash(cfg) == hash(glfeat.ExtractConfig(scales=(1.0, 0.5)))


def test_multi_scale_preset_exists_and_runs(alike_model, photo_small):
    cfg = glfeat.preset("glfeat-ms3-n5000")
    assert len(cfg.scales) == 3
    f = alike_model.extract(photo_small, config=cfg.replace(max_keypoints=500))
    assert len(f) == 500 and torch.all(f.scores[:-1] >= f.scores[1:])
