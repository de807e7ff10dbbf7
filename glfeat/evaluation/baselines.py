"""Feature extractors compared by the benchmarks: GLFeat, ALIKE-N, SIFT, RootSIFT and ORB behind one interface.

An :class:`Extractor` is a callable ``RGB uint8 (H, W, 3) -> numpy Features`` plus the way its descriptors are
matched (cosine mutual NN for float descriptors, Hamming mutual NN for packed binary ones). Every method name the
command line accepts is registered in :data:`METHODS`; :func:`build_extractors` builds them by name so that all
methods run in one invocation on the same image pairs.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ..features import Features
from ..match import mutual_nn_match, mutual_nn_match_hamming

__all__ = [
    "ALIKE_METHODS",
    "METHODS",
    "Extractor",
    "as_extractor",
    "build_extractor",
    "build_extractors",
    "from_model",
    "limit_keypoints",
]

DESCRIPTOR_KINDS = ("float", "binary")


@dataclass(frozen=True)
class Extractor:
    """A local-feature method as the benchmarks see it.

    Attributes:
        name: the method's name in reports.
        fn: ``image -> Features`` for an (H, W, 3) uint8 RGB image; keypoints (N, 2) ``(x, y)`` pixels of that
            image (pixel centres at integers), scores (N,), descriptors (N, D). torch or numpy arrays.
        descriptor_kind: ``"float"``: unit-norm float descriptors matched by cosine mutual NN
            (:func:`glfeat.match.mutual_nn_match`); ``"binary"``: packed uint8 bits matched by Hamming mutual NN
            (:func:`glfeat.match.mutual_nn_match_hamming`).
    """

    name: str
    fn: Callable[[np.ndarray], Features]
    descriptor_kind: str = "float"

    def __post_init__(self) -> None:
        if self.descriptor_kind not in DESCRIPTOR_KINDS:
            raise ValueError(f"descriptor_kind must be one of {DESCRIPTOR_KINDS}, got {self.descriptor_kind!r}")

    def __call__(self, image: np.ndarray) -> Features:
        """Features of one RGB image as numpy arrays: keypoints float32, scores float32, descriptors float32
        (``"float"``) or uint8 (``"binary"``)."""
        feats = self.fn(image)
        if not isinstance(feats, Features):
            raise TypeError(f"extractor {self.name!r} returned {type(feats).__name__}, expected glfeat.Features")

        def host(a, dtype):
            if isinstance(a, torch.Tensor):
                a = a.detach().cpu().numpy()
            return np.asarray(a).astype(dtype, copy=False)

        desc_dtype = np.uint8 if self.descriptor_kind == "binary" else np.float32
        kp = host(feats.keypoints, np.float32).reshape(-1, 2)
        sc = host(feats.scores, np.float32).reshape(-1)
        desc = host(feats.descriptors, desc_dtype)
        if desc.ndim != 2 or not len(kp) == len(sc) == len(desc):
            raise ValueError(
                f"extractor {self.name!r} returned inconsistent shapes: keypoints {kp.shape}, scores {sc.shape}, "
                f"descriptors {desc.shape}"
            )
        return Features(kp, sc, desc, tuple(feats.image_size))

    def match(self, feats0: Features, feats1: Features) -> np.ndarray:
        """Mutual nearest-neighbour matches (M, 2) int64 between two results of this extractor."""
        if self.descriptor_kind == "binary":
            return mutual_nn_match_hamming(feats0.descriptors, feats1.descriptors)[0]
        return mutual_nn_match(feats0.descriptors, feats1.descriptors)[0]


def limit_keypoints(feats: Features, max_keypoints: int) -> Features:
    """Keep the ``max_keypoints`` highest-scoring keypoints of numpy features (all of them for 0)."""
    if not max_keypoints or len(feats) <= max_keypoints:
        return feats
    keep = np.argsort(-feats.scores, kind="stable")[:max_keypoints]
    return Features(feats.keypoints[keep], feats.scores[keep], feats.descriptors[keep], feats.image_size)


def extract_timed(
    extractor: Extractor, images: Iterable[np.ndarray], max_keypoints: int | None
) -> tuple[list[Features], list[float]]:
    """The features of each image, cut to ``max_keypoints`` (:func:`limit_keypoints`), and the seconds each took."""
    feats, seconds = [], []
    for image in images:
        start = time.perf_counter()
        feats.append(limit_keypoints(extractor(image), max_keypoints))
        seconds.append(time.perf_counter() - start)
    return feats, seconds


def as_extractor(name: str, value) -> Extractor:
    """An :class:`Extractor` as is, or a plain ``image -> Features`` callable wrapped as a float-descriptor one."""
    if isinstance(value, Extractor):
        return value
    if callable(value):
        return Extractor(name, value, "float")
    raise TypeError(f"extractor {name!r} must be an Extractor or a callable image -> Features, got {type(value)}")


# -------------------------------------------------------------------------------------------------- the methods
def _resized(image: np.ndarray, resize: int | None) -> tuple[np.ndarray, tuple[float, float]]:
    """The image with its long edge ``resize`` pixels (INTER_AREA) and the scale resized -> original pixels."""
    h, w = image.shape[:2]
    if resize is None or max(h, w) == resize:
        return image, (1.0, 1.0)
    s = resize / max(h, w)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    return cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA), (w / nw, h / nh)


def _to_original(xy: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    if scale == (1.0, 1.0):
        return xy
    return ((xy + 0.5) * np.asarray(scale, np.float32) - 0.5).astype(np.float32)


def from_model(name: str, model, max_keypoints: int | None = 5000, **extract_options) -> Extractor:
    """Wrap an already loaded :class:`glfeat.GLFeat` (e.g. a training checkpoint being evaluated).

    ``extract_options`` are :class:`glfeat.ExtractConfig` fields (``resize``, ``detection_threshold``, ...).
    """

    def fn(image: np.ndarray) -> Features:
        return model.extract(image, max_keypoints=max_keypoints, **extract_options).numpy()

    return Extractor(name, fn, "float")


def _glfeat(max_keypoints, weights, device, resize, alike_weights, **options) -> Extractor:
    from ..model import GLFeat

    model = GLFeat.from_pretrained(weights or "default", device=device)
    return from_model("glfeat", model, max_keypoints, resize=resize, **options)


def _alike_n(max_keypoints, weights, device, resize, alike_weights, **options) -> Extractor:
    from ..model import GLFeat, WeightsNotFoundError

    if alike_weights is None:
        raise WeightsNotFoundError("the alike-n methods need the ALIKE-N checkpoint (alike_weights: alike-n.pth)")
    model = GLFeat.from_pretrained(alike_weights, device=device)
    return from_model("alike-n", model, max_keypoints, resize=resize, **options)


def _multiscale(name: str, factory, preset_name: str):
    """A network method (``factory``: "glfeat" or "alike-n") at the scales of a multi-scale preset."""

    def build(max_keypoints, weights, device, resize, alike_weights, **options) -> Extractor:
        from ..config import preset

        scales = preset(preset_name).scales
        ext = factory(max_keypoints, weights, device, resize, alike_weights, scales=scales, **options)
        return Extractor(name, ext.fn, ext.descriptor_kind)

    return build


def _opencv(name: str, detector, max_keypoints, resize, post=None, kind="float") -> Extractor:
    def fn(image: np.ndarray) -> Features:
        small, scale = _resized(image, resize)
        gray = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY) if small.ndim == 3 else small
        kps, desc = detector.detectAndCompute(gray, None)
        size = (int(image.shape[1]), int(image.shape[0]))
        dim = detector.descriptorSize()
        if not kps or desc is None:
            return Features(
                np.zeros((0, 2), np.float32),
                np.zeros((0,), np.float32),
                np.zeros((0, dim), np.uint8 if kind == "binary" else np.float32),
                size,
            )
        xy = _to_original(np.array([k.pt for k in kps], np.float32), scale)
        scores = np.array([k.response for k in kps], np.float32)
        order = np.argsort(-scores, kind="stable")
        if max_keypoints is not None:
            order = order[:max_keypoints]
        desc = desc[order]
        if post is not None:
            desc = post(desc)
        return Features(xy[order], scores[order], desc, size)

    return Extractor(name, fn, kind)


def _l2(desc: np.ndarray) -> np.ndarray:
    desc = desc.astype(np.float32)
    return desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)


def _root(desc: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise, square root; the result has unit L2 norm."""
    desc = desc.astype(np.float32)
    return np.sqrt(desc / np.maximum(np.abs(desc).sum(axis=1, keepdims=True), 1e-12))


