"""SfM on the Strecha scenes: GLFeat through the service against COLMAP's own SIFT pipeline, in one run.

For each scene (``posed/strecha/<scene>``):

* **GLFeat**: ``glfeat_client.sfm.run_sfm`` — images -> service ``/extract`` -> features.h5 -> exhaustive pairs ->
  service ``/match`` -> COLMAP database -> pycolmap geometric verification -> incremental mapping;
* **SIFT**: ``pycolmap.extract_features`` + ``pycolmap.match_exhaustive`` + ``pycolmap.incremental_mapping``;
* **SIFT + principal point**: the SIFT models after ``glfeat_client.sfm.refine_principal_points``, the final
  bundle adjustment GLFeat's pipeline ends with (COLMAP's own keeps the principal point at the image centre);

all with one shared SIMPLE_RADIAL camera (the scenes are one camera each), the same COLMAP thread count and the
images as they are (1024 x 683). Reported: registered images, mean track length, mean reprojection error (px),
median camera-centre error against the laser-scan ground truth after a similarity (Umeyama) alignment of the
registered centres (scene units), and the end-to-end wall time (GLFeat: with the server already up and warm).
Verification and mapping are random (RANSAC samples, the mapper's choices): each pipeline runs them ``--seeds``
times (seeds 0, 1, ...; GLFeat on its one extraction and matching, SIFT on its one extraction) and the row gives the
run with the median centre error, every seed's error and the fewest images registered; the wall time is the first
seed's end-to-end run.
The "robust" column fits the alignment again without the cameras more than 3x the median error and 5% of the
scene's camera spread off, and counts them as misplaced (one misregistered image pulls a least-squares alignment
and so every error). Then the localization of a held-out image (the middle one) against a GLFeat reconstruction of
the others: centre error after the robust alignment of the references, rotation error, inliers.

    .venv/bin/python bench/sfm.py                        # starts a local server (shipped weights, else ALIKE-N)
    .venv/bin/python bench/sfm.py --url http://127.0.0.1:8000 --scenes Herz-Jesus-P8 --json sfm.json
    .venv/bin/python bench/sfm.py --weights /path/to/checkpoint.pth --max-keypoints 8192

The ``ok`` column: GLFeat registers every image, as SIFT does, with a median centre error at most ``CRITERION``
times that of COLMAP's own SIFT pipeline; the exit status is 1 when a scene is not ``ok``. Scenes come from
``--root``, default ``posed/strecha`` of ``--data``; the ALIKE-N fallback from ``--shared-weights``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.resources
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from local_service import local_service  # noqa: E402
from shared_paths import add_path_flags  # noqa: E402

from glfeat.data import alike_n_checkpoint  # noqa: E402
from glfeat.evaluation.pose import find_scenes, load_scene  # noqa: E402
from glfeat_client import ExtractOptions, GLFeatClient, MatchOptions, sfm  # noqa: E402

CRITERION = 1.2
METHODS = {
    "glfeat": "GLFeat (service)",
    "sift": "COLMAP SIFT",
    "sift_refined": "COLMAP SIFT + principal point",
}


# ------------------------------------------------------------------------------------------------------ server
def default_weights(shared_weights: Path) -> str:
    """The shipped default weights when this build has them, else the ALIKE-N checkpoint of ``shared_weights``."""
    shipped = importlib.resources.files("glfeat") / "weights" / "glfeat.pth"
    if shipped.is_file():
        return "default"
    alike = alike_n_checkpoint(shared_weights)
    if alike.is_file():
        return str(alike)
    raise SystemExit("no weights: the default ones are not shipped and no ALIKE-N checkpoint; pass --weights or --url")


def local_server(weights: str, threads: int | None):
    """``python -m glfeat_service`` on a free loopback port (:func:`local_service.local_service`), until the block
    ends; its own thread defaults unless ``threads`` is given."""
    env = {"GLFEAT_WEIGHTS": weights, **({"GLFEAT_TORCH_THREADS": str(threads)} if threads else {})}
    return local_service("--log-level", "warning", env=env)


# ------------------------------------------------------------------------------------------------------ metrics
def robust_alignment(centres: dict, reference: dict, rounds: int = 5, far: float = 0.05):
    """The similarity fitted again without the cameras that are far off (error above 3x the median and above
    ``far`` x the diameter of the reference centres): one misplaced image pulls a least-squares alignment, and with
    it every other error. Returns (errors, transform, misplaced names)."""
    keep = sorted(set(centres) & set(reference))
    ref = np.array([reference[n] for n in keep])
    diameter = float(np.linalg.norm(ref.max(0) - ref.min(0)))
    for _ in range(rounds):
        _, transform = sfm.centre_errors({n: centres[n] for n in keep}, reference)
        s, rot, t = transform
        errors = {n: float(np.linalg.norm(s * rot @ centres[n] + t - reference[n])) for n in centres}
        limit = max(3.0 * np.median([errors[n] for n in keep]), far * diameter)
        inliers = sorted(n for n in centres if errors[n] <= limit)
        if inliers == keep or len(inliers) < 3:
            break
        keep = inliers
    return errors, transform, sorted(set(centres) - set(keep))


def evaluate(rec, gt: dict) -> dict:
    if rec is None:
        return {"registered": 0}
    stats = sfm.model_stats(rec)
    centres = sfm.model_centres(rec)
    if len(centres) >= 3:
        reference = {n: c.C for n, c in gt.items()}
        errors, _ = sfm.centre_errors(centres, reference)
        stats["median_centre_error"] = float(np.median(list(errors.values())))
        robust, _, outliers = robust_alignment(centres, reference)
        stats["median_centre_error_robust"] = float(np.median(list(robust.values())))
        stats["misplaced"] = outliers
    return stats


def sift_pipeline(images: Path, work: Path, threads: int, seeds: int) -> list[tuple[object, float]]:
    """COLMAP's own pipeline with its defaults (SIFT, exhaustive matching with verification, incremental mapping),
    once per seed ``0 .. seeds - 1`` of the verification's RANSAC and of the mapping, on one extraction: ``(model,
    wall s)`` per seed, the wall of each being the extraction's plus its own matching and mapping."""
    start = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    extracted = work / "extracted.db"
    pycolmap.extract_features(
        extracted, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
        extraction_options=extraction, device=pycolmap.Device.cpu,
    )  # fmt: skip
    extract_s = time.perf_counter() - start
    runs = []
    for seed in range(seeds):
        start = time.perf_counter()
        db = work / f"seed{seed}" / "database.db"
        db.parent.mkdir(parents=True)
        shutil.copy(extracted, db)
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = threads
        verification = pycolmap.TwoViewGeometryOptions()
        verification.ransac.random_seed = seed
        pycolmap.match_exhaustive(db, matching_options=matching, verification_options=verification,
                                  device=pycolmap.Device.cpu)  # fmt: skip
        rec = sfm.reconstruct(db, images, db.parent / "sparse", num_threads=threads, seed=seed,
                              refine_principal_point=False)  # fmt: skip
        runs.append((rec, extract_s + time.perf_counter() - start))
    return runs


