import dataclasses

import numpy as np
import pytest
import torch

import glfeat
from glfeat import inference as inf
from glfeat import precision as precisions


def _ulp_tolerance(a: np.ndarray) -> np.ndarray:
    """1e-5 plus two float32 ulps: pixel coordinates near 1000 are only representable to ~6e-5."""
    return 1e-5 + 2 * np.spacing(np.abs(a).astype(np.float32))


def assert_same_features(a: glfeat.Features, b: glfeat.Features, atol: float = 1e-5) -> None:
    a, b = a.numpy(), b.numpy()
    assert a.image_size == b.image_size
    assert len(a) == len(b)
    # order by position so near-equal scores cannot reorder the comparison
    oa = np.lexsort((a.keypoints[:, 0].round(2), a.keypoints[:, 1].round(2)))
    ob = np.lexsort((b.keypoints[:, 0].round(2), b.keypoints[:, 1].round(2)))
    ka, kb = a.keypoints[oa], b.keypoints[ob]
    assert np.all(np.abs(ka - kb) <= _ulp_tolerance(ka))
    np.testing.assert_allclose(a.scores[oa], b.scores[ob], atol=atol)
    np.testing.assert_allclose(a.descriptors[oa], b.descriptors[ob], atol=atol)


@pytest.mark.parametrize("subpixel", [False, True])
def test_fast_path_equals_dense_path_random_weights(random_model, photo_small, subpixel):
    fast = random_model.extract(photo_small, max_keypoints=2000, subpixel=subpixel, precision="float32")
    dense = random_model.extract_dense(photo_small, max_keypoints=2000, subpixel=subpixel, precision="float32")
    assert len(fast) == 2000
    assert_same_features(fast, dense)


def test_fast_path_equals_dense_path_real_weights(alike_model, graffiti):
    fast = alike_model.extract(graffiti, max_keypoints=5000, precision="float32")
    dense = alike_model.extract_dense(graffiti, max_keypoints=5000, precision="float32")
    assert len(fast) == 5000
    assert_same_features(fast, dense)


def test_features_contract(alike_model, photo_small):
    f = alike_model.extract(photo_small, max_keypoints=1000).numpy()
    h, w = photo_small.shape[:2]
    assert f.image_size == (w, h)
    assert f.keypoints.shape == (1000, 2) and f.keypoints.dtype == np.float32
    assert f.scores.shape == (1000,) and f.scores.dtype == np.float32
    assert f.descriptors.shape == (1000, 128) and f.descriptors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)
    assert np.all(np.diff(f.scores) <= 0), "scores come best first"
    assert np.all((f.scores >= 0) & (f.scores <= 1))
    assert f.keypoints[:, 0].min() >= 0 and f.keypoints[:, 0].max() <= w - 1
    assert f.keypoints[:, 1].min() >= 0 and f.keypoints[:, 1].max() <= h - 1


def test_nms_radius_and_borders_respected(alike_model, photo_small):
    cfg = glfeat.ExtractConfig(max_keypoints=0, subpixel=False, nms_radius=3, remove_borders=10)
    f = alike_model.extract(photo_small, config=cfg).numpy()
    h, w = photo_small.shape[:2]
    kp = f.keypoints
    assert kp.min() >= 10 and kp[:, 0].max() <= w - 11 and kp[:, 1].max() <= h - 11
    d = np.abs(kp[:, None, :] - kp[None, :, :]).max(-1)
    np.fill_diagonal(d, np.inf)
    close = d <= 3
    # two peaks inside one NMS window can only be exact ties
    i, j = np.nonzero(close)
    assert np.all(f.scores[i] == f.scores[j])


def test_threshold_and_unlimited(alike_model, photo_small):
    every = alike_model.extract(photo_small, max_keypoints=0).numpy()  # 0: every NMS peak
    assert len(every) > 3000
    strong = alike_model.extract(photo_small, max_keypoints=0, detection_threshold=0.5).numpy()
    assert 0 < len(strong) < len(every)
    assert strong.scores.min() > 0.5
    np.testing.assert_array_equal(np.sort(strong.scores), np.sort(every.scores[every.scores > 0.5]))
    none = alike_model.extract(photo_small, max_keypoints=0, detection_threshold=1.0).numpy()
    assert len(none) == 0 and none.descriptors.shape == (0, 128)
    with pytest.raises(ValueError, match="0 keeps every NMS peak"):
        alike_model.extract(photo_small, max_keypoints=None)


def test_extract_batch_equals_single_mixed_sizes(alike_model, photo_small, graffiti):
    images = [photo_small, graffiti[:300, :400], photo_small[::-1].copy(), graffiti[:301, :397], photo_small[:, :, 0]]
    batch = alike_model.extract_batch(images, max_keypoints=1500, batch_size=2)
    assert len(batch) == len(images)
    for image, got in zip(images, batch, strict=True):
        assert_same_features(got, alike_model.extract(image, max_keypoints=1500))


