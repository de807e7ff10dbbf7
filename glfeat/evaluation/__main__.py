"""Command line of the benchmarks.

    python -m glfeat.evaluation hpatches --root DIR --methods glfeat,alike-n,sift,orb --weights CKPT \\
        --shared-weights DIR --threshold 3 --max-keypoints 5000 --json hpatches.json --plot
    python -m glfeat.evaluation pose --data DIR --scenes Herz-Jesus-P8 --methods sift,orb --json pose.json

``--root`` defaults to the benchmark's folder of the data root (``--data``, default ``$GLFEAT_DATA``); the alike-n
methods read ``alike-n/alike-n.pth`` of ``--shared-weights`` (default ``$GLFEAT_SHARED_WEIGHTS``).

All methods run in one invocation on the same pairs. The table goes to stdout, ``--json`` gets everything (per pair,
per sequence / scene, per prefix, overall; infinite errors as ``null``). ``hpatches --plot [PATH]`` draws the MMA
curves of every method (:func:`glfeat.evaluation.plots.plot_mma`, needs matplotlib) to PATH, and MMA against
extraction speed to PATH's ``-speed`` sibling (``hpatches-speed.png``), or without PATH next
to the JSON file (``hpatches.json`` -> ``hpatches.png``).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

from ..config import PRECISIONS
from ..data import DATA_ENV, SHARED_WEIGHTS_ENV, add_path_flag, alike_n_checkpoint, require_path
from .baselines import ALIKE_METHODS, METHODS, build_extractors
from .hpatches import HOMOGRAPHY_METHODS, evaluate_hpatches, format_hpatches_table
from .pose import ESTIMATORS, evaluate_pose, format_pose_table


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not value > 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _names(text: str) -> list[str]:
    return [n.strip() for n in text.split(",") if n.strip()]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m glfeat.evaluation", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="benchmark", required=True)

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument(
            "--methods",
            type=_names,
            default=["glfeat", "alike-n", "sift", "orb"],
            help=f"comma-separated methods from {sorted(METHODS)} (default: glfeat,alike-n,sift,orb)",
        )
        sp.add_argument("--weights", help="GLFeat checkpoint for the 'glfeat' method (default: shipped weights)")
        help_weights = "folder with alike-n/alike-n.pth, for the alike-n methods"
        add_path_flag(sp, "--shared-weights", var=SHARED_WEIGHTS_ENV, help=help_weights)
        add_path_flag(sp, "--data", var=DATA_ENV, help="data root, whose benchmark folder is the default --root")
        sp.add_argument("--max-keypoints", type=_positive_int, default=5000, help="per image (default 5000)")
        sp.add_argument("--resize", type=_positive_int, help="resize long edge to this many pixels before detection")
        sp.add_argument("--device", help="torch device of the networks (default: cuda if available, else cpu)")
        sp.add_argument(
            "--precision",
            choices=PRECISIONS,
            default="auto",
            help="compute precision of the networks (default auto: float16 on CUDA, bfloat16 on CPUs with native "
            "bfloat16, else float32)",
        )
        sp.add_argument("--threads", type=_positive_int, help="torch and OpenCV CPU threads")
        sp.add_argument("--json", type=Path, help="write all results to this JSON file")
        sp.add_argument("--quiet", action="store_true", help="no progress lines on stderr")

    hp = sub.add_parser("hpatches", help="HPatches homography benchmark (Rep, MS, MMA, MHA, NF)")
    hp.add_argument("--root", type=Path, help="folder of sequences (default: DATA/homography)")
    hp.add_argument("--sequences", type=_names, help="comma-separated sequence names (default: all)")
    hp.add_argument("--threshold", type=_positive_float, default=3.0, help="pixels for Rep, MS, MMA@t, MHA@t")
    hp.add_argument("--homography-method", choices=HOMOGRAPHY_METHODS, default="ransac")
    hp.add_argument("--no-per-sequence", action="store_true", help="table without per-sequence rows")
    hp.add_argument(
        "--plot",
        nargs="?",
        const="",
        metavar="PATH",
        help="draw MMA against the threshold for every method to PATH (.png, .svg, .pdf; needs matplotlib), and "
        "MMA against extraction speed to PATH-speed; without PATH, next to --json as .png",
    )
    common(hp)

    pp = sub.add_parser("pose", help="relative-pose AUC on posed scenes (Strecha)")
    pp.add_argument("--root", type=Path, help="folder of scenes (default: DATA/posed/strecha)")
    pp.add_argument("--scenes", type=_names, help="comma-separated scene names (default: all)")
    pp.add_argument("--max-gap", type=_positive_int, default=3, help="pairs (i, i+d) for d = 1..max-gap (default 3)")
    pp.add_argument("--ransac-threshold", type=_positive_float, default=1.0, help="pixels (default 1)")
    pp.add_argument("--estimator", choices=sorted(ESTIMATORS), default="ransac")
    common(pp)
    return p


def _json_safe(obj):
    """Replace non-finite floats by None so that the output is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    return obj