def _sift(max_keypoints, weights, device, resize, alike_weights) -> Extractor:
    return _opencv("sift", cv2.SIFT_create(nfeatures=max_keypoints or 0), max_keypoints, resize, _l2)


def _rootsift(max_keypoints, weights, device, resize, alike_weights) -> Extractor:
    return _opencv("rootsift", cv2.SIFT_create(nfeatures=max_keypoints or 0), max_keypoints, resize, _root)


def _orb(max_keypoints, weights, device, resize, alike_weights) -> Extractor:
    # ORB's default of 500 features is replaced by the common budget; nfeatures=0 is not "unlimited" for ORB
    orb = cv2.ORB_create(nfeatures=max_keypoints if max_keypoints is not None else 100000)
    return _opencv("orb", orb, max_keypoints, resize, None, "binary")


#: Method name -> factory ``(max_keypoints, weights, device, resize, alike_weights) -> Extractor``. ``weights`` only
#: matters for the "glfeat" methods (a GLFeat checkpoint path; ``None`` = the shipped "default" weights),
#: ``alike_weights`` only for the "alike-n" ones (the path of ``alike-n.pth``). "glfeat-ms3" and "glfeat-ms5" are
#: GLFeat at the scales of the presets of those names (single-scale "glfeat" is the paper's).
METHODS: dict[str, Callable[..., Extractor]] = {
    "glfeat": _glfeat,
    "glfeat-ms3": _multiscale("glfeat-ms3", _glfeat, "glfeat-ms3-n5000"),
    "glfeat-ms5": _multiscale("glfeat-ms5", _glfeat, "glfeat-ms5-n5000"),
    "glfeat-ms7": _multiscale("glfeat-ms7", _glfeat, "glfeat-ms7-n5000"),
    "alike-n": _alike_n,
    "alike-n-ms5": _multiscale("alike-n-ms5", _alike_n, "glfeat-ms5-n5000"),
    "alike-n-ms7": _multiscale("alike-n-ms7", _alike_n, "glfeat-ms7-n5000"),
    "sift": _sift,
    "rootsift": _rootsift,
    "orb": _orb,
}
#: The methods that run the ALIKE-N checkpoint (``alike_weights`` of :func:`build_extractor`).
ALIKE_METHODS = frozenset(n for n in METHODS if n.startswith("alike-n"))


