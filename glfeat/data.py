"""Where the real datasets live. Nothing is downloaded: point ``GLFEAT_DATA`` at a folder with the layout of
``../shared/data`` (``photos/``, ``homography/`` in the HPatches layout, ``posed/strecha/``)."""

from __future__ import annotations

import os
from pathlib import Path

ENV_VAR = "GLFEAT_DATA"


def _beside_checkout(name: str) -> Path:
    """``shared/<name>`` beside the source checkout (editable install), else beside the working directory."""
    candidates = [Path(__file__).resolve().parents[2] / "shared" / name, Path.cwd().resolve().parent / "shared" / name]
    return next((c for c in candidates if c.is_dir()), candidates[0])


def data_root() -> Path:
    """``$GLFEAT_DATA`` if set, else ``shared/data`` beside the project checkout (or the working directory)."""
    env = os.environ.get(ENV_VAR)
    return Path(env).expanduser() if env else _beside_checkout("data")


def weights_root() -> Path:
    """``$GLFEAT_SHARED_WEIGHTS`` if set, else ``shared/weights`` beside the checkout (third-party checkpoints such
    as ALIKE-N, used by tests and as a training start; never shipped)."""
    env = os.environ.get("GLFEAT_SHARED_WEIGHTS")
    return Path(env).expanduser() if env else _beside_checkout("weights")
