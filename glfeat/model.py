"""``GLFeat``: the network plus keypoint extraction, and loading of the shipped weights."""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.resources
import re
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import torch

from . import fused
from . import inference as inf
from . import precision as precisions
from .allocator import retain_unless_disabled
from .config import ExtractConfig, GLFeatConfig
from .features import Features
from .network import DenseMaps, GLFeatNet
from .threads import ThreadChooser, torch_threads

#: Names accepted by ``GLFeat.from_pretrained(weights=...)``, each a file shipped in ``glfeat/weights/``.
SHIPPED_WEIGHTS = {"default": "glfeat.pth"}
CHECKPOINT_FORMAT = "glfeat-checkpoint-v1"


class _Default(int):
    """``max_keypoints`` left at its default: 5000, or the value of an explicitly passed ``config``."""

    def __repr__(self) -> str:
        return "5000"


DEFAULT_MAX_KEYPOINTS = _Default(5000)


class WeightsNotFoundError(FileNotFoundError):
    """The requested weights are not shipped with this package (and the name is not a file)."""


def _alike_key_map(net: GLFeatNet) -> dict[str, str]:
    """ALIKE-N checkpoint key -> GLFeat key, written out once so that a renamed layer fails loudly."""
    pattern = re.compile(r"^(block[1-4]\.(conv[12]|bn[12]|downsample)|conv[1-4]|convhead2)\.")
    keys = [k for k in net.state_dict() if not k.startswith("gem.")]
    unexpected = [k for k in keys if not pattern.match(k)]
    if unexpected:
        raise RuntimeError(f"GLFeat layers without an ALIKE-N counterpart: {unexpected}")
    return {k: k for k in keys}  # ALIKE-N's names are kept verbatim for the FEM and FFM


@dataclass(frozen=True, eq=False)
class PreparedImage:
    """One image validated, on the model's device and resized, ready to be batched (:meth:`GLFeat.prepare`).

    Attributes:
        tensor: (3, H, W) float32 in [0, 1], the network input before padding.
        scale: ``(sx, sy)`` from network-input pixels to original pixels.
        image_size: ``(width, height)`` of the original image.
        config: this image's extraction options.
        parts: with several :attr:`ExtractConfig.scales`, one single-scale image per scale (their features are
            merged); empty for single-scale extraction.
    """

    tensor: torch.Tensor
    scale: tuple[float, float]
    image_size: tuple[int, int]
    config: ExtractConfig
    parts: tuple[PreparedImage, ...] = ()

    @property
    def height(self) -> int:
        return int(self.tensor.shape[1])

    @property
    def width(self) -> int:
        return int(self.tensor.shape[2])

    @property
    def key(self) -> tuple[int, int]:
        """Images with the same key may share one network call: the padded (multiple of 32) input size."""
        return inf.padded_size(self.height, self.width)

    @property
    def pixels(self) -> int:
        """Padded network-input pixels (of all scales)."""
        if self.parts:
            return sum(p.pixels for p in self.parts)
        h, w = self.key
        return h * w

    @property
    def units(self) -> tuple[PreparedImage, ...]:
        """The single-scale images that the network runs on."""
        return self.parts or (self,)


