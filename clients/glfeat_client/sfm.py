"""Structure from motion and localization with COLMAP (pycolmap, the extra ``glfeat-client[sfm]``).

:func:`run_sfm` is the whole pipeline, each step resumable or cheap to redo::

    images --(service /extract)--> features.h5 --(pairs)--> pairs.txt --(service /match or local)--> matches.h5
           --> database.db (cameras, rigs, frames, images, keypoints +0.5, matches)
           --(pycolmap geometric verification, incremental mapping)--> sparse/0 (a COLMAP model)

:func:`localize` extracts a query image, matches it against the registered images' features, lifts the matches to
the model's 3D points and estimates the absolute pose with pycolmap (LO-RANSAC + refinement).

COLMAP puts pixel centres at half-integers, so keypoints get +0.5 on their way into the database and -0.5 on the way
out; everything else in this package has pixel centres at integer coordinates. The database follows COLMAP's
schema (``pair_id = 2147483647 * min(id) + max(id)``), written through ``pycolmap.Database`` so it stays in step
with the installed COLMAP.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from . import hloc, wire
from .images import exif_focal_px, exif_make_model
from .options import ExtractOptions, MatchOptions

log = logging.getLogger("glfeat_client")

CAMERA_MODES = ("auto", "single", "per_image")
#: COLMAP's focal length guess without EXIF: 1.2 times the long side.
DEFAULT_FOCAL_FACTOR = 1.2
#: Lowe's ratio (both directions) of the matcher when the caller sets none: mutual nearest neighbours alone let
#: matches on repeated structure through, which can register an image in the wrong place. ``ratio=1.0`` disables it.
SFM_RATIO = 0.95
#: Keypoints per image when the caller sets neither ``max_keypoints`` nor a preset: every pair is matched, at a cost
#: that grows with the square of the count, and 4096 keep the cameras as close to the truth as 5000 on the Strecha
#: scenes (docs/benchmarks.md).
SFM_MAX_KEYPOINTS = 4096
#: The fewest registered images each camera of a model needs before the final bundle adjustment refines its
#: principal point (fewer views leave it poorly constrained).
PRINCIPAL_POINT_MIN_IMAGES = 8
#: How far a refined principal point may move from the image centre, as a fraction of the image's width (x) and
#: height (y); a refinement that moves one farther is not kept.
PRINCIPAL_POINT_MAX_SHIFT = 0.05


def _pycolmap():
    try:
        import pycolmap
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("SfM and localization need pycolmap: pip install 'glfeat-client[sfm]'") from err
    return pycolmap


# ---------------------------------------------------------------------------------------------------- cameras
def make_camera(
    width: int,
    height: int,
    model: str = "SIMPLE_RADIAL",
    focal: float | None = None,
    params: Sequence[float] | None = None,
):
    """A ``pycolmap.Camera``: the given ``params``, else ``focal`` (a prior, e.g. from EXIF) or COLMAP's guess
    ``1.2 * max(width, height)``, principal point at the image centre, zero distortion.

    Raises:
        ValueError: an unknown model, or params of the wrong count for it (the message says the parameter list).
    """
    pycolmap = _pycolmap()
    try:
        cam = pycolmap.Camera.create_from_model_name(0, model, 1.0, int(width), int(height))
    except Exception as err:
        raise ValueError(f"unknown COLMAP camera model {model!r} ({err})") from None
    if params is not None:
        values = [float(p) for p in params]
        if len(values) != len(cam.params):
            raise ValueError(
                f"camera model {model} takes {len(cam.params)} parameters ({cam.params_info}), got {values}"
            )
        cam.params = values
        cam.has_prior_focal_length = True
        return cam
    f = float(focal) if focal else DEFAULT_FOCAL_FACTOR * max(width, height)
    values = np.zeros(len(cam.params))
    for i in cam.focal_length_idxs():
        values[i] = f
    px, py = cam.principal_point_idxs()
    values[px], values[py] = width / 2.0, height / 2.0  # COLMAP's centre: pixel centres at +0.5
    cam.params = values
    cam.has_prior_focal_length = focal is not None
    return cam


def _camera_key(mode: str, name: str, size: tuple[int, int], focal: float | None, make_model: str | None):
    if mode == "single":
        return "single"
    if mode == "per_image" or focal is None:
        return name  # nothing says two images share intrinsics: COLMAP's default, a camera each
    return (size, round(focal, 2), make_model)


# --------------------------------------------------------------------------------------------------- database
def create_database(
    database: str | os.PathLike,
    features: str | os.PathLike,
    image_dir: str | os.PathLike | None = None,
    names: Sequence[str] | None = None,
    *,
    camera_model: str = "SIMPLE_RADIAL",
    camera_params: Sequence[float] | None = None,
    camera_mode: str = "auto",
) -> dict[str, int]:
    """A new COLMAP database with cameras, rigs, frames, images and keypoints from an hloc ``features.h5``.

    Args:
        database: the ``.db`` file; an existing one is replaced.
        features: the ``features.h5`` (``image_size`` gives each camera's size).
        image_dir: where the images are, to read EXIF focal lengths (None: no EXIF, COLMAP's guess).
        names: the images to put in (default: every image of ``features``), in this order of ids.
        camera_model: a COLMAP model name (``SIMPLE_RADIAL``, ``PINHOLE``, ``OPENCV``, ...).
        camera_params: known parameters of that model for every camera (e.g. a calibrated rig); a prior.
        camera_mode: ``"auto"``: images whose EXIF gives the same camera, focal length and size share a camera,
            images without an EXIF focal length get one each (as COLMAP does by default); ``"single"``: one camera
            for all, which must share one size (one device, fixed zoom); ``"per_image"``.

    Returns:
        image name -> COLMAP image id.
    """
    pycolmap = _pycolmap()
    if camera_mode not in CAMERA_MODES:
        raise ValueError(f"camera_mode must be one of {CAMERA_MODES}, got {camera_mode!r}")
    database = Path(database)
    database.parent.mkdir(parents=True, exist_ok=True)
    if database.exists():
        database.unlink()
    ids: dict[str, int] = {}
    with h5py.File(features, "r") as ffile:
        names = list(names) if names is not None else hloc.list_names(features)
        cameras: dict = {}
        with pycolmap.Database.open(str(database)) as db:
            for name in names:
                f = hloc.read_features(ffile, name)
                size = (int(f.image_size[0]), int(f.image_size[1]))
                if min(size) <= 0:
                    raise ValueError(f"{name}: features.h5 has no image_size; COLMAP needs it for the camera")
                focal = make_model = None
                if image_dir is not None and camera_params is None and (Path(image_dir) / name).is_file():
                    focal = exif_focal_px(Path(image_dir) / name)
                    make_model = exif_make_model(Path(image_dir) / name)
                key = _camera_key(camera_mode, name, size, focal, make_model)
                if key not in cameras:
                    cam = make_camera(*size, model=camera_model, focal=focal, params=camera_params)
                    cam_id = db.write_camera(cam)
                    cam = db.read_camera(cam_id)
                    rig = pycolmap.Rig()
                    rig.add_ref_sensor(cam.sensor_id)
                    cameras[key] = (cam_id, db.write_rig(rig), size)
                cam_id, rig_id, cam_size = cameras[key]
                if cam_size != size:
                    raise ValueError(f"camera_mode {camera_mode!r}: {name} is {size}, the shared camera {cam_size}")
                image_id = db.write_image(pycolmap.Image(name=name, camera_id=cam_id))
                frame = pycolmap.Frame()
                frame.rig_id = rig_id
                frame.add_data_id(db.read_image(image_id).data_id)
                db.write_frame(frame)
                db.write_keypoints(image_id, np.asarray(f.keypoints, np.float32) + 0.5)  # COLMAP's pixel centres
                ids[name] = image_id
    return ids


def import_matches(
    database: str | os.PathLike,
    image_ids: dict[str, int],
    pairs: Iterable[tuple[str, str]],
    matches: str | os.PathLike,
    min_score: float | None = None,
) -> int:
    """The matches of ``pairs`` from an hloc ``matches.h5`` into the database (raw, before verification).

    Returns:
        The number of image pairs written.
    """
    pycolmap = _pycolmap()
    done: set[tuple[int, int]] = set()
    with h5py.File(matches, "r") as mfile, pycolmap.Database.open(str(database)) as db:
        for a, b in pairs:
            id0, id1 = image_ids[a], image_ids[b]
            key = (min(id0, id1), max(id0, id1))
            if key in done or id0 == id1:
                continue
            m, s = hloc.read_matches(mfile, a, b)
            if min_score is not None:
                m = m[s >= min_score]
            db.write_matches(id0, id1, np.ascontiguousarray(m, np.uint32))
            done.add(key)
    return len(done)


def verify_matches(
    database: str | os.PathLike, max_error: float = 4.0, min_inliers: int = 15, num_threads: int = -1, seed: int = 0
):
    """COLMAP's geometric verification of every matched pair (E/F/H models, RANSAC ``max_error`` in pixels, RANSAC
    seeded with ``seed``)."""
    pycolmap = _pycolmap()
    tvg = pycolmap.TwoViewGeometryOptions()
    tvg.ransac.max_error = float(max_error)
    tvg.min_num_inliers = int(min_inliers)
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = num_threads
    tvg.ransac.random_seed = int(seed)
    pycolmap.geometric_verification(str(database), verifier_options=verifier, two_view_geometry_options=tvg)


def reconstruct(
    database: str | os.PathLike,
    image_dir: str | os.PathLike,
    output: str | os.PathLike,
    *,
    num_threads: int = -1,
    seed: int | None = 0,
    options: dict | None = None,
    refine_principal_point: bool = True,
):
    """COLMAP's incremental mapping; the largest model is written to ``output`` (``cameras.bin``, ...).

    Args:
        options: overrides of ``pycolmap.IncrementalPipelineOptions`` fields (e.g. ``{"min_num_matches": 30}``).
        refine_principal_point: end with :func:`refine_principal_points` (it changes the model only where the
            cameras are shared by enough images and the refined principal points are plausible).

    Returns:
        The largest ``pycolmap.Reconstruction``, or None when nothing could be reconstructed.
    """
    pycolmap = _pycolmap()
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = num_threads
    if seed is not None:
        opts.random_seed = seed
    for k, v in (options or {}).items():
        if not hasattr(opts, k):
            raise ValueError(f"IncrementalPipelineOptions has no field {k!r}")
        setattr(opts, k, v)
    output = Path(output)
    work = output.parent / (output.name + ".models")
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    models = pycolmap.incremental_mapping(str(database), str(image_dir), str(work), opts)
    if not models:
        shutil.rmtree(work, ignore_errors=True)
        return None
    best = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
    if refine_principal_point:
        best = refine_principal_points(best)
    if output.exists():
        shutil.rmtree(output)
    output.mkdir(parents=True)
    best.write(str(output))
    shutil.rmtree(work, ignore_errors=True)
    return best


# ------------------------------------------------------------------------------------------------ statistics
def refine_principal_points(
    reconstruction,
    min_images: int = PRINCIPAL_POINT_MIN_IMAGES,
    max_shift: float = PRINCIPAL_POINT_MAX_SHIFT,
):
    """A final global bundle adjustment that also refines the cameras' principal points.

    COLMAP's mapper keeps each principal point at the image centre, where few lenses have it: a few pixels off
    bends the whole model. A camera shared by many registered images constrains its principal point, so this runs
    only when every camera of the model has at least ``min_images`` of them. The refined model is kept when every
    principal point stays within ``max_shift`` of the image's width and height from the centre and the mean
    reprojection error does not grow; otherwise the model is returned as it was.

    Returns:
        The refined copy of ``reconstruction``, or ``reconstruction`` itself.
    """
    pycolmap = _pycolmap()
    views = Counter(reconstruction.images[i].camera_id for i in reconstruction.reg_image_ids())
    if not views or min(views.values()) < min_images:
        return reconstruction
    refined = pycolmap.Reconstruction(reconstruction)
    refined.update_point_3d_errors()  # the errors stored with the points may be stale
    before = refined.compute_mean_reprojection_error()
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_principal_point = True
    options.print_summary = False
    pycolmap.bundle_adjustment(refined, options)
    for camera_id in views:
        cam = refined.cameras[camera_id]
        dx, dy = cam.principal_point_x - cam.width / 2, cam.principal_point_y - cam.height / 2
        if not (abs(dx) <= max_shift * cam.width and abs(dy) <= max_shift * cam.height):
            log.warning("camera %d: refined principal point (%.1f, %.1f) is too far off centre; not kept",
                        camera_id, cam.principal_point_x, cam.principal_point_y)  # fmt: skip
            return reconstruction
    refined.update_point_3d_errors()
    if not refined.compute_mean_reprojection_error() <= before:
        return reconstruction
    return refined


def model_stats(reconstruction) -> dict[str, float]:
    """Registered images, 3D points, mean track length and mean reprojection error (pixels) of a model."""
    return {
        "registered": int(reconstruction.num_reg_images()),
        "points3D": int(reconstruction.num_points3D()),
        "mean_track_length": float(reconstruction.compute_mean_track_length()),
        "mean_reprojection_error": float(reconstruction.compute_mean_reprojection_error()),
    }


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity ``dst ~ s R src + t`` minimising squared distances (Umeyama 1991).

    Args:
        src, dst: (N, 3) corresponding points, N >= 3 and not collinear.

    Returns:
        ``(s, R (3, 3), t (3,))``.
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"need two (N, 3) arrays with N >= 3, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1
    rot = u @ sign @ vt
    var = (xs**2).sum() / len(src)
    if var <= 0:
        raise ValueError("the source points coincide")
    scale = float(np.trace(np.diag(d) @ sign) / var)
    return scale, rot, mu_d - scale * rot @ mu_s


def centre_errors(centres: dict[str, np.ndarray], reference: dict[str, np.ndarray]):
    """Camera-centre errors after the similarity alignment of ``centres`` to ``reference`` (common names).

    Returns:
        ``(errors, transform)``: name -> distance in the reference's units, and ``(s, R, t)`` mapping the
        estimated frame into the reference frame (apply it to other estimated points, e.g. localized cameras).
    """
    common = sorted(set(centres) & set(reference))
    if len(common) < 3:
        raise ValueError(f"need at least 3 common cameras to align, got {len(common)}")
    src = np.array([centres[n] for n in common])
    dst = np.array([reference[n] for n in common])
    s, rot, t = umeyama(src, dst)
    aligned = (s * (rot @ src.T)).T + t
    return {n: float(e) for n, e in zip(common, np.linalg.norm(aligned - dst, axis=1), strict=True)}, (s, rot, t)


def model_centres(reconstruction) -> dict[str, np.ndarray]:
    """Image name -> camera centre (world frame) of every registered image."""
    return {
        img.name: np.asarray(img.projection_center(), np.float64)
        for img in reconstruction.images.values()
        if img.has_pose
    }


# --------------------------------------------------------------------------------------------------- pipeline
@dataclass
class SfMResult:
    """What :func:`run_sfm` made.

    Attributes:
        reconstruction: the largest ``pycolmap.Reconstruction`` (None when mapping failed).
        images: the image names asked for.
        out: the output folder, holding ``features.h5``, ``pairs.txt``, ``matches.h5``, ``database.db`` and
            ``sparse/0`` (the COLMAP model).
        timings: seconds per step (``extract``, ``match``, ``database``, ``verify``, ``map``, ``total``).
        failed: images the service rejected (name -> reason).
    """

    reconstruction: object
    images: list[str]
    out: Path
    timings: dict[str, float] = field(default_factory=dict)
    failed: dict[str, str] = field(default_factory=dict)

    @property
    def features(self) -> Path:
        return self.out / "features.h5"

    @property
    def matches(self) -> Path:
        return self.out / "matches.h5"

    @property
    def model(self) -> Path:
        return self.out / "sparse" / "0"

    @property
    def registered(self) -> list[str]:
        if self.reconstruction is None:
            return []
        return sorted(img.name for img in self.reconstruction.images.values() if img.has_pose)

    def stats(self) -> dict[str, float]:
        base = {"images": len(self.images)}
        if self.reconstruction is None:
            return {**base, "registered": 0}
        return {**base, **model_stats(self.reconstruction)}


def make_pairs(names: Sequence[str], pairs="exhaustive") -> list[tuple[str, str]]:
    """``"exhaustive"``, ``"sequential"`` (window 10), ``"sequential:N"``, a pairs file, or a list of pairs."""
    if isinstance(pairs, str) and pairs == "exhaustive":
        return hloc.pairs_exhaustive(names)
    if isinstance(pairs, str) and pairs.startswith("sequential"):
        _, _, window = pairs.partition(":")
        try:
            return hloc.pairs_sequential(names, int(window) if window else 10)
        except ValueError:
            raise ValueError(f"pairs {pairs!r}: use sequential or sequential:N with an int N >= 1") from None
    if isinstance(pairs, str | os.PathLike):
        if not Path(pairs).is_file():
            raise ValueError(f"pairs must be 'exhaustive', 'sequential[:N]' or a pairs file; {pairs!r} is none")
        return hloc.pairs_from_list(pairs, names)
    return hloc.pairs_from_list(pairs, names)


def _sfm_extract_options(options: ExtractOptions | None) -> ExtractOptions:
    options = options or ExtractOptions()
    if options.max_keypoints is not None or options.preset is not None:
        return options
    return options.replace(max_keypoints=SFM_MAX_KEYPOINTS)


def _sfm_match_options(options: MatchOptions | None) -> MatchOptions:
    options = options or MatchOptions()
    return options if options.ratio is not None else options.replace(ratio=SFM_RATIO)


def run_sfm(
    client,
    images: str | os.PathLike,
    out: str | os.PathLike,
    *,
    options: ExtractOptions | None = None,
    match_options: MatchOptions | None = None,
    names: Sequence[str] | None = None,
    pairs="exhaustive",
    matcher: str = "service",
    camera_model: str = "SIMPLE_RADIAL",
    camera_params: Sequence[float] | None = None,
    camera_mode: str = "auto",
    verify_max_error: float = 4.0,
    mapper_options: dict | None = None,
    num_threads: int = -1,
    concurrency: int | None = None,
    progress: bool = True,
    seed: int = 0,
    refine_principal_point: bool = True,
) -> SfMResult:
    """Images -> COLMAP model, with features from the service.

    Args:
        client: a :class:`~glfeat_client.GLFeatClient`.
        images: the image folder (names are paths relative to it).
        out: the output folder (see :class:`SfMResult`); features and matches already there are reused.
        options: extraction options (e.g. ``max_keypoints``, ``resize``); without ``max_keypoints`` or a preset,
            :data:`SFM_MAX_KEYPOINTS`.
        match_options: ratio / min_similarity of the matcher (COLMAP verifies the geometry); the ratio defaults to
            :data:`SFM_RATIO`.
        names: a subset of the images (default: all under ``images``).
        pairs: see :func:`make_pairs`.
        matcher: ``"service"`` (``/match`` on the stored features) or ``"local"`` (numpy mutual NN here).
        camera_model, camera_params, camera_mode: see :func:`create_database`.
        verify_max_error: RANSAC threshold of the verification, pixels.
        mapper_options: overrides of ``pycolmap.IncrementalPipelineOptions``.
        num_threads: COLMAP's threads (-1: all cores).
        concurrency: requests in flight (default from the servers' ``/info``).
        progress: progress bars.
        seed: the random seed of the verification's RANSAC and of the mapping (the same seed, the same model).
        refine_principal_point: end with :func:`refine_principal_points` (cameras shared by at least
            :data:`PRINCIPAL_POINT_MIN_IMAGES` registered images).
    """
    if matcher not in ("service", "local"):
        raise ValueError(f"matcher must be 'service' or 'local', got {matcher!r}")
    options = _sfm_extract_options(options)
    match_options = _sfm_match_options(match_options)
    images, out = Path(images), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    start = t = time.perf_counter()

    source = {n: images / n for n in names} if names is not None else images
    report = client.extract_many(
        source, out / "features.h5", options, concurrency=concurrency, progress=progress, on_error="skip"
    )
    timings["extract"] = time.perf_counter() - t
    have = set(hloc.list_names(out / "features.h5"))
    wanted = list(names) if names is not None else sorted(have)
    usable = [n for n in wanted if n in have]
    if len(usable) < 2:
        raise ValueError(f"fewer than two images have features; failed: {report.failed}")

    t = time.perf_counter()
    pair_list = make_pairs(usable, pairs)
    hloc.write_pairs(out / "pairs.txt", pair_list)
    hloc.match_pairs(
        out / "features.h5",
        pair_list,
        out / "matches.h5",
        client=client if matcher == "service" else None,
        options=match_options,
        concurrency=concurrency or 8,
        progress=progress,
    )
    timings["match"] = time.perf_counter() - t

    t = time.perf_counter()
    db = out / "database.db"
    ids = create_database(
        db, out / "features.h5", images, usable,
        camera_model=camera_model, camera_params=camera_params, camera_mode=camera_mode,
    )  # fmt: skip
    import_matches(db, ids, pair_list, out / "matches.h5")
    timings["database"] = time.perf_counter() - t

    t = time.perf_counter()
    verify_matches(db, max_error=verify_max_error, num_threads=num_threads, seed=seed)
    timings["verify"] = time.perf_counter() - t

    t = time.perf_counter()
    rec = reconstruct(
        db, images, out / "sparse" / "0", num_threads=num_threads, seed=seed, options=mapper_options,
        refine_principal_point=refine_principal_point,
    )  # fmt: skip
    timings["map"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - start
    return SfMResult(rec, usable, out, timings, dict(report.failed))


# ------------------------------------------------------------------------------------------------ localization
@dataclass
class Localization:
    """The absolute pose of a query image.

    Attributes:
        name: the query's name.
        success: a pose was found.
        cam_from_world: ``pycolmap.Rigid3d`` (world -> camera), or None.
        camera: the ``pycolmap.Camera`` used (with its refined focal length when it was estimated).
        num_inliers: 2D-3D correspondences consistent with the pose.
        num_correspondences: 2D-3D correspondences tried.
        num_matches: 2D-2D matches with the reference images.
        references: the reference images matched.
    """

    name: str
    success: bool
    cam_from_world: object = None
    camera: object = None
    num_inliers: int = 0
    num_correspondences: int = 0
    num_matches: int = 0
    references: list[str] = field(default_factory=list)

    @property
    def centre(self) -> np.ndarray | None:
        """The camera centre in world coordinates, (3,)."""
        if self.cam_from_world is None:
            return None
        rot = np.asarray(self.cam_from_world.rotation.matrix())
        return -rot.T @ np.asarray(self.cam_from_world.translation)


def _query_camera(reconstruction, size: tuple[int, int], camera, exif_focal: float | None):
    """The camera to localize with and whether its focal length should be estimated."""
    if camera is not None:
        return camera, False
    cams = list(reconstruction.cameras.values())
    if len(cams) == 1 and (cams[0].width, cams[0].height) == tuple(size):
        return cams[0], False  # the same camera as the model's (e.g. a held-out image of the same capture)
    return make_camera(*size, focal=exif_focal), exif_focal is None


def localize(
    query,
    reconstruction,
    features: str | os.PathLike,
    *,
    client=None,
    name: str | None = None,
    options: ExtractOptions | None = None,
    match_options: MatchOptions | None = None,
    references: Sequence[str] | None = None,
    matcher: str | None = None,
    camera=None,
    max_error: float = 12.0,
    min_inliers: int = 12,
) -> Localization:
    """Localize a query image in a COLMAP model whose images' features are in ``features``.

    Args:
        query: an image (path, bytes, array) — extracted with ``client`` and the options ``features`` was written
            with — or :class:`~glfeat_contract.wire.ExtractResult` features.
        reconstruction: a ``pycolmap.Reconstruction`` or the folder of one.
        features: the reference ``features.h5`` (keypoint i of an image is its COLMAP point2D i).
        client: a :class:`~glfeat_client.GLFeatClient` to extract (and match) with.
        name: the query's name for the result.
        options: extraction options (default: those recorded in ``features``).
        match_options: ratio / min_similarity; the ratio defaults to :data:`SFM_RATIO`.
        references: registered images to match against (default: all).
        matcher: ``"service"`` (``/match``) or ``"local"`` (numpy); default: the service when ``client`` is given.
        camera: a ``pycolmap.Camera`` for the query; default: the model's camera when it has exactly one of the
            query's size, else one from EXIF (focal estimated when EXIF says nothing).
        max_error: RANSAC reprojection threshold in pixels.
        min_inliers: fewer inliers count as a failure.
    """
    pycolmap = _pycolmap()
    if not hasattr(reconstruction, "images"):
        reconstruction = pycolmap.Reconstruction(str(reconstruction))
    match_options = _sfm_match_options(match_options)
    matcher = matcher or ("service" if client is not None else "local")
    if matcher not in ("service", "local") or (matcher == "service" and client is None):
        raise ValueError(f"matcher must be 'local', or 'service' with a client; got {matcher!r}")
    exif_focal = None
    if isinstance(query, wire.ExtractResult):
        q = query
        name = name or "query"
    else:
        if client is None:
            raise ValueError("give client= to extract the query image, or pass its features")
        opts = options or hloc.read_options(features) or ExtractOptions()
        q = client.extract(query, opts)
        if isinstance(query, str | os.PathLike):
            name = name or Path(query).name
            exif_focal = exif_focal_px(query)
        name = name or "query"
    registered = {img.name: img for img in reconstruction.images.values() if img.has_pose}
    refs = [r for r in (references or sorted(registered)) if r in registered]

    pairs2d3d: dict[tuple[int, int], None] = {}
    num_matches = 0
    with h5py.File(features, "r") as ffile:
        for ref in refs:
            f = hloc.read_features(ffile, ref)
            if matcher == "service":
                m = np.asarray(client.match(q, f, match_options).matches).reshape(-1, 2)
            else:
                m, _ = hloc.mutual_nn(q.descriptors, f.descriptors, match_options.ratio, match_options.min_similarity)
            num_matches += len(m)
            image = registered[ref]
            point_ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D], np.int64)
            if len(point_ids) != len(f.keypoints):
                raise ValueError(f"{ref}: the model has {len(point_ids)} keypoints, features.h5 {len(f.keypoints)}")
            for i, j in m:
                if point_ids[j] >= 0:
                    pairs2d3d[(int(i), int(point_ids[j]))] = None
    if not pairs2d3d:
        return Localization(name, False, num_matches=num_matches, references=refs)
    idx = np.array([k[0] for k in pairs2d3d], np.int64)
    points2d = np.asarray(q.keypoints, np.float64)[idx] + 0.5  # COLMAP's pixel centres
    points3d = np.array([reconstruction.points3D[k[1]].xyz for k in pairs2d3d], np.float64)

    cam, estimate_focal = _query_camera(reconstruction, q.image_size, camera, exif_focal)
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = float(max_error)
    est.ransac.random_seed = 0
    est.estimate_focal_length = estimate_focal
    ref_opts = pycolmap.AbsolutePoseRefinementOptions()
    ref_opts.refine_focal_length = estimate_focal
    answer = pycolmap.estimate_and_refine_absolute_pose(points2d, points3d, cam, est, ref_opts)
    n_corr = len(points2d)
    if not answer or int(answer["num_inliers"]) < min_inliers:
        inliers = int(answer["num_inliers"]) if answer else 0
        return Localization(name, False, None, cam, inliers, n_corr, num_matches, refs)
    return Localization(
        name, True, answer["cam_from_world"], cam, int(answer["num_inliers"]), n_corr, num_matches, refs
    )
