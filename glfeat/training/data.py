"""Training data: synthetic homography triplets from plain photos, and co-visible triplets of posed scenes.

Both yield a :class:`Triplet`: ``V`` views of equal size as a float tensor in [0, 1] and, for every ordered pair of
views ``(a, b)``, a 3x3 matrix that annotates matches between them:

* ``kind == "homography"``: ``H_ab`` maps pixel coordinates of view a to view b (pixel centres at integers).
* ``kind == "epipolar"``: the fundamental matrix ``F_ab`` with ``x_b^T F_ab x_a = 0`` for true correspondences.

Posed scenes use the Strecha ``.camera`` layout (see the ``README`` of ``posed/strecha`` in the data): K (3 lines),
distortion (1 line), R camera-to-world (3 lines), the camera centre C (1 line), ``w h``; a world point X projects as
``x ~ K R^T (X - C)``.

Randomness comes only from the ``numpy.random.Generator`` passed to ``sample``, so a run is reproducible from its
seed and step.
"""

from __future__ import annotations

import hashlib
import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from .config import HomographyConfig, PhotometricConfig, PosedConfig
from .rewards import fundamental_from_cameras

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".ppm", ".bmp", ".tif", ".tiff")


@dataclass
class Triplet:
    """Views of one scene and the geometry relating them.

    Attributes:
        images: (V, 3, H, W) float32 RGB in [0, 1].
        kind: ``"homography"`` or ``"epipolar"``.
        geometry: (V, V, 3, 3) float64; ``geometry[a, b]`` is H_ab or F_ab (see the module docstring).
        sources: where each view came from (for logs).
    """

    images: torch.Tensor
    kind: str
    geometry: torch.Tensor
    sources: tuple[str, ...]

    @property
    def num_views(self) -> int:
        return int(self.images.shape[0])


# ---------------------------------------------------------------------------------------------------- images
def list_images(root: Path, dirs: tuple[str, ...] | list[str], exclude: tuple[str, ...] | list[str] = ()) -> list[str]:
    """Image files under ``root / d`` for each d (recursively), minus those under any ``exclude`` folder.

    Returns:
        sorted paths relative to ``root`` (POSIX style).

    Raises:
        ValueError: a folder is missing.
    """
    root = Path(root)
    found: set[str] = set()
    excluded = [Path(e).as_posix().rstrip("/") + "/" for e in exclude]
    for d in dirs:
        folder = root / d
        if not folder.is_dir():
            raise ValueError(f"photo folder {folder} does not exist (data root {root})")
        for p in folder.rglob("*"):
            if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES:
                rel = p.relative_to(root).as_posix()
                if not any(rel.startswith(e) for e in excluded):
                    found.add(rel)
    return sorted(found)


