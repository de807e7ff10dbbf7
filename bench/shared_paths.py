"""The data root and the shared-weights folder of the bench scripts: ``--data`` and ``--shared-weights``, default
``$GLFEAT_DATA`` and ``$GLFEAT_SHARED_WEIGHTS``, else ``shared/data`` and ``shared/weights`` beside the repository."""

from __future__ import annotations

import argparse
from pathlib import Path

from glfeat.data import DATA_ENV, SHARED_WEIGHTS_ENV, add_path_flag, env_path

REPO = Path(__file__).resolve().parents[1]
BESIDE_DATA = REPO.parent / "shared" / "data"
BESIDE_WEIGHTS = REPO.parent / "shared" / "weights"
DATA = env_path(DATA_ENV, BESIDE_DATA)
SHARED_WEIGHTS = env_path(SHARED_WEIGHTS_ENV, BESIDE_WEIGHTS)


def add_path_flags(parser: argparse.ArgumentParser) -> None:
    """``--data`` and ``--shared-weights`` with the defaults above."""
    add_path_flag(parser, "--data", var=DATA_ENV, fallback=BESIDE_DATA, help="data root")
    help_weights = "folder with alike-n/alike-n.pth"
    add_path_flag(parser, "--shared-weights", var=SHARED_WEIGHTS_ENV, fallback=BESIDE_WEIGHTS, help=help_weights)