def test_any_size_and_tiny_images(random_model):
    rng = np.random.default_rng(0)
    for h, w in [(1, 1), (7, 5), (33, 65), (97, 31)]:
        f = random_model.extract(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).numpy()
        assert f.image_size == (w, h)
        assert f.descriptors.shape == (len(f), 128)
        if len(f):
            assert f.keypoints[:, 0].max() <= w - 1 and f.keypoints[:, 1].max() <= h - 1


def test_input_forms_agree(alike_model, photo_small):
    ref = alike_model.extract(photo_small, max_keypoints=500)
    chw = torch.from_numpy(photo_small).permute(2, 0, 1)
    forms = [
        chw,  # uint8 tensor (3, H, W)
        chw.float() / 255,  # float tensor in [0, 1]
        chw[None],  # (1, 3, H, W)
        photo_small.astype(np.float32) / 255,  # float array
        np.asfortranarray(photo_small),  # non-contiguous memory
    ]
    for form in forms:
        assert_same_features(alike_model.extract(form, max_keypoints=500), ref, atol=1e-4)
    gray = photo_small.mean(axis=2).astype(np.uint8)
    g2 = alike_model.extract(gray, max_keypoints=500)
    g3 = alike_model.extract(np.repeat(gray[:, :, None], 3, axis=2), max_keypoints=500)
    assert_same_features(g2, g3)
    assert_same_features(alike_model.extract(gray[:, :, None], max_keypoints=500), g2)


@pytest.mark.parametrize(
    ("image", "error", "message"),
    [
        (np.zeros((10, 10, 4), np.uint8), ValueError, "H x W x 3"),
        (np.zeros((10, 10, 3, 1), np.uint8), ValueError, "H x W x 3"),
        (np.zeros((0, 10, 3), np.uint8), ValueError, "empty"),
        (np.zeros((10, 10, 3), np.int32), ValueError, "dtype"),
        (np.full((10, 10, 3), np.nan, np.float32), ValueError, "NaN"),
        (np.full((10, 10, 3), 200.0, np.float32), ValueError, r"\[0, 1\]"),
        (torch.zeros(2, 3, 8, 8), ValueError, "tensor must be"),
        (torch.zeros(5, 8, 8), ValueError, "tensor must be"),
        ([[1, 2], [3, 4]], TypeError, "numpy array or a torch tensor"),
        ("image.jpg", TypeError, "numpy array or a torch tensor"),
    ],
)
def test_bad_input_raises_clear_errors(random_model, image, error, message):
    with pytest.raises(error, match=message):
        random_model.extract(image)


def test_bad_options_raise(random_model):
    image = np.zeros((64, 64, 3), np.uint8)
    with pytest.raises(TypeError, match="unknown extraction options"):
        random_model.extract(image, max_keypoint=10)
    with pytest.raises(ValueError, match="max_keypoints"):
        random_model.extract(image, max_keypoints=-1)
    with pytest.raises(ValueError, match="precision"):
        random_model.extract(image, precision="int8")
    with pytest.raises(ValueError, match="float16 needs a CUDA"):
        random_model.extract(image, precision="float16")
    with pytest.raises(ValueError, match="detection_threshold"):
        glfeat.ExtractConfig(detection_threshold=2.0)
    with pytest.raises(TypeError):
        dataclasses.replace(glfeat.ExtractConfig(), max_keypoint=3)
    with pytest.raises(ValueError, match="unknown preset"):
        glfeat.preset("nope")


def test_resize_maps_keypoints_back_to_original_pixels(alike_model, graffiti):
    """Extracting on a 2x upsampled image with resize back to the original size gives the original keypoints x2."""
    h, w = graffiti.shape[:2]
    big = np.repeat(np.repeat(graffiti, 2, axis=0), 2, axis=1)
    small = torch.nn.functional.interpolate(
        torch.from_numpy(big).permute(2, 0, 1)[None].float() / 255,
        size=(h, w),
        mode="bilinear",
        align_corners=False,
        antialias=True,
    )[0]
    ref = alike_model.extract(small, max_keypoints=1000).numpy()
    got = alike_model.extract(big, max_keypoints=1000, resize=max(h, w)).numpy()
    assert got.image_size == (2 * w, 2 * h)
    np.testing.assert_allclose(got.keypoints, (ref.keypoints + 0.5) * 2 - 0.5, atol=1e-3)
    np.testing.assert_allclose(got.descriptors, ref.descriptors, atol=1e-5)