def load_rgb(path: str | Path) -> np.ndarray:
    """An image file as H x W x 3 uint8 RGB (grayscale files are replicated)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read image {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def to_tensor(images: list[np.ndarray]) -> torch.Tensor:
    """H x W x 3 float32 [0, 1] arrays -> (V, 3, H, W) tensor."""
    return torch.from_numpy(np.ascontiguousarray(np.stack(images).transpose(0, 3, 1, 2))).float()


def photometric(image: np.ndarray, rng: np.random.Generator, cfg: PhotometricConfig) -> np.ndarray:
    """Random photometric change of an H x W x 3 float32 image in [0, 1] (see :class:`PhotometricConfig`)."""
    img = image.astype(np.float32, copy=True)
    img *= rng.uniform(1 - cfg.channel_gain, 1 + cfg.channel_gain, size=3).astype(np.float32)
    grey = img.mean(axis=2, keepdims=True)
    sat = math.exp(rng.uniform(-math.log(cfg.saturation), math.log(cfg.saturation)))
    img = grey + (img - grey) * sat
    mean = float(img.mean())
    img = (img - mean) * rng.uniform(1 - cfg.contrast, 1 + cfg.contrast) + mean
    img += rng.uniform(-cfg.brightness, cfg.brightness)
    np.clip(img, 0.0, 1.0, out=img)
    img **= math.exp(rng.uniform(-math.log(cfg.gamma), math.log(cfg.gamma)))
    if rng.uniform() < cfg.blur_prob:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, max(cfg.blur_sigma, 0.31)))
    if cfg.noise > 0:
        img = img + rng.normal(0.0, rng.uniform(0.0, cfg.noise), size=img.shape).astype(np.float32)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


# ------------------------------------------------------------------------------------------------ homography
def view_homography(
    rng: np.random.Generator, crop: int, centre: np.ndarray, cfg: HomographyConfig, scale: float = 1.0
) -> np.ndarray:
    """A random homography mapping the pixels of a ``crop`` x ``crop`` view to a quadrilateral of the source.

    The quadrilateral is the view's square, zoomed by ``scale`` times a log-uniform factor in
    [1/cfg.scale, cfg.scale], rotated by up to ``cfg.max_rotation`` degrees, its corners moved by up to
    ``cfg.perspective * crop`` and its centre by up to 10% of the crop around ``centre`` (source pixels).
    """
    half = (crop - 1) / 2.0
    square = np.array([[0, 0], [crop - 1, 0], [crop - 1, crop - 1], [0, crop - 1]], dtype=np.float64)
    zoom = scale * math.exp(rng.uniform(-math.log(cfg.scale), math.log(cfg.scale)))
    angle = math.radians(rng.uniform(-cfg.max_rotation, cfg.max_rotation))
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    quad = (square - half) @ rot.T * zoom
    quad += rng.uniform(-cfg.perspective, cfg.perspective, size=(4, 2)) * crop
    quad += centre + rng.uniform(-0.1, 0.1, size=2) * crop
    return cv2.getPerspectiveTransform(square.astype(np.float32), quad.astype(np.float32)).astype(np.float64)


def _corners_inside(h: np.ndarray, crop: int, width: int, height: int) -> bool:
    pts = np.array([[0, 0, 1], [crop - 1, 0, 1], [crop - 1, crop - 1, 1], [0, crop - 1, 1]], dtype=np.float64)
    q = pts @ h.T
    if np.any(q[:, 2] <= 0):
        return False
    xy = q[:, :2] / q[:, 2:]
    return bool(np.all(xy >= 0) and np.all(xy[:, 0] <= width - 1) and np.all(xy[:, 1] <= height - 1))


def random_views(
    source: np.ndarray, rng: np.random.Generator, cfg: HomographyConfig, num_views: int, crop: int | None = None
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """``num_views`` warped square views of one source photo and their view->source homographies.

    The source is first resized so that its short side is ``crop * U(cfg.source_scale)``; views are redrawn up to
    ``cfg.tries`` times until all of them lie inside it (after that, the border is reflected, which keeps the
    geometry exact).

    Returns:
        float32 H x W x 3 views in [0, 1] and the homographies mapping view pixels to *resized-source* pixels.
    """
    crop = crop or cfg.crop
    h0, w0 = source.shape[:2]
    short = crop * rng.uniform(*cfg.source_scale)
    s = short / min(h0, w0)
    w, h = max(crop, round(w0 * s)), max(crop, round(h0 * s))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    src = cv2.resize(source, (w, h), interpolation=interp).astype(np.float32) / 255.0
    homs: list[np.ndarray] = []
    for _ in range(cfg.tries):
        margin = crop / 2.0
        centre = np.array(
            [
                rng.uniform(min(margin, w / 2), max(w - margin, w / 2)),
                rng.uniform(min(margin, h / 2), max(h - margin, h / 2)),
            ]
        )
        homs = [view_homography(rng, crop, centre, cfg) for _ in range(num_views)]
        if all(_corners_inside(hv, crop, w, h) for hv in homs):
            break
    views = [
        cv2.warpPerspective(
            src, hv, (crop, crop), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT_101
        )
        for hv in homs
    ]
    return views, homs


def pairwise_homographies(homs: list[np.ndarray]) -> np.ndarray:
    """(V, V, 3, 3) ``H_ab = inv(H_b) @ H_a`` from view->source homographies (maps view a to view b pixels)."""
    v = len(homs)
    out = np.empty((v, v, 3, 3), dtype=np.float64)
    inv = [np.linalg.inv(hm) for hm in homs]
    for a, b in itertools.product(range(v), range(v)):
        m = inv[b] @ homs[a]
        out[a, b] = m / m[2, 2]
    return out


class HomographyTriplets:
    """Synthetic triplets: random homographies plus independent photometric change of one photo."""

    def __init__(
        self,
        root: Path,
        paths: list[str],
        cfg: HomographyConfig,
        photo: PhotometricConfig,
        num_views: int = 3,
    ) -> None:
        if not paths:
            raise ValueError("no training photos: check data.photo_dirs and the data root")
        self.root = Path(root)
        self.paths = list(paths)
        self.cfg = cfg
        self.photo = photo
        self.num_views = num_views

    def sample(self, rng: np.random.Generator, index: int | None = None, photometric_change: bool = True) -> Triplet:
        rel = self.paths[int(rng.integers(len(self.paths))) if index is None else index]
        views, homs = random_views(load_rgb(self.root / rel), rng, self.cfg, self.num_views)
        if photometric_change:
            views = [photometric(v, rng, self.photo) for v in views]
        geometry = torch.from_numpy(pairwise_homographies(homs))
        return Triplet(to_tensor(views), "homography", geometry, (rel,) * self.num_views)


def validation_pairs(
    root: Path, paths: list[str], count: int, size: int, seed: int, cfg: HomographyConfig, photo: PhotometricConfig
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, str]]:
    """A fixed set of held-out homography pairs: (uint8 view a, uint8 view b, H_ab, source path)."""
    if count and not paths:
        raise ValueError("validation needs held-out photos: data.val_photo_dirs found none")
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(paths))
    out = []
    for i in range(count):
        rel = paths[int(order[i % len(paths)])]
        views, homs = random_views(load_rgb(Path(root) / rel), rng, cfg, 2, crop=size)
        views = [photometric(v, rng, photo) for v in views]
        u8 = [(v * 255.0 + 0.5).astype(np.uint8) for v in views]
        out.append((u8[0], u8[1], pairwise_homographies(homs)[0, 1], rel))
    return out


# --------------------------------------------------------------------------------------------------- posed
@dataclass(frozen=True)
class Camera:
    """Pinhole camera: intrinsics K, rotation R (camera to world), centre C, image size (w, h)."""

    K: np.ndarray
    R: np.ndarray
    C: np.ndarray
    size: tuple[int, int]

    def transformed(self, t: np.ndarray, size: tuple[int, int]) -> Camera:
        """The camera after an image transform ``t`` (3x3, old pixel -> new pixel) to an image of ``size``."""
        return Camera(t @ self.K, self.R, self.C, size)

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 2) pixels."""
        cam = (points - self.C) @ self.R  # R^T (X - C), row-wise
        uvw = cam @ self.K.T
        return uvw[:, :2] / uvw[:, 2:]