#: The data root's folder each benchmark reads when ``--root`` is not given.
DEFAULT_FOLDERS = {"hpatches": Path("homography"), "pose": Path("posed") / "strecha"}


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    _check_methods(parser, args.methods)
    plot = _plot_path(parser, args)
    try:
        root = _benchmark_root(args)
        alike_weights = _alike_weights(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    import cv2
    import torch

    from ..allocator import retain_unless_disabled
    from ..model import WeightsNotFoundError

    retain_unless_disabled()
    if args.threads:
        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    try:
        extractors = build_extractors(
            args.methods,
            max_keypoints=args.max_keypoints,
            weights=args.weights,
            device=args.device,
            resize=args.resize,
            alike_weights=alike_weights,
            precision=args.precision,
        )
    except WeightsNotFoundError as exc:
        hint = " (pass --weights PATH or leave 'glfeat' out of --methods)" if "glfeat" in args.methods else ""
        print(f"error: {exc}{hint}", file=sys.stderr)
        return 2

    start = time.perf_counter()
    try:
        results, table = BENCHMARKS[args.benchmark](args, root, extractors)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    elapsed = time.perf_counter() - start
    results["settings"].update(
        methods=args.methods,
        weights=args.weights,
        resize=args.resize,
        device=args.device,
        precision=args.precision,
        threads=args.threads,
        wall_seconds=elapsed,
        versions={"python": platform.python_version(), "torch": torch.__version__, "opencv": cv2.__version__},
    )
    _report(args, results, table, elapsed)
    if plot is not None:
        from .plots import plot_mma, plot_speed_accuracy, speed_accuracy_path

        plain = _json_safe(results)
        print(f"wrote {plot_mma(plain, plot)}")
        print(f"wrote {plot_speed_accuracy(plain, speed_accuracy_path(plot))}")
    return 0


def _plot_path(parser: argparse.ArgumentParser, args: argparse.Namespace) -> Path | None:
    """Where ``--plot`` draws (checked before the run: a bad suffix or no matplotlib fails at once), or None."""
    if getattr(args, "plot", None) is None:
        return None
    if args.plot == "" and args.json is None:
        parser.error("--plot without a PATH goes next to --json: give --json FILE or --plot PATH")
    from .plots import check_output

    try:
        return check_output(args.json.with_suffix(".png") if args.plot == "" else args.plot)
    except (ValueError, ImportError) as exc:
        parser.error(str(exc))


def _check_methods(parser: argparse.ArgumentParser, methods: list[str]) -> None:
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        parser.error(f"unknown methods {unknown}; choose from {sorted(METHODS)}")
    if len(set(methods)) != len(methods):
        parser.error(f"duplicate methods in {methods}")


def _benchmark_root(args: argparse.Namespace) -> Path:
    """``--root``, else the benchmark's folder of the data root (``--data``, default ``$GLFEAT_DATA``)."""
    if args.root is not None:
        return args.root
    data = require_path(args.data, "--root DIR or --data DIR", DATA_ENV, f"{args.benchmark} data")
    return data / DEFAULT_FOLDERS[args.benchmark]


def _alike_weights(args: argparse.Namespace) -> Path | None:
    """The ALIKE-N checkpoint of ``--shared-weights`` (default ``$GLFEAT_SHARED_WEIGHTS``) if a method needs it."""
    needing = [m for m in args.methods if m in ALIKE_METHODS]
    if not needing:
        return None
    what = f"ALIKE-N checkpoint for {','.join(needing)}"
    return alike_n_checkpoint(require_path(args.shared_weights, "--shared-weights DIR", SHARED_WEIGHTS_ENV, what))


def _hpatches(args: argparse.Namespace, root: Path, extractors: dict) -> tuple[dict, str]:
    results = evaluate_hpatches(
        root,
        extractors,
        threshold=args.threshold,
        max_keypoints=args.max_keypoints,
        sequences=args.sequences,
        homography_method=args.homography_method,
        progress=not args.quiet,
    )
    return results, format_hpatches_table(results, per_sequence=not args.no_per_sequence)


def _pose(args: argparse.Namespace, root: Path, extractors: dict) -> tuple[dict, str]:
    results = evaluate_pose(
        root,
        args.scenes,
        extractors,
        max_keypoints=args.max_keypoints,
        max_gap=args.max_gap,
        threshold=args.ransac_threshold,
        estimator=args.estimator,
        progress=not args.quiet,
    )
    return results, format_pose_table(results)


#: Benchmark name -> ``(args, root, extractors) -> (results, table)``.
BENCHMARKS = {"hpatches": _hpatches, "pose": _pose}


def _report(args: argparse.Namespace, results: dict, table: str, elapsed: float) -> None:
    print(table)
    print(f"\n{args.benchmark}: {len(args.methods)} methods in {elapsed:.1f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(_json_safe(results), indent=1, allow_nan=False) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    sys.exit(main())