def over_seeds(evaluations: list[dict], wall_s: float) -> dict:
    """One pipeline's figures over its seeds: those of the seed with the median centre error (the lower middle one
    for an even count), every seed's centre error and registered count, the fewest registered, and ``wall_s``."""
    errors = [e.get("median_centre_error", np.inf) for e in evaluations]
    middle = int(np.argsort(errors, kind="stable")[(len(errors) - 1) // 2])
    return {
        **evaluations[middle],
        "median_seed": middle,
        "centre_error_by_seed": errors,
        "registered_by_seed": [e["registered"] for e in evaluations],
        "registered": min(e["registered"] for e in evaluations),
        "wall_s": wall_s,
    }


def rotation_error_deg(cam_from_world, align_rot: np.ndarray, gt_r: np.ndarray) -> float:
    """Angle between the estimated camera-from-world rotation, in the ground-truth frame, and the truth (R^T)."""
    r = np.asarray(cam_from_world.rotation.matrix()) @ align_rot.T
    return float(np.degrees(np.arccos(np.clip((np.trace(r @ gt_r) - 1) / 2, -1, 1))))


# --------------------------------------------------------------------------------------------------------- main
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, help="folder of scenes (default: DATA/posed/strecha)")
    parser.add_argument("--scenes", nargs="*", help="scene names (default: all)")
    parser.add_argument("--url", action="append", help="use these servers instead of starting one")
    parser.add_argument("--weights", help="weights of the local server (default: shipped, else ALIKE-N)")
    parser.add_argument("--max-keypoints", type=int, help="per image (default: run_sfm's SFM_MAX_KEYPOINTS)")
    parser.add_argument("--resize", type=int, help="network long edge (default: the images as they are)")
    parser.add_argument("--ratio", type=float, default=sfm.SFM_RATIO, help="ratio test of the GLFeat matcher")
    parser.add_argument("--min-similarity", type=float, help="GLFeat matches below it are dropped")
    parser.add_argument("--seeds", type=int, default=3, help="runs of verification and mapping per pipeline")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="COLMAP threads")
    parser.add_argument("--server-threads", type=int, help="torch threads of the local server (default: its own)")
    parser.add_argument("--matcher", choices=("service", "local"), help="GLFeat's matcher (default: run_sfm's)")
    parser.add_argument("--work", type=Path, help="keep the outputs here (default: a temporary folder)")
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--no-localize", dest="localize", action="store_false")
    parser.add_argument(
        "--no-refine-principal-point",
        dest="refine_principal_point",
        action="store_false",
        help="GLFeat's pipeline without its final bundle adjustment of the principal point",
    )
    add_path_flags(parser)
    args = parser.parse_args(argv)
    pycolmap.logging.minloglevel = pycolmap.logging.WARNING

    root = args.root or args.data / "posed" / "strecha"
    scenes = find_scenes(root, args.scenes)
    work = args.work or Path(tempfile.mkdtemp(prefix="glfeat-bench-sfm-"))
    work.mkdir(parents=True, exist_ok=True)
    options = ExtractOptions(max_keypoints=args.max_keypoints, resize=args.resize)
    match_options = MatchOptions(ratio=args.ratio, min_similarity=args.min_similarity)

    with contextlib.ExitStack() as stack:
        urls = args.url
        if not urls:
            weights = args.weights or default_weights(args.shared_weights)
            urls = [stack.enter_context(local_server(weights, args.server_threads)).url]
        client = stack.enter_context(GLFeatClient(urls, timeout=300))
        info = client.info()
        header = {
            "weights": info["model"]["weights"],
            "device": info["device"],
            "options": {
                "max_keypoints": args.max_keypoints,
                "resize": args.resize,
                "ratio": args.ratio,
                "min_similarity": args.min_similarity,
            },
            "threads": args.threads,
            "seeds": args.seeds,
            "refine_principal_point": args.refine_principal_point,
            "pycolmap": pycolmap.__version__,
        }
        print(json.dumps(header))
        rows = []
        for scene in scenes:
            gt = {name: cam for name, _, cam in load_scene(scene)}
            images = scene / "images"
            out = work / scene.name
            shutil.rmtree(out, ignore_errors=True)
            matcher = {"matcher": args.matcher} if args.matcher else {}
            glfeat_runs = []
            for seed in range(args.seeds):  # the later seeds reuse the first one's features and matches
                glfeat_runs.append(sfm.run_sfm(
                    client, images, out / "glfeat", options=options, match_options=match_options,
                    camera_mode="single", num_threads=args.threads, progress=False, seed=seed,
                    refine_principal_point=args.refine_principal_point, **matcher,
                ))  # fmt: skip
            (out / "sift").mkdir(parents=True)
            sift_runs = sift_pipeline(images, out / "sift", args.threads, args.seeds)
            first = glfeat_runs[0].timings
            row = {
                "scene": scene.name,
                "images": len(gt),
                "glfeat": {
                    **over_seeds([evaluate(g.reconstruction, gt) for g in glfeat_runs], first["total"]),
                    "steps_s": first,
                },
                "sift": over_seeds([evaluate(rec, gt) for rec, _ in sift_runs], sift_runs[0][1]),
                "sift_refined": over_seeds(
                    [evaluate(sfm.refine_principal_points(rec) if rec else None, gt) for rec, _ in sift_runs],
                    sift_runs[0][1],
                ),
            }
            if args.localize:
                row["localization"] = localize_held_out(client, scene, gt, out / "held_out", options, match_options,
                                                        args.threads)  # fmt: skip
            gl, si = row["glfeat"], row["sift"]
            row["ok"] = bool(
                gl["registered"] == len(gt) == si["registered"]
                and gl.get("median_centre_error", np.inf) <= CRITERION * si.get("median_centre_error", 0.0)
            )
            rows.append(row)
            print(json.dumps(row), flush=True)
    print_table(header, rows)
    if args.json:
        args.json.write_text(json.dumps({"header": header, "scenes": rows}, indent=2))
    return 0 if all(r["ok"] for r in rows) else 1


