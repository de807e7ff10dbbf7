"""The fused CPU encoder (glfeat.fused) and the gather-based sampling of the fast path."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import glfeat
from glfeat import fused
from glfeat import inference as inf

pytestmark = pytest.mark.skipif(
    not fused.supported(torch.device("cpu"), torch.float32), reason="this torch build has no oneDNN fused convolution"
)


def _random_stats(model: glfeat.GLFeat, seed: int) -> glfeat.GLFeat:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.1)
                m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
    return model


@pytest.mark.parametrize("gem", [True, False])
def test_fused_levels_equal_the_module_float32(random_model, gem):
    model = random_model if gem else _random_stats(glfeat.GLFeat(glfeat.GLFeatConfig(gem=False)).eval(), 1)
    x = torch.rand(2, 3, 96, 128, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        ref = model.levels(x)
        out = fused.FusedLevels(model, torch.float32)(x)
    assert [o.shape for o in out] == [r.shape for r in ref]
    for o, r in zip(out, ref, strict=True):
        assert o.dtype == torch.float32
        torch.testing.assert_close(o, r, atol=1e-5, rtol=1e-5)


def test_fused_levels_bfloat16_close_to_float32(alike_model, photo_small):
    x = inf.pad_batch([inf.image_to_tensor(photo_small)])
    with torch.inference_mode():
        ref = alike_model.levels(x)
        out = fused.FusedLevels(alike_model, torch.bfloat16)(x)
    for o, r in zip(out, ref, strict=True):
        assert o.dtype == torch.bfloat16
        rel = ((o.float() - r).norm() / r.norm()).item()
        assert rel < 0.01, rel  # bfloat16 keeps 8 bits of mantissa: ~0.4% per rounding, through nine layers


def test_fused_encoder_follows_weight_changes():
    torch.manual_seed(0)
    a, b = glfeat.GLFeat().eval(), _random_stats(glfeat.GLFeat().eval(), 3)
    image = np.random.default_rng(0).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    before = a.extract(image, max_keypoints=100).numpy()
    a.load_state_dict(b.state_dict())  # in-place copy: same tensors, new values
    after = a.extract(image, max_keypoints=100).numpy()
    expected = b.extract(image, max_keypoints=100).numpy()
    np.testing.assert_allclose(after.descriptors, expected.descriptors, atol=1e-5)
    assert not np.allclose(before.descriptors[:10], after.descriptors[:10])


def test_fused_encoder_rejects_train_mode_and_unpadded_input(random_model):
    with pytest.raises(ValueError, match="divisible by 32"):
        fused.FusedLevels(random_model, torch.float32)(torch.zeros(1, 3, 50, 64))
    with pytest.raises(ValueError, match="dtype"):
        fused.FusedLevels(random_model, torch.float16)
    net = glfeat.GLFeat().train()
    with pytest.raises(ValueError, match="eval mode"):
        fused.FusedLevels(net, torch.float32)


def test_training_mode_extract_uses_the_module_and_keeps_gradients():
    torch.manual_seed(0)
    model = glfeat.GLFeat().train()
    x = torch.rand(1, 3, 64, 64)
    levels = model._levels(x, "float32")
    assert all(t.requires_grad for t in levels)


@pytest.mark.parametrize("channels_last", [False, True])
def test_bilinear_equals_grid_sample_inside_the_map(channels_last):
    g = torch.Generator().manual_seed(0)
    feat = torch.randn(1, 8, 13, 17, generator=g)
    if channels_last:
        feat = feat.contiguous(memory_format=torch.channels_last)
    h, w = feat.shape[-2:]
    xy = torch.rand(200, 2, generator=g) * torch.tensor([w - 1.0, h - 1.0])
    xy[:4] = torch.tensor([[0.0, 0.0], [w - 1.0, h - 1.0], [w - 1.0, 0.0], [3.0, h - 1.0]])  # corners and edges
    grid = (xy / torch.tensor([w - 1.0, h - 1.0]) * 2 - 1)[None, None]
    ref = F.grid_sample(feat, grid, mode="bilinear", align_corners=True)[0, :, 0].t()
    torch.testing.assert_close(inf.bilinear(feat[0], xy), ref, atol=1e-5, rtol=1e-5)


def test_bilinear_gradient_reaches_the_map():
    feat = torch.randn(4, 6, 7, requires_grad=True)
    inf.bilinear(feat, torch.tensor([[1.5, 2.25], [5.0, 0.0]])).sum().backward()
    assert feat.grad is not None and feat.grad.abs().sum() > 0


@pytest.mark.parametrize("size", [(32, 32), (64, 96), (480, 640)])
def test_fast_descriptors_equal_sampling_the_dense_map_at_any_position(random_model, size):
    """Sub-pixel positions everywhere, including the last row and column: the 3 x 3 coarse taps are exact."""
    h, w = size
    g = torch.Generator().manual_seed(1)
    x = torch.rand(1, 3, h, w, generator=g)
    xy = torch.rand(300, 2, generator=g) * torch.tensor([w - 1.0, h - 1.0])
    xy[:3] = torch.tensor([[0.0, 0.0], [w - 1.0, h - 1.0], [w - 1.5, h - 1.0]])
    with torch.inference_mode():
        dense = inf.dense_descriptors(random_model(x).descriptors[0], xy)
        fast = inf.fast_descriptors(random_model, random_model.levels(x), 0, xy)
    torch.testing.assert_close(fast, dense, atol=1e-5, rtol=1e-5)
