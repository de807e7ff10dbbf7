"""The ONNX export and the onnxruntime backend: ONNX Runtime's fusion levels and features equal torch float32's on
real images, the ``glfeat export onnx`` command, the service's ``backend`` setting, and the errors.

Tolerances (measured with the shipped weights on v_graffiti/1, a BSDS500 photo and an Urban100 photo):

* levels: max |ORT - torch| <= 2e-5 x the level's max |value| (measured <= 5e-6: up to 1.1e-4 on level 4, whose
  values reach 24, after the non-local block's softmax; <= 3e-5 on levels 1-3);
* features, 5000 keypoints: at least 99.9% of the keypoints at the same position (within 1e-3 px; measured 99.98%
  and 100%: near-equal logits at the top-k boundary can swap one keypoint for another), their scores within 1e-5
  (measured 3.2e-6) and descriptors within 2e-5 (measured 5.2e-6).
"""

from __future__ import annotations

import json
import sys
import typing

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

import glfeat
from glfeat import inference as inf
from glfeat import onnx as gonnx
from glfeat.cli import main as cli_main
from glfeat.network import sinusoidal_embedding_2d
from glfeat_contract import wire
from glfeat_service import Settings, create_app
from glfeat_service.cli import parse_settings
from tests.service.conftest import TestClient, assert_same_features, encode, wait_ready

LEVEL_RTOL = 2e-5
SAME_POSITION_PX = 1e-3
MIN_SAME_FRACTION = 0.999
SCORE_ATOL, DESCRIPTOR_ATOL = 1e-5, 2e-5


@pytest.fixture(scope="module")
def shipped() -> glfeat.GLFeat:
    try:
        return glfeat.GLFeat.from_pretrained(device="cpu")
    except glfeat.WeightsNotFoundError as err:
        pytest.skip(str(err))


@pytest.fixture(scope="module")
def cache_home(tmp_path_factory):
    """An ``XDG_CACHE_HOME`` holding the shipped weights' export, as :func:`glfeat.onnx.cached_export` names it."""
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def onnx_file(shipped, cache_home):
    return gonnx.cached_export(shipped, cache_home / "glfeat" / "onnx")


@pytest.fixture(scope="module")
def ort_model(onnx_file) -> glfeat.GLFeat:
    return glfeat.GLFeat.from_pretrained(device="cpu", backend="onnxruntime", onnx_path=onnx_file)


@pytest.mark.parametrize("size", [(3, 4), (15, 20), (7, 9)])
def test_traceable_positional_embedding_equals_the_network(size):
    x = torch.zeros(1, 128, *size)
    assert torch.equal(gonnx._positional_embedding(128, x), sinusoidal_embedding_2d(128, *size))


def _batch(image: np.ndarray, n: int) -> torch.Tensor:
    """``n`` images of one padded size: the image, then its mirror image."""
    return inf.pad_batch([inf.image_to_tensor(image), inf.image_to_tensor(np.ascontiguousarray(image[:, ::-1]))][:n])


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("name", ["graffiti", "photo_small"])  # 800x640 and 481x321 (padded to 512x352)
def test_levels_equal_torch_float32(shipped, ort_model, request, name, n):
    x = _batch(request.getfixturevalue(name), n)
    with torch.inference_mode():
        want = shipped._levels(x, "float32")
        got = ort_model._levels(x, "float32")
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape and g.dtype == torch.float32 and g.stride() == w.stride()
        diff = (g - w).abs().max().item()
        assert diff <= LEVEL_RTOL * w.abs().max().item(), (diff, w.abs().max().item())


def _compare_features(got: glfeat.Features, want: glfeat.Features) -> float:
    """The fraction of ``want``'s keypoints that ``got`` has at the same position; their scores and descriptors
    must agree."""
    got, want = got.numpy(), want.numpy()
    assert len(got) == len(want) and got.image_size == want.image_size
    dist, idx = cKDTree(got.keypoints).query(want.keypoints)
    same = dist <= SAME_POSITION_PX
    np.testing.assert_allclose(got.scores[idx[same]], want.scores[same], atol=SCORE_ATOL)
    np.testing.assert_allclose(got.descriptors[idx[same]], want.descriptors[same], atol=DESCRIPTOR_ATOL)
    return float(same.mean())


