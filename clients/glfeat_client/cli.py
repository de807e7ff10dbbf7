"""``glfeat-client``: the client library from the shell; each command mirrors one API call.

    glfeat-client extract IMAGES --out features.h5 --url http://gpu0:8000 --url http://gpu1:8000 --resize 1024
    glfeat-client extract IMAGES --out features.h5 --engine ray --ray-address auto --resize 1600  # Ray, in-process
    glfeat-client pairs features.h5 --out pairs.txt --mode sequential:10
    glfeat-client match features.h5 --pairs pairs.txt --out matches.h5 --url ...        # or --local
    glfeat-client sfm IMAGES --out DIR --url ...                                         # DIR/sparse/0: COLMAP model
    glfeat-client localize QUERY... --model DIR --url ...                                # name qw qx qy qz tx ty tz
    glfeat-client plot a.jpg [b.jpg] --out ab.png --url ...     # or --features F.h5 [--matches M.h5] (names)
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
EXIT_BROKEN_PIPE = 128 + signal.SIGPIPE  # what a shell reports for a command stopped by SIGPIPE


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


def _add_ray_flags(parser: argparse.ArgumentParser) -> None:
    """The flags of ``extract --engine ray`` (:func:`glfeat_client.ray_extract.extract_with_ray`)."""
    g = parser.add_argument_group("--engine ray", "a Ray Data job: service mode with --url, else in-process mode")
    g.add_argument("--ray-address", help="the Ray cluster (default $RAY_ADDRESS, a running local one, or a new one)")
    g.add_argument("--ray-actors", type=int, help="actors (default: one per --url, per GPU, or per --ray-cpus CPUs)")
    g.add_argument("--ray-shard-size", type=int, default=64, help="images per batch and per shard file (default 64)")
    g.add_argument("--ray-keep-shards", action="store_true", help="keep the shards (OUT.shards/) once merged")
    g.add_argument("--ray-cpus", type=float, default=1.0, help="CPUs per actor (a CPU actor's torch threads)")
    g.add_argument("--ray-gpus", type=float, help="in-process: GPUs per actor (0.5: two per GPU; default 1 or 0)")
    g.add_argument("--weights", default="default", help="in-process: shipped weights name or checkpoint path")
    g.add_argument("--precision", help="in-process: compute precision (default: the library's)")


def _retry(args):
    from .client import RetryPolicy

    return RetryPolicy(
        attempts=max(1, args.retries),
        give_up_unreachable_s=max(0.0, args.give_up_unreachable),
        give_up_down_s=max(0.0, args.give_up_down),
    )


def _client(args):
    from .client import GLFeatClient

    urls = args.url or [os.environ.get("GLFEAT_URL", DEFAULT_URL)]
    return GLFeatClient(urls, timeout=args.timeout, retry=_retry(args), api_key=args.api_key)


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
    p.add_argument(
        "--engine",
        choices=("threads", "ray"),
        default="threads",
        help="threads: this process sends the requests (default); ray: a Ray Data job over a cluster",
    )
    _add_client_flags(p)
    _add_ray_flags(p)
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
    p.add_argument(
        "--no-refine-principal-point",
        dest="refine_principal_point",
        action="store_false",
        help="keep the principal points at the image centres (default: a final bundle adjustment refines those of "
        "cameras shared by enough registered images)",
    )
    p.add_argument("--threads", type=int, default=-1, help="COLMAP threads (-1: all cores)")
    p.add_argument(
        "--plot-dir",
        type=Path,
        help="a picture (PNG) here of each image that failed to register or has the fewest 3-D points",
    )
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

    p = command("plot", help="a picture of an image's keypoints, or of the matches of two images")
    p.add_argument("images", type=Path, nargs="+", metavar="IMAGE", help="one image (keypoints) or two (matches)")
    p.add_argument("--out", type=Path, required=True, help="the picture: .png, .svg, .pdf or .jpg")
    p.add_argument("--features", type=Path, help="draw from this features.h5 (IMAGE: its names), not the service")
    p.add_argument("--matches", type=Path, help="with --features and two names: the matches.h5 to draw")
    p.add_argument("--image-dir", type=Path, help="with --features: the folder the names are relative to (default .)")
    p.add_argument("--max-lines", type=int, help="draw at most this many matches (a random subset)")
    p.add_argument("--width", type=int, help="of the picture in pixels (default 1200)")
    p.add_argument("--colors", type=int, help="a PNG with a palette of this many colours (2-256): smaller files")
    _add_client_flags(p)
    _add_option_flags(p, ExtractOptions)
    _add_option_flags(p, MatchOptions)

    p = command("info", help="GET /info and /readyz of each server")
    _add_client_flags(p)
    return parser


def _cmd_extract(args) -> int:
    options = _from_args(ExtractOptions, args)
    if args.engine == "ray":
        report = _extract_on_ray(args, options)
    else:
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


def _extract_on_ray(args, options):
    from .ray_extract import InProcess, Service, extract_with_ray

    if args.url:
        mode = Service(args.url, api_key=args.api_key, timeout=args.timeout, retry=_retry(args),
                       requests=args.concurrency, cpus=args.ray_cpus)  # fmt: skip
    else:
        mode = InProcess(weights=args.weights, precision=args.precision, gpus=args.ray_gpus, cpus=args.ray_cpus)
    return extract_with_ray(
        args.images, args.out, options, mode=mode, actors=args.ray_actors, shard_size=args.ray_shard_size,
        address=args.ray_address, progress=args.progress, overwrite=args.overwrite, keep_shards=args.ray_keep_shards,
    )  # fmt: skip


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
            progress=args.progress, refine_principal_point=args.refine_principal_point,
        )  # fmt: skip
    stats = result.stats()
    print(json.dumps({"model": str(result.model), **stats, "timings_s": result.timings, "failed": result.failed}))
    if args.plot_dir:
        from .viz import plot_sfm_images

        pictures = plot_sfm_images(result.reconstruction, args.images, args.plot_dir, result.images,
                                   features=result.features)  # fmt: skip
        print(f"{args.plot_dir}: {len(pictures)} pictures", file=sys.stderr)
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


def _cmd_plot(args) -> int:
    from . import viz

    if len(args.images) > 2:
        raise ValueError(f"plot takes one image (keypoints) or two (matches), got {len(args.images)}")
    if args.matches and (not args.features or len(args.images) != 2):
        raise ValueError("--matches needs --features and two image names")
    if args.image_dir and not args.features:
        raise ValueError("--image-dir goes with --features (without it, IMAGE is a file)")
    viz.check_output(args.out, args.colors)  # before any request: a bad suffix or no matplotlib fails at once
    names, sources, drawn = (_plot_inputs_from_files if args.features else _plot_inputs_from_service)(args)
    common = {"names": names, "width": args.width}
    if isinstance(drawn, list):
        fig = viz.plot_keypoints(sources, drawn, **common)
    else:
        fig = viz.plot_matches(*sources, drawn, max_lines=args.max_lines, **common)
    viz.save(fig, args.out, colors=args.colors)
    print(f"{args.out}: {fig.get_suptitle()}")
    return EXIT_OK


def _plot_inputs_from_files(args):
    """Names, image paths and what to draw (a list of features, or a match result) from hloc files."""
    from . import viz

    names = [p.as_posix() for p in args.images]
    sources = [(args.image_dir or Path()) / n for n in names]
    try:
        if args.matches:
            return names, sources, viz.read_match_result(args.features, args.matches, *names)
        return names, sources, [viz.read_features(args.features, n) for n in names]
    except KeyError as err:
        raise ValueError(err.args[0]) from None


def _plot_inputs_from_service(args):
    """Names, image paths and what to draw: each image's features, and for two images their matches."""
    sources = list(args.images)
    with _client(args) as client:
        features = [client.extract(s, _from_args(ExtractOptions, args)) for s in sources]
        drawn = client.match(*features, _from_args(MatchOptions, args)) if len(sources) == 2 else features
    return [p.name for p in sources], sources, drawn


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
    "plot": _cmd_plot,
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
    except BrokenPipeError:
        # the reader of the output left early (``| head``): no traceback, and none at exit when Python flushes
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE


if __name__ == "__main__":
    sys.exit(main())