class GLFeat(GLFeatNet):
    """The GLFeat local feature.

    ``GLFeat(config)`` builds a randomly initialised model and does no I/O; :meth:`from_pretrained` loads the weights
    shipped in the package. ``forward`` returns the dense maps (training); :meth:`extract` and :meth:`extract_batch`
    return keypoints and descriptors by the fast path.
    """

    #: torch threads of each CPU extraction call: ``"auto"`` (default) times the calls and runs each with the process's
    #: ``torch.get_num_threads()`` or with one, whichever is faster at the moment (:mod:`glfeat.threads`: a second
    #: thread helps on an idle machine, and stalls when another process holds a core), and concurrent workers with
    #: one each; an int fixes the count; ``None`` leaves torch's setting alone.
    cpu_threads: int | str | None = "auto"

    def __init__(self, config: GLFeatConfig | None = None) -> None:
        super().__init__(config)
        self.eval()
        self.weights_name = "random"
        self.thread_chooser = ThreadChooser()

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_pretrained(
        cls,
        weights: str | Path = "default",
        device: str | torch.device | None = None,
        backend: str = "torch",
        onnx_path: str | Path | None = None,
        providers: Sequence[str | tuple[str, dict]] | None = None,
        retain_freed_memory: bool | None = None,
    ) -> GLFeat:
        """Load shipped or local weights strictly.

        Args:
            weights: a name in ``SHIPPED_WEIGHTS`` or the path of a GLFeat checkpoint (``glfeat.training`` writes
                them) or of an ALIKE-N state dict (loaded with GEM off).
            device: defaults to CUDA when available, else CPU. On the CPU, loading also keeps freed heap memory
                in the process for the next image (:func:`glfeat.allocator.retain_freed_memory`, process-wide;
                see ``retain_freed_memory``).
            backend: what computes the four fusion levels: ``torch``, or ``onnxruntime`` (float32, the ``onnx``
                extra; see :func:`glfeat.onnx.use_onnxruntime`). Detection and description are the same code.
            onnx_path: with ``onnxruntime``, the exported file of these weights (exported there when missing);
                default: a file in the user cache (:func:`glfeat.onnx.cached_export`).
            providers: with ``onnxruntime``, its execution providers (default ``["CPUExecutionProvider"]``).
            retain_freed_memory: on the CPU, keep freed heap memory (above); ``False`` leaves glibc's defaults;
                ``None`` (default): unless ``GLFEAT_RETAIN_FREED_MEMORY=0``.

        Raises:
            WeightsNotFoundError: unknown name or missing file.
            RuntimeError: the checkpoint does not match the architecture (strict loading).
            ValueError: an unknown backend, or an ``onnx_path`` exported from other weights.
            ImportError: ``onnxruntime`` without the ``onnx`` extra installed.
        """
        from . import onnx

        if backend not in onnx.BACKENDS:
            raise ValueError(f"backend must be one of {onnx.BACKENDS}, got {backend!r}")
        if backend == "torch" and (onnx_path is not None or providers is not None):
            raise ValueError("onnx_path and providers are options of backend='onnxruntime'")
        path = _resolve_weights(weights)
        device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        if device.type == "cpu":  # before anything allocates: threads started from here on share one warm heap
            retain_unless_disabled(retain_freed_memory)
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(ckpt, dict) and ckpt.get("format") == CHECKPOINT_FORMAT:
            model = cls.from_checkpoint({"name": Path(path).stem, **ckpt})
        elif isinstance(ckpt, dict) and "convhead2.weight" in ckpt:
            model = cls.from_alike_state_dict(ckpt)
        else:
            raise RuntimeError(f"{path} is neither a GLFeat checkpoint ({CHECKPOINT_FORMAT}) nor an ALIKE-N state dict")
        model = model.to(device).eval()
        if backend == "onnxruntime":
            onnx.use_onnxruntime(model, onnx_path, providers)
        return model

    @classmethod
    def from_alike_state_dict(cls, state_dict: dict[str, torch.Tensor], gem: bool = False) -> GLFeat:
        """GLFeat with ALIKE-N's encoder and fusion layers. With ``gem=True`` the GEM keeps its initialisation."""
        model = cls(GLFeatConfig(gem=gem))
        mapping = _alike_key_map(model)
        missing = sorted(set(mapping) - set(state_dict))
        extra = sorted(set(state_dict) - set(mapping))
        if missing or extra:
            raise RuntimeError(f"not an ALIKE-N state dict: missing {missing[:5]}, unexpected {extra[:5]}")
        own = model.state_dict()
        own.update({ours: state_dict[theirs] for theirs, ours in mapping.items()})
        model.load_state_dict(own, strict=True)
        model.weights_name = "alike-n" if not gem else "alike-n+gem-init"
        return model

    @classmethod
    def from_checkpoint(cls, ckpt: dict) -> GLFeat:
        """The model of a checkpoint dict as :meth:`checkpoint` makes it (strict loading; on the CPU)."""
        model = cls(GLFeatConfig(**{**ckpt["config"], "channels": tuple(ckpt["config"]["channels"])}))
        model.load_state_dict(ckpt["state_dict"], strict=True)
        model.weights_name = str(ckpt["name"])
        return model

    def checkpoint(self, name: str, **meta) -> dict:
        """A self-describing checkpoint dict for :meth:`from_pretrained` (save it with ``torch.save``)."""
        config = dataclasses.asdict(self.config)
        return {"format": CHECKPOINT_FORMAT, "name": name, "config": config, "state_dict": self.state_dict(), **meta}

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    # --------------------------------------------------------------- extraction
    def extract(
        self, image, max_keypoints: int = DEFAULT_MAX_KEYPOINTS, config: ExtractConfig | None = None, **options
    ):
        """Keypoints and descriptors of one image by the fast path.

        Args:
            image: H x W x 3 uint8 RGB or H x W grayscale numpy array, or a torch tensor (see
                :func:`glfeat.inference.image_to_tensor`).
            max_keypoints: at most this many keypoints, best first; 0 keeps every NMS peak.
            config: an :class:`ExtractConfig` (e.g. a preset); ``max_keypoints`` and ``options`` override it.
            **options: any other :class:`ExtractConfig` field (``detection_threshold``, ``nms_radius``, ``resize``,
                ``precision``, ...).

        Returns:
            :class:`Features` with torch tensors on the model's device.
        """
        return self.extract_batch([image], max_keypoints=max_keypoints, config=config, **options)[0]

    def extract_batch(
        self,
        images: Sequence,
        max_keypoints: int = DEFAULT_MAX_KEYPOINTS,
        config: ExtractConfig | None = None,
        batch_size: int = 8,
        workers: int | None = None,
        **options,
    ) -> list[Features]:
        """:meth:`extract` for several images of any sizes; each result equals ``extract`` of that image alone.

        Images whose network input (after resize and padding to a multiple of 32) has the same size run through the
        network together, at most ``batch_size`` at a time. ``workers`` > 1 runs that many groups at once in threads
        (see :meth:`extract_prepared`); by default one per core on the CPU (the process's torch threads, divided by
        an int :attr:`cpu_threads`), one on CUDA.
        """
        if workers is None:
            per_worker = self.cpu_threads if isinstance(self.cpu_threads, int) else 1
            workers = max(1, torch.get_num_threads() // per_worker) if self.device.type == "cpu" else 1
        cfg = _merge_config(config, max_keypoints, options)
        if isinstance(images, torch.Tensor) and images.ndim == 4:
            images = list(images)
        return self.extract_prepared([self.prepare(im, cfg) for im in images], workers=workers, batch_size=batch_size)

    def extract_dense(
        self, image, max_keypoints: int = DEFAULT_MAX_KEYPOINTS, config: ExtractConfig | None = None, **options
    ):
        """The reference path: the full dense 129-channel map, as in training. Same result as :meth:`extract`."""
        cfg = _merge_config(config, max_keypoints, options)
        prepared = self.prepare(image, cfg)
        out = []
        for p in prepared.units:
            with torch.inference_mode(), self._autocast(cfg.precision):
                maps: DenseMaps = self(inf.pad_batch([p.tensor]).contiguous(memory_format=torch.channels_last))
            kp, sc = inf.detect(maps.logits[0, 0].float()[: p.height, : p.width], p.config)
            desc = inf.dense_descriptors(maps.descriptors[0].float(), kp)
            out.append(Features(inf.map_to_original(kp, p.scale), sc, desc, p.image_size))
        return merge_scales(out, cfg.keypoint_limit)

    # ------------------------------------------------------------ the steps, for callers that batch themselves
    def prepare(self, image, config: ExtractConfig | None = None) -> PreparedImage:
        """Validate, move to the model's device and resize one image (no padding yet). See :class:`PreparedImage`."""
        cfg = config or ExtractConfig()
        tensor = inf.image_to_tensor(image).to(self.device)
        size = (int(tensor.shape[2]), int(tensor.shape[1]))
        tensor, scale = inf.resize_long_edge(tensor, cfg.resize)
        return prepared_at_scales(tensor, scale, size, cfg)

    def extract_prepared(
        self,
        items: Sequence[PreparedImage],
        workers: int = 1,
        batch_size: int | None = None,
        output_device: str | torch.device | None = None,
    ) -> list[Features]:
        """Features of prepared images; each equals :meth:`extract` of that image alone with its own config.

        Images are batched only with images of the same padded size (so the network sees exactly the padding it
        would see alone); detection and description run per image with that image's options. A multi-scale image
        runs as one image per scale, merged at the end.

        Args:
            items: prepared images (any sizes, any configs).
            workers: run up to this many same-size groups at once in threads. On CPU, ``torch.set_num_threads(1)``
                with one worker per core gives more images/s than intra-op threads over one batch (small
                convolutions scale poorly across threads and stall when a core is shared); on CUDA keep 1.
            batch_size: most images in one network call (``None``: no limit).
            output_device: where the features go (``None``: the model's device). With batched detection (CUDA),
                each network call's features come over in one transfer.
        """
        originals = list(items)
        owners = [i for i, p in enumerate(originals) for _ in p.units]
        items = [u for p in originals for u in p.units]
        groups: dict[tuple[int, int, str], list[int]] = {}
        for i, p in enumerate(items):
            groups.setdefault((*p.key, self.resolve_precision(p.config.precision)), []).append(i)
        step = batch_size or len(items) or 1
        idx_groups = [idx[s : s + step] for idx in groups.values() for s in range(0, len(idx), step)]
        if workers > 1 and len(idx_groups) < workers:  # split large groups so that every worker has work
            split = []
            for idx in idx_groups:
                n = max(1, min(len(idx), workers // len(idx_groups)))
                split += [idx[k::n] for k in range(n)]
            idx_groups = split
        dest = None if output_device is None else torch.device(output_device)

        parallel = workers > 1 and len(idx_groups) > 1

        def run(idx: list[int]) -> list[Features]:
            with self._cpu_thread_scope(sum(items[i].pixels for i in idx), parallel):
                return self._run_group([items[i] for i in idx], dest)

        outs = self._map(run, idx_groups, workers)
        results: list[Features | None] = [None] * len(items)
        for idx, out in zip(idx_groups, outs, strict=True):
            for i, f in zip(idx, out, strict=True):
                results[i] = f
        per_item: dict[int, list[Features]] = {}
        for owner, f in zip(owners, results, strict=True):
            per_item.setdefault(owner, []).append(f)  # type: ignore[arg-type]
        return [merge_scales(fs, originals[i].config.keypoint_limit) for i, fs in sorted(per_item.items())]

    @contextlib.contextmanager
    def _cpu_thread_scope(self, pixels: int, parallel: bool):
        """The calling thread runs one extraction call with :attr:`cpu_threads` torch threads on the CPU (one each
        for concurrent workers under ``auto``), and with its own afterwards."""
        if self.device.type != "cpu" or self.cpu_threads is None:
            yield
            return
        if self.cpu_threads == "auto" and not parallel:
            with self.thread_chooser.scope(pixels):
                yield
            return
        with torch_threads(1 if self.cpu_threads == "auto" else int(self.cpu_threads)):
            yield

    def _map(self, fn, jobs: list, workers: int) -> list:
        if workers <= 1 or len(jobs) <= 1:
            return [fn(j) for j in jobs]
        size, pool = self.__dict__.get("_pool", (0, None))
        if size < workers:  # grow: replace the smaller pool (its idle threads exit on shutdown)
            if pool is not None:
                pool.shutdown(wait=False)
            pool = ThreadPoolExecutor(workers, thread_name_prefix="glfeat-extract")
            self.__dict__["_pool"] = (workers, pool)
        return list(pool.map(fn, jobs))

    def _run_group(self, items: list[PreparedImage], output_device: torch.device | None = None) -> list[Features]:
        precision = self.resolve_precision(items[0].config.precision)
        with torch.inference_mode():
            levels = self._levels(inf.pad_batch([p.tensor for p in items]), precision)
            logits = inf.fast_logits(self, levels)
            # each image's scores computed over its own map, so that they do not depend on the batch
            probs = torch.sigmoid(logits) if logits.is_cuda else torch.stack([torch.sigmoid(m) for m in logits])
            if self.batched_detection:
                return self._detect_batch(items, levels, logits, probs, output_device)
            out = []
            for b, p in enumerate(items):
                crop = (b, slice(0, p.height), slice(0, p.width))
                kp, sc = inf.detect(logits[crop], p.config, probs[crop])
                desc = inf.fast_descriptors(self, levels, b, kp)
                f = Features(inf.map_to_original(kp, p.scale), sc, desc, p.image_size)
                out.append(f if output_device is None else f.to(output_device))
        return out

    @property
    def batched_detection(self) -> bool:
        """Whether detection and description run for a whole batch at once (:func:`glfeat.inference.detect_batch`):
        on by default on CUDA, where per-image steps would each wait for the device; on CPU the per-image steps
        (OpenCV's dilation for the NMS) are faster. Set it to choose. Both give the same features."""
        return self.__dict__.get("_batched_detection", self.device.type != "cpu")

    @batched_detection.setter
    def batched_detection(self, value: bool) -> None:
        self.__dict__["_batched_detection"] = bool(value)

    def _detect_batch(self, items, levels, logits, probs, output_device) -> list[Features]:
        """Detection and description of a whole batch, images grouped by their detection options; with
        ``output_device``, one transfer of each group's results."""
        groups: dict[tuple, list[int]] = {}
        for b, p in enumerate(items):
            groups.setdefault(inf.detection_key(p.config), []).append(b)
        out: list[Features | None] = [None] * len(items)
        for idx in groups.values():
            sub = idx if len(idx) < len(items) else slice(None)
            sizes = [(items[b].height, items[b].width) for b in idx]
            image, kp, scores = inf.detect_batch(logits[sub], sizes, items[idx[0]].config, probs[sub])
            counts = torch.bincount(image, minlength=len(idx)).tolist()
            batch_index = image if len(idx) == len(items) else torch.tensor(idx, device=image.device)[image]
            desc = inf.describe_batch(self, levels, batch_index, kp, counts)
            scale = torch.tensor([items[b].scale for b in idx], device=kp.device, dtype=kp.dtype)
            kp = inf.map_to_original(kp, scale[image])
            rows = torch.cat([kp, scores[:, None], desc], dim=1)
            if output_device is not None:
                rows = rows.to(output_device)
            for b, part in zip(idx, torch.split(rows, counts), strict=True):
                out[b] = Features(part[:, :2], part[:, 2], part[:, 3:], items[b].image_size)
        return out  # type: ignore[return-value]

    def _levels(self, x: torch.Tensor, precision: str) -> list[torch.Tensor]:
        """The four fusion levels for inference: with the onnxruntime backend ONNX Runtime's (float32, whatever the
        precision) in eval mode; else the fused CPU encoder (:mod:`glfeat.fused`) in eval mode on CPU, else the
        module under autocast."""
        onnx_levels = self.__dict__.get("onnx_levels")  # set by glfeat.onnx.use_onnxruntime
        if onnx_levels is not None and not self.training:
            return onnx_levels.levels_for(self, x)
        autocast = self._autocast(precision)  # validates the precision for this device
        dtype = torch.float32 if precision == "float32" else autocast.fast_dtype
        if not self.training and fused.supported(x.device, dtype):
            return fused.fused_levels(self, x, dtype)
        with autocast:
            # channels_last halves the encoder's time on CPU (oneDNN) and is neutral on CUDA
            return self.levels(x.contiguous(memory_format=torch.channels_last))

    def resolve_precision(self, precision: str = "auto") -> str:
        """The precision that ``precision`` runs at on this model's device (``auto``: see :mod:`glfeat.precision`).

        Raises:
            ValueError: an unknown precision, or float16 off CUDA.
        """
        if precision == "auto" and self.backend == "onnxruntime" and not self.training:
            return "float32"  # the exported network computes float32
        return precisions.resolve(precision, self.device)

    @property
    def backend(self) -> str:
        """What computes the network in eval mode: ``torch``, or ``onnxruntime`` (see :mod:`glfeat.onnx`)."""
        return "onnxruntime" if self.__dict__.get("onnx_levels") is not None else "torch"

    def _autocast(self, precision: str):
        device_type = self.device.type
        precision = self.resolve_precision(precision)
        if precision == "float32":
            return contextlib.nullcontext()
        dtype = torch.float16 if precision == "float16" else torch.bfloat16
        return torch.autocast(device_type=device_type, dtype=dtype)


def prepared_at_scales(
    tensor: torch.Tensor, scale: tuple[float, float], size: tuple[int, int], config: ExtractConfig
) -> PreparedImage:
    """A resized image as a :class:`PreparedImage`, with one part per scale of a multi-scale ``config``."""
    if config.scales == (1.0,):
        return PreparedImage(tensor, scale, size, config)
    single = config.replace(scales=(1.0,))
    parts = []
    for s in config.scales:
        t, (sx, sy) = inf.resize_by(tensor, s)
        parts.append(PreparedImage(t, (scale[0] * sx, scale[1] * sy), size, single))
    return PreparedImage(tensor, scale, size, config, tuple(parts))


def merge_scales(features: list[Features], max_keypoints: int | None) -> Features:
    """The features of one image detected at several scales: all keypoints, best score first, at most
    ``max_keypoints`` (``None``: all). One set is returned as it is."""
    if len(features) == 1:
        return features[0]
    scores = torch.cat([f.scores for f in features])
    order = torch.argsort(scores, descending=True, stable=True)[:max_keypoints]
    return Features(
        torch.cat([f.keypoints for f in features])[order],
        scores[order],
        torch.cat([f.descriptors for f in features])[order],
        features[0].image_size,
    )


def _merge_config(config: ExtractConfig | None, max_keypoints, options: dict) -> ExtractConfig:
    cfg = config or ExtractConfig()
    if not isinstance(cfg, ExtractConfig):
        raise TypeError(f"config must be an ExtractConfig, got {type(cfg).__name__}")
    valid = {f.name for f in dataclasses.fields(ExtractConfig)}
    unknown = sorted(set(options) - valid)
    if unknown:
        raise TypeError(f"unknown extraction options {unknown}; valid: {sorted(valid)}")
    changes = dict(options)
    if config is None or max_keypoints is not DEFAULT_MAX_KEYPOINTS:
        changes["max_keypoints"] = int(max_keypoints) if isinstance(max_keypoints, _Default) else max_keypoints
    return dataclasses.replace(cfg, **changes) if changes else cfg


def _resolve_weights(weights: str | Path) -> Path:
    if isinstance(weights, str) and weights in SHIPPED_WEIGHTS:
        resource = importlib.resources.files("glfeat") / "weights" / SHIPPED_WEIGHTS[weights]
        if not resource.is_file():
            raise WeightsNotFoundError(
                f"the weights {weights!r} ({SHIPPED_WEIGHTS[weights]}) are not shipped in this build of glfeat; "
                "train them with `python -m glfeat.training` or pass the path of a checkpoint"
            )
        return Path(str(resource))
    path = Path(weights)
    if not path.is_file():
        raise WeightsNotFoundError(
            f"no weights named {str(weights)!r}: choose {sorted(SHIPPED_WEIGHTS)} or a file path"
        )
    return path