def build_extractor(
    name: str,
    max_keypoints: int | None = 5000,
    weights: str | Path | None = None,
    device: str | None = None,
    resize: int | None = None,
    alike_weights: str | Path | None = None,
    precision: str = "auto",
) -> Extractor:
    """The extractor registered as ``name`` in :data:`METHODS`.

    Args:
        max_keypoints: at most this many keypoints per image (best score / detector response first).
        weights: GLFeat checkpoint for ``"glfeat"`` (ignored by the others).
        alike_weights: the ALIKE-N checkpoint (``alike-n.pth``) for the :data:`ALIKE_METHODS` (ignored by the
            others).
        device: torch device of the networks (default: CUDA when available, else CPU).
        resize: if set, images are resized so that their long edge is this many pixels before detection;
            keypoints are still returned in original pixels.
        precision: compute precision of the networks (:class:`glfeat.ExtractConfig`; ignored by OpenCV's).

    Raises:
        ValueError: unknown name (the message lists :data:`METHODS`).
        glfeat.WeightsNotFoundError: the network weights are missing (or, for the :data:`ALIKE_METHODS`, not
            given).
    """
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose from {sorted(METHODS)}")
    if max_keypoints is not None and (isinstance(max_keypoints, bool) or int(max_keypoints) < 1):
        raise ValueError(f"max_keypoints must be a positive int or None, got {max_keypoints!r}")
    if resize is not None and (isinstance(resize, bool) or int(resize) < 32):
        raise ValueError(f"resize must be None or an int >= 32 (long edge in pixels), got {resize!r}")
    options = {"precision": precision} if name.startswith(("glfeat", "alike-n")) else {}  # the networks
    return METHODS[name](max_keypoints, weights, device, resize, alike_weights, **options)


def build_extractors(names: Iterable[str], **kwargs) -> dict[str, Extractor]:
    """``{name: build_extractor(name, **kwargs)}`` in the given order; duplicate names are an error."""
    names = list(names)
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate method names in {names}")
    unknown = [n for n in names if n not in METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; choose from {sorted(METHODS)}")
    return {n: build_extractor(n, **kwargs) for n in names}


def normalise_extractors(extractors: Mapping[str, object]) -> dict[str, Extractor]:
    """Validate a ``{name: Extractor or callable}`` mapping for the benchmarks."""
    if not isinstance(extractors, Mapping) or not extractors:
        raise ValueError("extractors must be a non-empty mapping name -> Extractor (or image -> Features callable)")
    return {str(k): as_extractor(str(k), v) for k, v in extractors.items()}
