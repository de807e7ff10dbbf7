import numpy as np
import pytest
import torch

import glfeat
from glfeat import inference as inf
from glfeat.network import GLFeatNet, NonLocalBlock, sinusoidal_embedding_2d


def test_parameter_counts_match_the_paper():
    assert glfeat.count_parameters(GLFeatNet(glfeat.GLFeatConfig(gem=True))) == 362_512
    assert glfeat.count_parameters(GLFeatNet(glfeat.GLFeatConfig(gem=False))) == 329_168


def test_forward_shapes_and_level_resolutions():
    net = GLFeatNet().eval()
    with torch.no_grad():
        maps = net(torch.rand(2, 3, 64, 96))
        levels = net.levels(torch.rand(1, 3, 64, 96))
    assert maps.descriptors.shape == (2, 128, 64, 96)
    assert maps.logits.shape == (2, 1, 64, 96)
    assert [tuple(t.shape[-2:]) for t in levels] == [(64, 96), (32, 48), (8, 12), (2, 3)]


def test_network_rejects_unpadded_input():
    with pytest.raises(ValueError, match="divisible by 32"):
        GLFeatNet()(torch.rand(1, 3, 50, 64))


def test_positional_embedding_follows_eq3():
    pe = sinusoidal_embedding_2d(128, 3, 5)
    assert pe.shape == (128, 3, 5)
    k = 3
    omega = 10000 ** (-2 * k / 64)
    x, y = 4, 2  # 0-based cell -> positions counted from 1
    assert pe[4 * k, y, x].item() == pytest.approx(np.sin(omega * (x + 1)), abs=1e-6)
    assert pe[4 * k + 1, y, x].item() == pytest.approx(np.cos(omega * (x + 1)), abs=1e-6)
    assert pe[4 * k + 2, y, x].item() == pytest.approx(np.sin(omega * (y + 1)), abs=1e-6)
    assert pe[4 * k + 3, y, x].item() == pytest.approx(np.cos(omega * (y + 1)), abs=1e-6)


def test_non_local_block_is_identity_at_init_and_attends_globally():
    torch.manual_seed(0)
    block = NonLocalBlock(16).eval()
    x = torch.randn(1, 16, 4, 5)
    assert torch.equal(block(x), x)  # BN scale starts at zero (Wang et al.)
    with torch.no_grad():
        block.bn.weight.fill_(1.0)
    y0 = block(x)
    x2 = x.clone()
    x2[0, :, 3, 4] += 5.0  # change one far cell: every output cell must change (global receptive field)
    changed = (block(x2) - y0).abs().sum(1)[0]
    assert bool((changed > 0).all())


def test_gem_changes_the_output_and_gem_off_ignores_it():
    torch.manual_seed(0)
    with_gem = GLFeatNet(glfeat.GLFeatConfig(gem=True)).eval()
    without = GLFeatNet(glfeat.GLFeatConfig(gem=False)).eval()
    state = {k: v for k, v in with_gem.state_dict().items() if not k.startswith("gem.")}
    without.load_state_dict(state, strict=True)
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        assert not torch.allclose(with_gem(x).logits, without(x).logits)


def test_alike_n_conformance_dense_and_fast(alike_model, alike_path, graffiti):
    """GLFeat with GEM off + ALIKE-N's weights reproduces ALIKE-N's own output on v_graffiti/1."""
    ref = np.load(alike_path.parent / "reference_v_graffiti_1.npz")
    x = inf.pad_batch([inf.image_to_tensor(graffiti)])
    assert x.shape[-2:] == ref["scores"].shape
    xy = ref["sample_xy"]
    with torch.inference_mode():
        maps = alike_model(x)
        levels = alike_model.levels(x)
        scores_fast = inf.fast_scores(alike_model, levels)[0].numpy()
        desc_fast = inf.fast_descriptors(alike_model, levels, 0, torch.from_numpy(xy).float()).numpy()
    scores_dense = torch.sigmoid(maps.logits[0, 0]).numpy()
    raw_dense = maps.descriptors[0][:, xy[:, 1], xy[:, 0]].t().numpy()
    np.testing.assert_allclose(scores_dense, ref["scores"], atol=1e-5)  # BN folded in eval: a few ulps
    np.testing.assert_allclose(raw_dense, ref["raw_descriptors"], atol=1e-5)
    np.testing.assert_allclose(scores_fast, ref["scores"], atol=1e-5)
    ref_unit = ref["raw_descriptors"] / np.linalg.norm(ref["raw_descriptors"], axis=1, keepdims=True)
    np.testing.assert_allclose(desc_fast, ref_unit, atol=1e-5)


def test_alike_checkpoint_needs_gem_off_for_strict_loading(alike_path):
    state = torch.load(alike_path, map_location="cpu", weights_only=True)
    with pytest.raises(RuntimeError, match="Missing key"):
        GLFeatNet(glfeat.GLFeatConfig(gem=True)).load_state_dict(state, strict=True)
    bad = dict(state)
    bad.pop("conv4.weight")
    with pytest.raises(RuntimeError, match="not an ALIKE-N state dict"):
        glfeat.GLFeat.from_alike_state_dict(bad)