def localize_held_out(client, scene: Path, gt: dict, out: Path, options, match_options, threads: int) -> dict:
    names = sorted(gt)
    held = names[len(names) // 2]
    refs = [n for n in names if n != held]
    result = sfm.run_sfm(
        client, scene / "images", out, names=refs, options=options, match_options=match_options,
        camera_mode="single", num_threads=threads, progress=False,
    )  # fmt: skip
    if result.reconstruction is None:
        return {"image": held, "success": False, "reason": "no reference model"}
    loc = sfm.localize(scene / "images" / held, result.reconstruction, result.features, client=client)
    entry = {"image": held, "success": loc.success, "inliers": loc.num_inliers,
             "correspondences": loc.num_correspondences, "references_registered": len(result.registered)}  # fmt: skip
    if loc.success:
        centres = sfm.model_centres(result.reconstruction)
        _, (s, rot, t), _ = robust_alignment(centres, {n: gt[n].C for n in centres})
        entry["centre_error"] = float(np.linalg.norm(s * rot @ loc.centre + t - gt[held].C))
        entry["rotation_error_deg"] = rotation_error_deg(loc.cam_from_world, rot, gt[held].R)
    return entry


def print_table(header: dict, rows: list[dict]) -> None:
    print(f"\nweights {header['weights']} on {header['device']}, {header['options']}, {header['threads']} threads, "
          f"pycolmap {header['pycolmap']}\n")  # fmt: skip
    print("| scene | method | registered | mean track length | mean reproj. error (px) | median centre error | "
          "by seed | robust: median / misplaced | wall (s) | ok |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        for method in ("glfeat", "sift", "sift_refined"):
            m = r[method]
            err = m.get("median_centre_error")
            print(
                f"| {r['scene']} | {METHODS[method]} | "
                f"{m['registered']}/{r['images']} | {m.get('mean_track_length', float('nan')):.2f} | "
                f"{m.get('mean_reprojection_error', float('nan')):.3f} | "
                f"{'-' if err is None else f'{err:.4f}'} | "
                f"{' '.join(f'{e:.4f}' for e in m.get('centre_error_by_seed', []))} | "
                f"{m.get('median_centre_error_robust', float('nan')):.4f} / {len(m.get('misplaced', []))} | "
                f"{m['wall_s']:.1f} | "
                f"{('yes' if r['ok'] else 'NO') if method == 'glfeat' else ''} |"
            )
    if any("localization" in r for r in rows):
        print("\n| scene | held-out image | localized | inliers | centre error | rotation error (deg) |")
        print("|---|---|---|---|---|---|")
        for r in rows:
            loc = r.get("localization")
            if loc is None:
                continue
            ce, re = loc.get("centre_error"), loc.get("rotation_error_deg")
            print(
                f"| {r['scene']} | {loc['image']} | {'yes' if loc['success'] else 'no'} | {loc.get('inliers', 0)} | "
                f"{'-' if ce is None else f'{ce:.4f}'} | {'-' if re is None else f'{re:.3f}'} |"
            )


if __name__ == "__main__":
    sys.exit(main())