def read_strecha_camera(path: str | Path) -> Camera:
    """Parse a Strecha ``.camera`` file (K, distortion, R camera-to-world, C, w h)."""
    try:
        rows = [line.split() for line in Path(path).read_text().splitlines() if line.strip()]
        vals = [[float(v) for v in r] for r in rows]
        K = np.array(vals[0:3], dtype=np.float64)
        R = np.array(vals[4:7], dtype=np.float64)
        C = np.array(vals[7], dtype=np.float64)
        w, h = (round(v) for v in vals[8][:2])
    except (IndexError, ValueError, OSError) as exc:
        raise ValueError(f"cannot parse Strecha camera file {path}: {exc}") from None
    if K.shape != (3, 3) or R.shape != (3, 3) or C.shape != (3,):
        raise ValueError(f"malformed Strecha camera file {path}")
    return Camera(K, R, C, (w, h))


def scale_transform(sx: float, sy: float) -> np.ndarray:
    """Pixel transform of a resize by (sx, sy), pixel centres at integers: ``x' = s (x + 0.5) - 0.5``."""
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]], dtype=np.float64)


def view_angle(a: Camera, b: Camera) -> float:
    """Angle in degrees between the optical axes of two cameras."""
    cos = float(np.clip(a.R[:, 2] @ b.R[:, 2], -1.0, 1.0))
    return math.degrees(math.acos(cos))


