"""Command line (also ``glfeat train ...``):

* ``python -m glfeat.training [train] --config CONFIG [--run-dir DIR] [--data DIR] [--shared-weights DIR] ...``
* ``python -m glfeat.training revalidate RUN_DIR [--temperatures 1 4 8] [--data DIR] [--shared-weights DIR]``
* ``python -m glfeat.training export RUN_DIR --out glfeat/weights/glfeat.pth [--which best|revalidated|last|stepN]``

The config's data paths are relative to the data root: ``--data`` (or ``--data-root``), default ``$GLFEAT_DATA``,
else the config's ``data.root``. An ``alike-n`` start whose config names no ``model.alike_weights`` reads
``alike-n/alike-n.pth`` of the shared-weights folder: ``--shared-weights``, default ``$GLFEAT_SHARED_WEIGHTS``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..data import DATA_ENV, SHARED_WEIGHTS_ENV, add_path_flag, alike_n_checkpoint


def _add_path_flags(ap: argparse.ArgumentParser) -> None:
    help_data = "data root the config's data paths are relative to; without one, the config's data.root"
    add_path_flag(ap, "--data", "--data-root", dest="data_root", var=DATA_ENV, help=help_data)
    help_weights = "folder with alike-n/alike-n.pth, for an alike-n start whose config names no model.alike_weights"
    add_path_flag(ap, "--shared-weights", var=SHARED_WEIGHTS_ENV, help=help_weights)


def _alike_weights(args: argparse.Namespace) -> Path | None:
    return alike_n_checkpoint(args.shared_weights) if args.shared_weights is not None else None


def _train_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m glfeat.training",
        description="Train GLFeat with the paper's reinforcement-learning scheme (resumes an existing run folder).",
    )
    ap.add_argument("--config", required=True, type=Path, help="a .json or .toml training config")
    ap.add_argument("--run-dir", type=Path, help="run folder (default: runs/<config name>)")
    _add_path_flags(ap)
    ap.add_argument("--steps", type=int, help="override schedule.steps (e.g. to extend a finished run)")
    ap.add_argument("--device", help="override device (auto, cpu, cuda)")
    ap.add_argument("--threads", type=int, help="override torch/OpenCV CPU threads")
    ap.add_argument("--no-resume", action="store_true", help="start over even if the run folder has a state")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def _export_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m glfeat.training export",
        description="Write a run's best (or last) model as a GLFeat checkpoint with training metadata.",
    )
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--out", required=True, type=Path, help="e.g. glfeat/weights/glfeat.pth")
    ap.add_argument(
        "--which", default="best", help="best (by validation), last (the latest state) or step<N> (a validated step)"
    )
    ap.add_argument("--name", help="checkpoint name (default: the run's config name)")
    ap.add_argument(
        "--score-temperature",
        type=float,
        help="divide the score logit by this (default: the temperature the checkpoint was validated with)",
    )
    return ap


def _revalidate_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m glfeat.training revalidate",
        description="Validate every stored model of a run again (optionally at several score temperatures) and "
        "write best_revalidated.pth.",
    )
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--temperatures", type=float, nargs="+", default=[1.0])
    _add_path_flags(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    from ..allocator import retain_unless_disabled

    retain_unless_disabled()
    if argv and argv[0] == "export":
        args = _export_parser().parse_args(argv[1:])
        from .trainer import export_checkpoint

        try:
            meta = export_checkpoint(
                args.run_dir, args.out, which=args.which, name=args.name, score_temperature=args.score_temperature
            )
        except ValueError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        summary = {
            "out": str(args.out),
            "steps": meta["steps"],
            "start": meta["start"],
            "score_temperature": meta["score_temperature"],
            "validation": meta["validation"],
        }
        print(json.dumps(summary, indent=2))
        return 0
    if argv and argv[0] == "revalidate":
        args = _revalidate_parser().parse_args(argv[1:])
        from .trainer import revalidate

        try:
            result = revalidate(args.run_dir, args.temperatures, args.data_root, alike_weights=_alike_weights(args))
        except ValueError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        best = result["best"]
        print(json.dumps({k: best.get(k) for k in ("step", "score_temperature", "score", "metrics")}, indent=2))
        return 0
    if argv and argv[0] == "train":
        argv = argv[1:]
    args = _train_parser().parse_args(argv)
    from .config import load_config
    from .trainer import train

    try:
        cfg = load_config(args.config)
        changes: dict = {}
        if args.steps is not None:
            changes["schedule"] = {**cfg.to_dict()["schedule"], "steps": args.steps}
        if args.device:
            changes["device"] = args.device
        if args.threads:
            changes["threads"] = args.threads
        if changes:
            cfg = cfg.replace(**changes)
        run_dir = args.run_dir or Path("runs") / cfg.name
        result = train(
            cfg,
            run_dir,
            args.data_root,
            resume=not args.no_resume,
            progress=not args.no_progress,
            alike_weights=_alike_weights(args),
        )
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps({"run_dir": str(run_dir), **result}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
