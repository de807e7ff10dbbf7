"""Where the tests find the real data and the shared weights: ``$GLFEAT_DATA`` and ``$GLFEAT_SHARED_WEIGHTS`` if
set, else ``shared/data`` and ``shared/weights`` beside the repository. For every test folder (no fixtures, no torch
of its own)."""

from __future__ import annotations

from pathlib import Path

from glfeat.data import DATA_ENV, SHARED_WEIGHTS_ENV, alike_n_checkpoint, env_path

REPO = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    """The data root (``photos/``, ``homography/``, ``posed/strecha/``)."""
    return env_path(DATA_ENV, REPO.parent / "shared" / "data")


def weights_root() -> Path:
    """The shared-weights folder (``alike-n/alike-n.pth``)."""
    return env_path(SHARED_WEIGHTS_ENV, REPO.parent / "shared" / "weights")


def alike_n_path() -> Path:
    """The ALIKE-N checkpoint of the shared-weights folder."""
    return alike_n_checkpoint(weights_root())
