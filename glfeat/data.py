"""Locations of the datasets and of third-party weights, always given by the caller.

Nothing is downloaded and nothing is looked for: library functions take a *data root* (a folder with ``photos/``,
``homography/`` in the HPatches layout and ``posed/strecha/``) or the path of a checkpoint as an argument. A
*shared-weights folder* holds third-party checkpoints such as ``alike-n/alike-n.pth`` (a training start and a
baseline, never shipped). The command-line entry points take both as flags whose default is an environment variable
(:data:`DATA_ENV`, :data:`SHARED_WEIGHTS_ENV`); :func:`add_path_flag` and :func:`require_path` are their helpers.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable, Iterable
from pathlib import Path

#: The environment variable the command lines read as the default data root.
DATA_ENV = "GLFEAT_DATA"
#: The environment variable the command lines read as the default shared-weights folder.
SHARED_WEIGHTS_ENV = "GLFEAT_SHARED_WEIGHTS"


def env_path(var: str, fallback: Path | None = None) -> Path | None:
    """``$var`` as a path (``~`` expanded), else ``fallback``: the default of a command-line path flag."""
    value = os.environ.get(var)
    return Path(value).expanduser() if value else fallback


def add_path_flag(
    parser: argparse.ArgumentParser, *flags: str, var: str, help: str, fallback: Path | None = None, **kwargs
) -> None:
    """A path flag of a command line whose default is ``$var``, else ``fallback``; its help names both."""
    default = f"${var}" if fallback is None else f"${var}, else {fallback}"
    kwargs.setdefault("metavar", "DIR")
    parser.add_argument(
        *flags, type=Path, default=env_path(var, fallback), help=f"{help} (default: {default})", **kwargs
    )


def require_path(path: str | Path | None, flag: str, var: str, what: str) -> Path:
    """``path`` as a :class:`~pathlib.Path`.

    Raises:
        ValueError: ``path`` is ``None`` (the message names ``what``, the flag and the variable).
    """
    if path is None:
        raise ValueError(f"no {what}: pass {flag} or set ${var}")
    return Path(path)


def alike_n_checkpoint(shared_weights: str | Path) -> Path:
    """The ALIKE-N checkpoint of a shared-weights folder: ``<shared_weights>/alike-n/alike-n.pth``."""
    return Path(shared_weights) / "alike-n" / "alike-n.pth"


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