def test_bfloat16_close_to_float32(alike_model, photo_small):
    ref = alike_model.extract(photo_small, max_keypoints=1000, precision="float32").numpy()
    low = alike_model.extract(photo_small, max_keypoints=1000, precision="bfloat16").numpy()
    assert low.descriptors.dtype == np.float32
    d = np.linalg.norm(ref.keypoints[:, None] - low.keypoints[None], axis=-1)
    near = d.min(1) < 1.0
    assert near.mean() > 0.8, f"only {near.mean():.0%} of keypoints survive bfloat16"


def test_auto_precision_is_the_native_one_for_the_device(alike_model, photo_small):
    """``auto`` (the default) runs bfloat16 on CPUs that compute it natively, float32 on others, float16 on CUDA."""
    native = precisions.cpu_has_native_bfloat16()
    assert glfeat.ExtractConfig().precision == "auto"
    assert precisions.resolve("auto", "cpu") == ("bfloat16" if native else "float32")
    assert precisions.resolve("auto", "cuda:0") == "float16"
    assert precisions.resolve("float32", "cuda") == "float32"
    with pytest.raises(ValueError, match="float16 needs a CUDA"):
        precisions.resolve("float16", "cpu")
    with pytest.raises(ValueError, match="auto"):
        precisions.resolve("half", "cpu")
    default = alike_model.extract(photo_small, max_keypoints=500)
    explicit = alike_model.extract(photo_small, max_keypoints=500, precision=alike_model.resolve_precision())
    assert torch.equal(default.keypoints, explicit.keypoints)
    assert torch.equal(default.descriptors, explicit.descriptors)


def test_invariance_to_flip_is_not_assumed_but_translation_by_32_is(alike_model, photo_small):
    """Padding and cropping keep results local: the same content shifted by the network stride gives the same
    interior keypoints (away from borders), a check of the pad/crop bookkeeping."""
    crop = photo_small[:256, :320]
    shifted = photo_small[32:288, 32:352]
    a = alike_model.extract(crop, max_keypoints=0, detection_threshold=0.3, subpixel=False).numpy()
    b = alike_model.extract(shifted, max_keypoints=0, detection_threshold=0.3, subpixel=False).numpy()
    pa = {tuple(p) for p in a.keypoints.astype(int) if 64 <= p[0] < 256 and 64 <= p[1] < 192}
    pb = {(x + 32, y + 32) for x, y in b.keypoints.astype(int) if 32 <= x < 224 and 32 <= y < 160}
    assert len(pa) > 20
    assert len(pa & pb) / len(pa) > 0.7


def test_checkpoint_roundtrip_and_strictness(tmp_path, random_model):
    path = tmp_path / "ckpt.pth"
    torch.save(random_model.checkpoint("test-weights", steps=3), path)
    loaded = glfeat.GLFeat.from_pretrained(path, device="cpu")
    assert loaded.weights_name == "test-weights"
    image = np.random.default_rng(1).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    assert_same_features(loaded.extract(image), random_model.extract(image))
    ckpt = random_model.checkpoint("broken")
    ckpt["state_dict"].pop("gem.non_local.theta.weight")
    torch.save(ckpt, path)
    with pytest.raises(RuntimeError, match="theta"):
        glfeat.GLFeat.from_pretrained(path, device="cpu")
    torch.save({"something": 1}, path)
    with pytest.raises(RuntimeError, match="neither a GLFeat checkpoint"):
        glfeat.GLFeat.from_pretrained(path, device="cpu")
    with pytest.raises(glfeat.WeightsNotFoundError, match="no weights named"):
        glfeat.GLFeat.from_pretrained(tmp_path / "missing.pth")


def test_default_weights_load_or_fail_clearly():
    from glfeat.model import _resolve_weights

    try:
        path = _resolve_weights("default")
    except glfeat.WeightsNotFoundError as err:
        assert "not shipped" in str(err)
        return
    model = glfeat.GLFeat.from_pretrained("default", device="cpu")
    assert path.is_file() and model.config.gem and model.weights_name != "random"


def test_explicit_max_keypoints_overrides_a_preset(alike_model, photo_small):
    cfg = glfeat.preset("glfeat-n2048")
    assert len(alike_model.extract(photo_small, config=cfg)) == 2048
    assert len(alike_model.extract(photo_small, config=cfg, max_keypoints=3000)) == 3000
    assert len(alike_model.extract(photo_small, config=cfg, max_keypoints=5000)) > 2048


