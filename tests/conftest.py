"""Shared fixtures: real images from the data root, the ALIKE-N checkpoint, seeded random models (the locations are
those of :mod:`tests.data_paths`)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import glfeat
from tests.data_paths import alike_n_path, data_root


def pytest_configure(config):
    torch.set_num_threads(2)
    # servers the tests start stop at once; tests/service/test_drain.py sets the grace it is about explicitly
    os.environ.setdefault("GLFEAT_SHUTDOWN_GRACE_S", "0")


def read_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(path)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="session")
def data_dir() -> Path:
    root = data_root()
    if not (root / "homography").is_dir():
        pytest.skip(f"real data not found at {root} (set GLFEAT_DATA)")
    return root


@pytest.fixture(scope="session")
def alike_path() -> Path:
    path = alike_n_path()
    if not path.is_file():
        pytest.skip(f"ALIKE-N checkpoint not found at {path} (set GLFEAT_SHARED_WEIGHTS)")
    return path


@pytest.fixture(scope="session")
def alike_model(alike_path) -> glfeat.GLFeat:
    return glfeat.GLFeat.from_pretrained(alike_path, device="cpu")


@pytest.fixture(scope="session")
def random_model() -> glfeat.GLFeat:
    torch.manual_seed(0)
    model = glfeat.GLFeat()
    # BatchNorm statistics and the GEM's zero-initialised output scale would make a fresh net nearly trivial; give
    # every BN a random affine map so the GEM and all levels contribute to the output.
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    return model.eval()


@pytest.fixture(scope="session")
def graffiti(data_dir) -> np.ndarray:
    return read_rgb(data_dir / "homography" / "v_graffiti" / "1.ppm")


@pytest.fixture(scope="session")
def photo_small(data_dir) -> np.ndarray:
    """A real 481x321 photo (odd sizes, not multiples of 32)."""
    files = sorted((data_dir / "photos" / "bsds500" / "val").glob("*.jpg"))
    return read_rgb(files[0])