class PosedScene:
    """One posed scene: images (kept in memory at ``cache_scale``) and their cameras."""

    def __init__(self, folder: Path, cache_scale: float = 0.5) -> None:
        self.folder = Path(folder)
        self.name = self.folder.name
        image_dir, camera_dir = self.folder / "images", self.folder / "gt_dense_cameras"
        if not image_dir.is_dir() or not camera_dir.is_dir():
            raise ValueError(f"posed scene {self.folder} needs images/ and gt_dense_cameras/")
        self.image_paths = sorted(p for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if len(self.image_paths) < 2:
            raise ValueError(f"posed scene {self.folder} has fewer than two images")
        self.cameras = []
        for p in self.image_paths:
            cam_path = camera_dir / (p.name + ".camera")
            if not cam_path.is_file():
                raise ValueError(f"missing camera file {cam_path}")
            self.cameras.append(read_strecha_camera(cam_path))
        self.cache_scale = cache_scale
        self._cache: dict[int, tuple[np.ndarray, Camera]] = {}

    def __len__(self) -> int:
        return len(self.image_paths)

    def image(self, i: int) -> tuple[np.ndarray, Camera]:
        """Image i (uint8 RGB at ``cache_scale``) and its camera at that scale."""
        if i not in self._cache:
            img = load_rgb(self.image_paths[i])
            cam = self.cameras[i]
            h, w = img.shape[:2]
            if (w, h) != cam.size:
                raise ValueError(f"{self.image_paths[i]} is {w}x{h} but its camera says {cam.size}")
            if self.cache_scale != 1.0:
                nw, nh = round(w * self.cache_scale), round(h * self.cache_scale)
                img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
                cam = cam.transformed(scale_transform(nw / w, nh / h), (nw, nh))
            self._cache[i] = (img, cam)
        return self._cache[i]

    def covisible_triplets(self, cfg: PosedConfig) -> list[tuple[int, int, int]]:
        """Frame triplets within ``cfg.max_gap`` positions whose views are pairwise co-visible (axis angle) and not
        degenerate (baseline)."""
        n = len(self)
        centres = np.stack([c.C for c in self.cameras])
        steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        min_base = cfg.min_baseline_ratio * float(np.median(steps)) if len(steps) else 0.0

        def ok(i: int, j: int) -> bool:
            a, b = self.cameras[i], self.cameras[j]
            return view_angle(a, b) <= cfg.max_view_angle and float(np.linalg.norm(a.C - b.C)) >= min_base

        return [
            t
            for t in itertools.combinations(range(n), 3)
            if t[2] - t[0] <= cfg.max_gap and all(ok(i, j) for i, j in itertools.combinations(t, 2))
        ]

    def pairs(self, max_gap: int) -> list[tuple[int, int]]:
        """Frame pairs (i, j), 0 < j - i <= max_gap (the validation pairs)."""
        return [(i, j) for i in range(len(self)) for j in range(i + 1, min(len(self), i + max_gap + 1))]


def fit_crop(
    image: np.ndarray, camera: Camera, size: tuple[int, int], zoom: float, rng: np.random.Generator
) -> tuple[np.ndarray, Camera]:
    """Resize an image to cover ``size`` = (W, H) times ``zoom`` and crop it at a random place; the camera follows."""
    tw, th = size
    h, w = image.shape[:2]
    s = max(tw / w, th / h) * zoom
    rw, rh = max(tw, math.ceil(w * s)), max(th, math.ceil(h * s))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(image, (rw, rh), interpolation=interp)
    x0, y0 = int(rng.integers(rw - tw + 1)), int(rng.integers(rh - th + 1))
    t = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], dtype=np.float64) @ scale_transform(rw / w, rh / h)
    return resized[y0 : y0 + th, x0 : x0 + tw], camera.transformed(t, (tw, th))


class PosedTriplets:
    """Co-visible triplets from posed scenes, annotated by fundamental matrices (the paper's epipolar scheme)."""

    def __init__(self, scenes: list[PosedScene], cfg: PosedConfig, photo: PhotometricConfig) -> None:
        self.scenes = scenes
        self.cfg = cfg
        self.photo = photo
        self.triplets = [(si, t) for si, sc in enumerate(scenes) for t in sc.covisible_triplets(cfg)]
        if not self.triplets:
            raise ValueError(f"no co-visible triplets in posed scenes {[s.name for s in scenes]}")

    def sample(self, rng: np.random.Generator, photometric_change: bool = True) -> Triplet:
        si, frames = self.triplets[int(rng.integers(len(self.triplets)))]
        scene = self.scenes[si]
        order = list(frames)
        rng.shuffle(order)
        views, cams = [], []
        for i in order:
            img, cam = scene.image(i)
            crop, cam = fit_crop(img, cam, self.cfg.size, rng.uniform(*self.cfg.zoom), rng)
            view = crop.astype(np.float32) / 255.0
            views.append(photometric(view, rng, self.photo) if photometric_change else view)
            cams.append(cam)
        v = len(cams)
        geometry = torch.zeros(v, v, 3, 3, dtype=torch.float64)
        for a, b in itertools.product(range(v), range(v)):
            if a != b:
                geometry[a, b] = torch.from_numpy(fundamental_from_cameras(cams[a], cams[b]))
        sources = tuple(f"{scene.name}/{scene.image_paths[i].name}" for i in order)
        return Triplet(to_tensor(views), "epipolar", geometry, sources)


def load_scenes(posed_root: Path, names: list[str] | tuple[str, ...]) -> list[PosedScene]:
    scenes = []
    for name in names:
        folder = Path(posed_root) / name
        if not folder.is_dir():
            raise ValueError(f"posed scene {name!r} not found under {posed_root}")
        scenes.append(PosedScene(folder))
    return scenes


def scene_names(posed_root: Path) -> list[str]:
    """Scene folders (those with an ``images/`` folder) under the posed root."""
    root = Path(posed_root)
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if (p / "images").is_dir())


# ------------------------------------------------------------------------------------------------- manifest
def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def manifest(root: Path, groups: dict[str, list[str]]) -> dict:
    """A data manifest: for each named group of files (paths relative to ``root``) their size and SHA-256."""
    root = Path(root)
    out: dict = {"root": str(root.resolve()), "groups": {}}
    for name, rels in groups.items():
        files = [{"path": r, "bytes": (root / r).stat().st_size, "sha256": file_digest(root / r)} for r in rels]
        out["groups"][name] = {"count": len(files), "files": files}
    return out