def test_extract_prepared_per_image_configs_and_workers(alike_model, photo_small, graffiti):
    """The batching API of the service: mixed sizes and per-image options, run by two worker threads."""
    configs = [
        glfeat.ExtractConfig(max_keypoints=300),
        glfeat.ExtractConfig(max_keypoints=700, subpixel=False),
        glfeat.ExtractConfig(max_keypoints=0, detection_threshold=0.4),
        glfeat.ExtractConfig(max_keypoints=500, resize=256),
        glfeat.ExtractConfig(max_keypoints=400, nms_radius=3),
    ]
    images = [photo_small, photo_small, graffiti[:320, :416], graffiti, graffiti[:321, :413]]
    items = [alike_model.prepare(im, cfg) for im, cfg in zip(images, configs, strict=True)]
    for workers in (1, 2):
        got = alike_model.extract_prepared(items, workers=workers)
        for image, cfg, f in zip(images, configs, got, strict=True):
            assert_same_features(f, alike_model.extract(image, config=cfg))
    with pytest.raises(ValueError, match="one padded size"):
        inf.pad_batch([items[0].tensor, items[3].tensor])


def test_detect_ranks_on_logits_where_the_sigmoid_saturates():
    """Logits 20, 25 and 30 all give sigmoid 1.0 in float32; NMS and top-k must still tell them apart."""
    logits = torch.full((40, 40), -5.0)
    logits[10, 10], logits[10, 11] = 20.0, 25.0  # one NMS window: only the 25 survives
    logits[30, 30] = 30.0
    logits[20, 30] = 2.0
    cfg = glfeat.ExtractConfig(max_keypoints=2, subpixel=False)
    kp, scores = inf.detect(logits, cfg)
    assert kp.tolist() == [[30.0, 30.0], [11.0, 10.0]]
    assert torch.all(scores == 1.0)
    kp, scores = inf.detect(logits, cfg.replace(max_keypoints=0, detection_threshold=0.5))
    assert kp.tolist() == [[30.0, 30.0], [11.0, 10.0], [30.0, 20.0]]
    np.testing.assert_allclose(scores[-1].item(), 1 / (1 + np.exp(-2.0)), rtol=1e-6)


def test_pad_batch_zero_pads_channels_last_whatever_the_input_layout():
    g = torch.Generator().manual_seed(0)
    rgb = inf.image_to_tensor((torch.rand(45, 70, 3, generator=g) * 255).to(torch.uint8).numpy())  # pixel-major
    gray = inf.image_to_tensor((torch.rand(40, 64, generator=g) * 255).to(torch.uint8).numpy())  # expanded
    planar = torch.rand(3, 33, 50, generator=g)  # contiguous (3, H, W)
    for images in ([rgb], [gray, gray[:, :39, :60]], [planar]):
        out = inf.pad_batch(images)
        ph, pw = inf.padded_size(*images[0].shape[-2:])
        assert out.shape == (len(images), 3, ph, pw)
        assert out.is_contiguous(memory_format=torch.channels_last)
        for b, im in enumerate(images):
            h, w = im.shape[-2:]
            assert torch.equal(out[b, :, :h, :w], im)
            assert not out[b, :, h:].any() and not out[b, :, :, w:].any()


def _soft_argmax_reference(logits: np.ndarray, x: int, y: int, r: int, t: float) -> tuple[float, float]:
    """Per-keypoint loop: scores of the window (0 outside the map), softmax at temperature t, mean offset."""
    h, w = logits.shape
    scores, offsets = [], []
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            inside = 0 <= x + dx < w and 0 <= y + dy < h
            scores.append(1 / (1 + np.exp(-logits[y + dy, x + dx])) if inside else 0.0)
            offsets.append((dx, dy))
    scores = np.array(scores)
    weight = np.exp((scores - scores.max()) / t)
    weight /= weight.sum()
    return tuple(weight @ np.array(offsets, dtype=np.float64))


@pytest.mark.parametrize("remove_borders", [0, 4])
def test_subpixel_refinement_is_the_soft_argmax_of_the_window(remove_borders):
    """Against a per-keypoint loop, on a random map; remove_borders=0 keeps peaks on the border (windows leave it)."""
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(37, 45, generator=g) * 2
    cfg = glfeat.ExtractConfig(max_keypoints=0, remove_borders=remove_borders, subpixel_temperature=0.2)
    kp, _ = inf.detect(logits, cfg)
    ints, _ = inf.detect(logits, cfg.replace(subpixel=False))
    assert len(kp) == len(ints) > 20
    if remove_borders == 0:
        assert ((ints == 0) | (ints[:, :1] == 44) | (ints[:, 1:] == 36)).any()  # some peaks on the border
    for (x, y), refined in zip(ints.long().tolist(), kp.tolist(), strict=True):
        dx, dy = _soft_argmax_reference(logits.numpy().astype(np.float64), x, y, cfg.nms_radius, 0.2)
        assert refined == pytest.approx([min(max(x + dx, 0), 44), min(max(y + dy, 0), 36)], abs=1e-5)
