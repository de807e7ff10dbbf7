"""Where the real datasets live. Nothing is downloaded: point ``GLFEAT_DATA`` at a folder with the layout of
``../shared/data`` (``photos/``, ``homography/`` in the HPatches layout, ``posed/strecha/``)."""

from __future__ import annotations

import os
from pathlib import Path

ENV_VAR = "GLFEAT_DATA"


def data_root() -> Path:
    """``$GLFEAT_DATA`` if set, else ``shared/data`` beside the project checkout."""
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env).expanduser()
    return Path(__file__).resolve().parents[2] / "shared" / "data"


def weights_root() -> Path:
    """``$GLFEAT_SHARED_WEIGHTS`` if set, else ``shared/weights`` beside the checkout (third-party checkpoints such
    as ALIKE-N, used by tests and as a training start; never shipped)."""
    env = os.environ.get("GLFEAT_SHARED_WEIGHTS")
    if env:
        return Path(env).expanduser()
    return Path(__file__).resolve().parents[2] / "shared" / "weights"
