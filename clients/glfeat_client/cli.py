"""``glfeat-client``: the client library from the shell; each command mirrors one API call.

    glfeat-client extract IMAGES --out features.h5 --url http://gpu0:8000 --url http://gpu1:8000 --resize 1024
    glfeat-client pairs features.h5 --out pairs.txt --mode sequential:10
    glfeat-client match features.h5 --pairs pairs.txt --out matches.h5 --url ...        # or --local
    glfeat-client sfm IMAGES --out DIR --url ...                                         # DIR/sparse/0: COLMAP model
    glfeat-client localize QUERY... --model DIR --url ...                                # name qw qx qy qz tx ty tz
    glfeat-client info --url ...

The server URLs come from ``--url`` (repeatable, or comma-separated), else ``$GLFEAT_URL``, else
``http://127.0.0.1:8000``; the API key from ``--api-key``, else ``$GLFEAT_API_KEY`` (better: a flag shows in the
process list). Extraction flags are the fields of :class:`glfeat_client.ExtractOptions`, match flags those
of :class:`glfeat_client.MatchOptions`, with the same defaults. Exit status: 0 done, 1 some images were rejected
(the others are written), 2 bad usage or input, 3 the service could not be reached, refused the API key or failed,
130 interrupted (rerun the same command to continue).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import signal
import sys
from pathlib import Path

from .options import ExtractOptions, MatchOptions, parse_scales, specs

DEFAULT_URL = "http://127.0.0.1:8000"
EXIT_OK, EXIT_PARTIAL, EXIT_USAGE, EXIT_SERVICE, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


def _add_option_flags(parser: argparse.ArgumentParser, cls, skip=()) -> None:
    """One flag per option of ``cls`` (its type, choices and description from :mod:`glfeat_contract.options`)."""
    for name, (kind, spec) in specs(cls).items():
        if name in skip:
            continue
        flag = "--" + name.replace("_", "-")
        if kind is bool:
            parser.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=spec.doc)
        else:
            kind = parse_scales if kind is tuple else kind
            parser.add_argument(flag, dest=name, type=kind, choices=spec.choices, default=None, help=spec.doc)


def _from_args(cls, args: argparse.Namespace):
    return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name)})


def _add_client_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--url", action="append", help=f"server base URL, repeatable (default $GLFEAT_URL or {DEFAULT_URL})"
    )
    parser.add_argument(
        "--api-key",
        metavar="TOKEN",
        help="the service's API key (default $GLFEAT_API_KEY, which keeps it out of the process list)",
    )
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds per request attempt")
    parser.add_argument(
        "--retries", type=int, default=6, help="attempts per request on 408/429/502/503/504 and broken connections"
    )
    parser.add_argument(
        "--give-up-unreachable",
        type=float,
        default=8.0,
        metavar="S",
        help="seconds to keep trying to connect while no server has answered yet (default 8)",
    )
    parser.add_argument(
        "--give-up-down",
        type=float,
        default=60.0,
        metavar="S",
        help="seconds to wait out an outage of servers that answered before (default 60)",
    )
    parser.add_argument("--concurrency", type=int, help="requests in flight (default: fills every server's batcher)")


def _client(args):
    from .client import GLFeatClient, RetryPolicy

    urls = args.url or [os.environ.get("GLFEAT_URL", DEFAULT_URL)]
    retry = RetryPolicy(
        attempts=max(1, args.retries),
        give_up_unreachable_s=max(0.0, args.give_up_unreachable),
        give_up_down_s=max(0.0, args.give_up_down),
    )
    return GLFeatClient(urls, timeout=args.timeout, retry=retry, api_key=args.api_key)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="glfeat-client", description=__doc__.split("\n\n")[0])
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="store_true", help="log each stored item (stderr)")
    common.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars")
    sub = parser.add_subparsers(dest="command", required=True)

    def command(name: str, help: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=help, parents=[common])

    p = command("extract", help="images -> hloc features.h5 (resumable)")
    p.add_argument("images", type=Path, help="an image folder (names: paths relative to it)")
    p.add_argument("--out", type=Path, required=True, help="the features.h5 to write or continue")
    p.add_argument("--overwrite", action="store_true", help="start the file afresh")
    _add_client_flags(p)
    _add_option_flags(p, ExtractOptions)

    p = command("pairs", help="a pairs file from the names in a features.h5")
    p.add_argument("features", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--mode", default="exhaustive", help="exhaustive, sequential[:N] or a pairs file to filter")

    p = command("match", help="features.h5 + pairs -> hloc matches.h5 (resumable)")
    p.add_argument("features", type=Path)
    p.add_argument("--pairs", required=True, help="a pairs file, or exhaustive / sequential[:N]")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--local", action="store_true", help="mutual NN here (numpy) instead of the service's /match")
    p.add_argument("--overwrite", action="store_true")
    _add_client_flags(p)
    _add_option_flags(p, MatchOptions)

    p = command("sfm", help="images -> COLMAP model (features, matches, database, pycolmap mapping)")
    p.add_argument("images", type=Path)
    p.add_argument("--out", type=Path, required=True, help="output folder; DIR/sparse/0 is the model")
    p.add_argument("--pairs", default="exhaustive", help="exhaustive, sequential[:N] or a pairs file")
    p.add_argument("--matcher", choices=("service", "local"), default="service")
    p.add_argument("--camera-model", default="SIMPLE_RADIAL", help="COLMAP camera model")
    p.add_argument("--camera-params", help="comma-separated known parameters of that model (all images)")
    p.add_argument("--camera-mode", choices=("auto", "single", "per_image"), default="auto")
    p.add_argument("--threads", type=int, default=-1, help="COLMAP threads (-1: all cores)")
    _add_client_flags(p)
    _add_option_flags(p, ExtractOptions)
    _add_option_flags(p, MatchOptions, skip=("geometry", "ransac_threshold"))

    p = command("localize", help="query images -> absolute poses in a COLMAP model")
    p.add_argument("queries", type=Path, nargs="+", help="query image files")
    p.add_argument("--model", type=Path, required=True, help="an sfm output folder, or a COLMAP model folder")
    p.add_argument("--features", type=Path, help="reference features.h5 (default: MODEL/features.h5)")
    p.add_argument("--out", type=Path, help="write 'name qw qx qy qz tx ty tz' lines here (default: stdout)")
    p.add_argument("--matcher", choices=("service", "local"), default="service")
    p.add_argument("--max-error", type=float, default=12.0, help="RANSAC reprojection threshold (pixels)")
    _add_client_flags(p)
    _add_option_flags(p, MatchOptions, skip=("geometry", "ransac_threshold"))

    p = command("info", help="GET /info and /readyz of each server")
    _add_client_flags(p)
    return parser


def _cmd_extract(args) -> int:
    options = _from_args(ExtractOptions, args)
    with _client(args) as client:
        report = client.extract_many(
            args.images, args.out, options, concurrency=args.concurrency, progress=args.progress,
            overwrite=args.overwrite, on_result=_log_written if args.verbose else None,
        )  # fmt: skip
    print(
        f"{args.out}: {len(report.written)} written, {len(report.skipped)} already there, {len(report.failed)} failed"
    )
    for name, reason in report.failed.items():
        print(f"failed {name}: {reason}", file=sys.stderr)
    return EXIT_PARTIAL if report.failed else EXIT_OK


def _log_written(name: str, _features) -> None:
    print(f"wrote {name}", file=sys.stderr, flush=True)


def _cmd_pairs(args) -> int:
    from . import hloc
    from .sfm import make_pairs

    pairs = make_pairs(hloc.list_names(args.features), args.mode)
    hloc.write_pairs(args.out, pairs)
    print(f"{args.out}: {len(pairs)} pairs")
    return EXIT_OK


def _cmd_match(args) -> int:
    from . import hloc
    from .sfm import make_pairs

    options = _from_args(MatchOptions, args)
    pairs = make_pairs(hloc.list_names(args.features), args.pairs)
    common = {"options": options, "progress": args.progress, "overwrite": args.overwrite}
    if args.local:
        n = hloc.match_pairs(args.features, pairs, args.out, **common)
    else:
        with _client(args) as client:
            n = hloc.match_pairs(
                args.features, pairs, args.out, client=client, concurrency=args.concurrency or 8, **common
            )
    print(f"{args.out}: {n} pairs matched, {len(pairs) - n} already there")
    return EXIT_OK


def _quiet_colmap(args) -> None:
    """COLMAP logs every step of the mapper at INFO; keep its warnings and errors unless -v."""
    if not args.verbose:
        import pycolmap

        pycolmap.logging.minloglevel = pycolmap.logging.WARNING


def _cmd_sfm(args) -> int:
    from .sfm import run_sfm

    _quiet_colmap(args)
    params = None
    if args.camera_params:
        try:
            params = [float(v) for v in args.camera_params.split(",")]
        except ValueError:
            raise ValueError(f"--camera-params must be comma-separated numbers, got {args.camera_params!r}") from None
    with _client(args) as client:
        result = run_sfm(
            client, args.images, args.out,
            options=_from_args(ExtractOptions, args), match_options=_from_args(MatchOptions, args),
            pairs=args.pairs, matcher=args.matcher, camera_model=args.camera_model, camera_params=params,
            camera_mode=args.camera_mode, num_threads=args.threads, concurrency=args.concurrency,
            progress=args.progress,
        )  # fmt: skip
    stats = result.stats()
    print(json.dumps({"model": str(result.model), **stats, "timings_s": result.timings, "failed": result.failed}))
    if result.reconstruction is None:
        print("no model could be reconstructed", file=sys.stderr)
        return EXIT_SERVICE if not result.images else EXIT_PARTIAL
    return EXIT_PARTIAL if result.failed or stats["registered"] < stats["images"] else EXIT_OK


def _cmd_localize(args) -> int:
    from .sfm import localize

    model = args.model / "sparse" / "0" if (args.model / "sparse" / "0").is_dir() else args.model
    features = args.features or args.model / "features.h5"
    if not features.is_file():
        raise ValueError(f"reference features {features} not found; give --features")
    import pycolmap

    _quiet_colmap(args)
    reconstruction = pycolmap.Reconstruction(str(model))
    lines, failed = [], 0
    with _client(args) as client:
        for query in args.queries:
            loc = localize(query, reconstruction, features, client=client, matcher=args.matcher,
                           match_options=_from_args(MatchOptions, args), max_error=args.max_error)  # fmt: skip
            if not loc.success:
                failed += 1
                print(
                    f"not localized {loc.name}: {loc.num_inliers} inliers of {loc.num_correspondences}", file=sys.stderr
                )
                continue
            x, y, z, w = (float(v) for v in loc.cam_from_world.rotation.quat)
            t = [float(v) for v in loc.cam_from_world.translation]
            lines.append(f"{loc.name} {w:.9g} {x:.9g} {y:.9g} {z:.9g} {t[0]:.9g} {t[1]:.9g} {t[2]:.9g}")
            if args.verbose:
                print(f"{loc.name}: {loc.num_inliers}/{loc.num_correspondences} inliers", file=sys.stderr)
    text = "".join(line + "\n" for line in lines)
    if args.out:
        args.out.write_text(text)
    else:
        sys.stdout.write(text)
    return EXIT_PARTIAL if failed else EXIT_OK


def _cmd_info(args) -> int:
    with _client(args) as client:
        states = client.health()
        infos = {}
        for url, state in states.items():
            infos[url] = {"state": state, "info": client.info(url) if state != "unreachable" else None}
    print(json.dumps(infos, indent=2))
    return EXIT_OK if all(s == "ready" for s in states.values()) else EXIT_SERVICE


COMMANDS = {
    "extract": _cmd_extract,
    "pairs": _cmd_pairs,
    "match": _cmd_match,
    "sfm": _cmd_sfm,
    "localize": _cmd_localize,
    "info": _cmd_info,
}


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    from .errors import GLFeatError

    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per request otherwise
    signal.signal(signal.SIGTERM, _interrupt)  # a scheduler's stop: finish the item being written, then leave
    try:
        return COMMANDS[args.command](args)
    except KeyboardInterrupt:
        print("interrupted; what was written is kept: rerun the same command to continue", file=sys.stderr)
        return EXIT_INTERRUPTED
    except GLFeatError as err:
        print("error: " + " ".join(str(err).split()), file=sys.stderr)  # one line, whatever the server's detail
        return EXIT_SERVICE
    except (ValueError, TypeError, FileNotFoundError, ImportError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
