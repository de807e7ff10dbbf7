"""Where the real datasets live. Nothing is downloaded: point ``GLFEAT_DATA`` at a folder with the layout of
``../shared/data`` (``photos/``, ``homography/`` in the HPatches layout, ``posed/strecha/``)."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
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


def select_folders(
    root: Path, is_item: Callable[[Path], bool], names: Iterable[str] | None, what: str, layout: str
) -> list[Path]:
    """The ``what`` folders under ``root`` (sorted), or ``root`` itself if it is one; only ``names`` if given.

    Raises:
        ValueError: no such folder under ``root`` (``layout`` says what one looks like), or a requested name is
            absent (the message lists the available ones).
    """
    folders = [root] if is_item(root) else sorted((p for p in root.iterdir() if is_item(p)), key=str)
    if not folders:
        raise ValueError(f"no {what} ({layout}) under {root}")
    if names is None:
        return folders
    names = list(names)
    by_name = {f.name: f for f in folders}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise ValueError(f"{what} {missing} not found under {root}; available: {sorted(by_name)}")
    return [by_name[n] for n in names]