@pytest.mark.parametrize("name", ["graffiti", "photo_small"])
def test_extraction_equals_torch_float32(shipped, ort_model, request, name):
    image = request.getfixturevalue(name)
    want = shipped.extract(image, max_keypoints=5000, precision="float32")
    got = ort_model.extract(image, max_keypoints=5000, precision="float32")
    assert _compare_features(got, want) >= MIN_SAME_FRACTION


def test_batched_extraction_equals_single(ort_model, photo_small):
    images = [photo_small, np.ascontiguousarray(photo_small[::-1])]
    batch = ort_model.extract_batch(images, max_keypoints=1000, precision="float32")
    for image, f in zip(images, batch, strict=True):
        assert _compare_features(f, ort_model.extract(image, max_keypoints=1000, precision="float32")) == 1.0


def test_export_command_writes_a_file_that_loads(shipped, tmp_path, capsys):
    out = tmp_path / "glfeat.onnx"
    assert cli_main(["export", "onnx", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["out"] == str(out) and summary["outputs"] == list(gonnx.OUTPUT_NAMES)
    levels = gonnx.OnnxLevels(out).bind(shipped)
    x = torch.rand(3, 3, 64, 96, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        for g, w in zip(levels(x), shipped.levels(x), strict=True):
            assert (g - w).abs().max().item() <= LEVEL_RTOL * w.abs().max().item()


def test_service_with_backend_onnxruntime_answers_extract(ort_model, photo_small, cache_home, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(cache_home))  # the export of the module's fixture: nothing to export
    monkeypatch.setenv("GLFEAT_BACKEND", "onnxruntime")
    settings = Settings(precision="float32", max_batch_size=2, max_delay_ms=1.0)
    assert settings.backend == "onnxruntime" and parse_settings(["--backend", "torch"]).backend == "torch"
    with TestClient(create_app(settings)) as client:
        wait_ready(client)
        assert client.app.state.runtime.model.__dict__.get("onnx_levels") is not None
        r = client.post("/extract", content=encode(photo_small), headers={"content-type": "image/png"})
        assert r.status_code == 200, r.text
        got = wire.decode_extract(r.content, wire.MSGPACK)
    assert_same_features(got, ort_model.extract(photo_small, precision="float32").numpy())


def test_unknown_backend_is_a_clear_error():
    with pytest.raises(ValueError, match=r"backend must be one of \('torch', 'onnxruntime'\), got 'tensorrt'"):
        glfeat.GLFeat.from_pretrained(device="cpu", backend="tensorrt")
    with pytest.raises(ValueError, match="backend"):
        Settings(backend="tensorrt")
    with pytest.raises(ValueError, match="computes float32"):
        Settings(backend="onnxruntime", precision="bfloat16")
    assert typing.get_args(Settings.model_fields["backend"].annotation) == gonnx.BACKENDS


def test_missing_extra_names_it(onnx_file, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime raises ImportError
    with pytest.raises(ImportError, match=r"glfeat\[onnx\]"):
        glfeat.GLFeat.from_pretrained(device="cpu", backend="onnxruntime", onnx_path=onnx_file)


def test_file_of_other_weights_or_changed_weights_fail_loudly(onnx_file):
    torch.manual_seed(0)
    with pytest.raises(ValueError, match="exported from other weights"):
        gonnx.use_onnxruntime(glfeat.GLFeat(), onnx_path=onnx_file)
    model = glfeat.GLFeat.from_pretrained(device="cpu", backend="onnxruntime", onnx_path=onnx_file)
    with torch.no_grad():
        model.conv1.weight.mul_(1.0)  # an in-place update, as an optimiser step or load_state_dict does
    with pytest.raises(RuntimeError, match="weights changed"):
        model.extract(np.zeros((64, 64, 3), np.uint8))


def test_training_mode_keeps_the_torch_module(onnx_file):
    model = glfeat.GLFeat.from_pretrained(device="cpu", backend="onnxruntime", onnx_path=onnx_file).train()
    assert all(t.requires_grad for t in model._levels(torch.rand(1, 3, 64, 64), "float32"))
