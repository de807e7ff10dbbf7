"""The network up to its four fusion levels as an ONNX file, and ONNX Runtime as the backend that computes them.

The file computes :meth:`GLFeatNet.levels` (encoder, GEM, the fusion 1x1 convolutions and their ReLU) in float32,
BatchNorm folded into the convolutions. Detection and description stay the library's own code
(:func:`glfeat.inference.fast_logits`, :func:`~glfeat.inference.detect`,
:func:`~glfeat.inference.fast_descriptors`), so features from ONNX Runtime's levels equal those of the torch backend
to float32 rounding (``tests/test_onnx.py``).

* input ``image``: (B, 3, H, W) float32 RGB in [0, 1], H and W multiples of 32 (batch, height and width dynamic);
* outputs ``level1`` .. ``level4``: (B, H/s, W/s, fusion_channels) float32 for s = 1, 2, 8, 32, channels last
  (NHWC): descriptors gather whole pixels of the levels, so :func:`glfeat.inference.fast_descriptors` reads this
  layout without a copy (:class:`OnnxLevels` returns them as NCHW-shaped views of it, as the torch backend does).

The file's metadata names the weights it holds (``glfeat.weights_sha256``, :func:`weights_digest`), so that a file
exported from other weights fails loudly instead of giving other features. ``onnx`` and ``onnxruntime`` are the
``onnx`` extra of the library (``pip install 'glfeat[onnx]'``), imported only when used.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import io
import json
import math
import os
import tempfile
import threading
import warnings
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn

from .config import DEFAULT_OPSET
from .fused import _weights_key
from .network import GLFeatNet

__all__ = [
    "BACKENDS",
    "DEFAULT_OPSET",
    "INPUT_NAME",
    "OUTPUT_NAMES",
    "OnnxLevels",
    "cached_export",
    "default_cache_dir",
    "export_onnx",
    "use_onnxruntime",
    "use_torch",
    "weights_digest",
]

#: Backends of :meth:`glfeat.GLFeat.from_pretrained`: which runtime computes the four fusion levels.
BACKENDS = ("torch", "onnxruntime")
INPUT_NAME = "image"
OUTPUT_NAMES = ("level1", "level2", "level3", "level4")
#: The symbolic sizes of each output: (batch, height, width) at strides 1, 2, 8 and 32.
_OUTPUT_AXES = {
    name: {0: "batch", 1: f"height{suffix}", 2: f"width{suffix}"}
    for name, suffix in zip(OUTPUT_NAMES, ("", "_2", "_8", "_32"), strict=True)
}
DIGEST_KEY = "glfeat.weights_sha256"
_EXTRA = "pip install 'glfeat[onnx]' (onnx and onnxruntime)"


def _require(module: str):
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(f"the ONNX export and the onnxruntime backend need {module}: {_EXTRA}") from err


# ------------------------------------------------------------------------------------------------------ export
def _positional_embedding(channels: int, x: torch.Tensor) -> torch.Tensor:
    """:func:`glfeat.network.sinusoidal_embedding_2d` for the map ``x`` (B, C, h, w), built from broadcasts instead
    of writes into slices, so that the traced graph keeps h and w symbolic (the same values, a test)."""
    h, w = x.shape[2], x.shape[3]
    k = torch.arange(channels // 4, dtype=torch.float32, device=x.device)
    omega = torch.exp(k * (-2.0 * math.log(10000.0) / (channels // 2)))
    wx = omega[:, None] * torch.arange(1, w + 1, dtype=torch.float32, device=x.device)[None, :]  # (C/4, w)
    wy = omega[:, None] * torch.arange(1, h + 1, dtype=torch.float32, device=x.device)[None, :]  # (C/4, h)
    along_y = torch.ones_like(wy)[:, :, None]  # multiplying by one spreads a row over h exactly
    along_x = torch.ones_like(wx)[:, None, :]
    parts = (
        torch.sin(wx)[:, None, :] * along_y,
        torch.cos(wx)[:, None, :] * along_y,
        torch.sin(wy)[:, :, None] * along_x,
        torch.cos(wy)[:, :, None] * along_x,
    )
    return torch.stack(parts, dim=1).reshape(channels, h, w).to(x.dtype)


class _TraceableGEM(nn.Module):
    """The GEM (:class:`glfeat.network.GlobalEnhancement`) with :func:`_positional_embedding`; same weights."""

    def __init__(self, gem: nn.Module) -> None:
        super().__init__()
        self.channels = gem.channels
        self.non_local = gem.non_local

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.non_local(x + _positional_embedding(self.channels, x))


class _LevelsGraph(nn.Module):
    """What the ONNX file computes: a float32 CPU copy of the network's :meth:`~GLFeatNet.levels`, NHWC outputs."""

    def __init__(self, model: GLFeatNet) -> None:
        super().__init__()
        self.net = GLFeatNet(model.config)
        self.net.load_state_dict(model.state_dict(), strict=True)
        if self.net.gem is not None:
            self.net.gem = _TraceableGEM(self.net.gem)
        self.eval()

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(level.permute(0, 2, 3, 1) for level in self.net.levels(image))


def weights_digest(model: GLFeatNet) -> str:
    """SHA-256 (hex) of the architecture and every parameter and buffer: what an exported file is checked against."""
    h = hashlib.sha256(json.dumps(dataclasses.asdict(model.config), sort_keys=True).encode())
    for name, tensor in model.state_dict().items():
        t = tensor.detach().to("cpu").contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def export_onnx(model: GLFeatNet, path: str | Path, opset: int = DEFAULT_OPSET) -> Path:
    """Write the network up to its four fusion levels as an ONNX file (see the module docstring for its input and
    outputs). Batch, height and width stay dynamic; H and W must be multiples of 32 when it runs.

    Uses torch's TorchScript exporter (``dynamo=False``); the model may be on any device (a CPU copy is exported).
    The file is written to a temporary name beside ``path`` and then renamed, so a reader never sees half a file.

    Args:
        model: a :class:`GLFeatNet` (or :class:`glfeat.GLFeat`), its weights as they are now.
        path: the ``.onnx`` file to write (parent folders are created).
        opset: ONNX opset version.

    Returns:
        ``path``.
    """
    onnx = _require("onnx")
    graph = _LevelsGraph(model)
    example = torch.rand(2, 3, 96, 128, generator=torch.Generator().manual_seed(0))  # every size distinct
    buffer = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)  # the input-size check in levels()
        warnings.filterwarnings("ignore", category=DeprecationWarning)  # the exporter's notes about itself
        torch.onnx.export(
            graph,
            (example,),
            buffer,
            dynamo=False,
            opset_version=opset,
            input_names=[INPUT_NAME],
            output_names=list(OUTPUT_NAMES),
            dynamic_axes={INPUT_NAME: {0: "batch", 2: "height", 3: "width"}, **_OUTPUT_AXES},
            do_constant_folding=True,
        )
    proto = onnx.load_from_string(buffer.getvalue())
    meta = {DIGEST_KEY: weights_digest(model), "glfeat.weights_name": str(getattr(model, "weights_name", ""))}
    for key, value in meta.items():
        proto.metadata_props.add(key=key, value=value)
    proto.producer_name = "glfeat"
    onnx.checker.check_model(proto)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(proto.SerializeToString())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def default_cache_dir() -> Path:
    """The folder of :func:`cached_export`: ``$XDG_CACHE_HOME/glfeat/onnx``, else ``~/.cache/glfeat/onnx``."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "glfeat" / "onnx"


def cached_export(model: GLFeatNet, cache_dir: str | Path | None = None, opset: int = DEFAULT_OPSET) -> Path:
    """The exported file of ``model``'s weights in ``cache_dir`` (default :func:`default_cache_dir`), exported on
    first use. Files are named by the weights' digest, the opset and the torch and glfeat versions. When the cache
    folder cannot be written, the file goes to the system's temporary folder."""
    from . import __version__

    name = f"glfeat-levels-{weights_digest(model)[:20]}-opset{opset}-glfeat{__version__}-torch{torch.__version__}"
    name = "".join(c if c.isalnum() or c in "-._" else "_" for c in name) + ".onnx"
    folders = [Path(cache_dir) if cache_dir is not None else default_cache_dir()]
    folders.append(Path(tempfile.gettempdir()) / "glfeat-onnx")
    for i, folder in enumerate(folders):
        path = folder / name
        if path.is_file():
            return path
        try:
            return export_onnx(model, path, opset=opset)
        except OSError:
            if i == len(folders) - 1:
                raise
    raise AssertionError("unreachable")


# ----------------------------------------------------------------------------------------------- ONNX Runtime
class OnnxLevels:
    """An exported file run by ONNX Runtime: ``levels(image)`` gives what :meth:`GLFeatNet.levels` gives.

    The ``InferenceSession`` is created on the first call, so that ``threads`` defaults to torch's intra-op thread
    count at that time (the service sets it after loading the model). Calls may come from several threads at once.

    Args:
        path: a file written by :func:`export_onnx` (or ``glfeat export onnx``).
        providers: ONNX Runtime execution providers in order of preference, names or ``(name, options)`` pairs
            (default ``["CPUExecutionProvider"]``); each must be available in the installed onnxruntime.
        threads: intra-op threads (default: ``torch.get_num_threads()`` when it is created).
        session_options: an ``onnxruntime.SessionOptions`` to use as it is (then ``threads`` is ignored). By
            default the intra-op threads do not spin-wait between calls: the library's detection runs between
            them on the same cores.

    Raises:
        ImportError: onnxruntime or onnx is not installed (the ``onnx`` extra).
        ValueError: the file does not have this module's input and outputs, or a provider is not available.
    """

    def __init__(
        self,
        path: str | Path,
        providers: Sequence[str | tuple[str, dict]] | None = None,
        threads: int | None = None,
        session_options=None,
    ) -> None:
        ort = _require("onnxruntime")
        onnx = _require("onnx")
        self.path = Path(path)
        self.providers = list(providers or ["CPUExecutionProvider"])
        available = ort.get_available_providers()
        missing = [p for p in self.providers if (p if isinstance(p, str) else p[0]) not in available]
        if missing:
            raise ValueError(f"execution providers {missing} are not available in this onnxruntime; have {available}")
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be >= 1 or None, got {threads}")
        self.threads = threads
        self.session_options = session_options
        proto = onnx.load(str(self.path), load_external_data=False)
        inputs = [i.name for i in proto.graph.input]
        outputs = [o.name for o in proto.graph.output]
        if inputs != [INPUT_NAME] or outputs != list(OUTPUT_NAMES):
            raise ValueError(
                f"{self.path} is not a GLFeat levels export: inputs {inputs}, outputs {outputs} "
                f"(expected [{INPUT_NAME!r}] and {list(OUTPUT_NAMES)}); write one with `glfeat export onnx`"
            )
        #: the SHA-256 of the weights the file holds (:func:`weights_digest`)
        self.digest = {p.key: p.value for p in proto.metadata_props}.get(DIGEST_KEY)
        self._session = None
        self._lock = threading.Lock()
        self._weights_key: tuple | None = None

    @property
    def session(self):
        """The ``onnxruntime.InferenceSession`` (created on first use)."""
        if self._session is None:
            with self._lock:
                if self._session is None:
                    self._session = self._create_session()
        return self._session

    def _create_session(self):
        import onnxruntime as ort

        options = self.session_options
        if options is None:
            options = ort.SessionOptions()
            options.intra_op_num_threads = self.threads or torch.get_num_threads()
            options.inter_op_num_threads = 1
            options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        return ort.InferenceSession(str(self.path), options, providers=self.providers)

    def __call__(self, image: torch.Tensor) -> list[torch.Tensor]:
        """The four fusion levels of ``image`` (B, 3, H, W), H and W multiples of 32: (B, fusion_channels, H/s, W/s)
        float32 channels-last tensors on ``image``'s device, as :meth:`GLFeatNet.levels` shapes them."""
        h, w = image.shape[-2:]
        if h % 32 or w % 32:
            raise ValueError(f"the levels need H and W divisible by 32, got {h}x{w} (GLFeat.extract pads)")
        x = image.detach().to("cpu", torch.float32).contiguous().numpy()
        outs = self.session.run(list(OUTPUT_NAMES), {INPUT_NAME: x})
        return [torch.from_numpy(o).permute(0, 3, 1, 2).to(image.device) for o in outs]

    def bind(self, model: GLFeatNet) -> OnnxLevels:
        """Check that the file holds ``model``'s weights and remember them as they are now (see :meth:`levels_for`).

        Raises:
            ValueError: the file was exported from other weights.
        """
        digest = weights_digest(model)
        if self.digest != digest:
            raise ValueError(
                f"{self.path} was exported from other weights (sha256 {str(self.digest)[:12]}…, the model's "
                f"{digest[:12]}…); export these weights with `glfeat export onnx` or GLFeat.from_pretrained(..., "
                "backend='onnxruntime') without onnx_path"
            )
        self._weights_key = _weights_key(model)
        return self

    def levels_for(self, model: GLFeatNet, image: torch.Tensor) -> list[torch.Tensor]:
        """:meth:`__call__` for the model it was bound to.

        Raises:
            RuntimeError: the model's weights changed (or moved) since :meth:`bind`: the file holds the old ones.
        """
        if self._weights_key != _weights_key(model):
            raise RuntimeError(
                "the model's weights changed or moved since its ONNX file was exported; call "
                "glfeat.onnx.use_onnxruntime(model) again to export the new ones"
            )
        return self(image)


def use_onnxruntime(
    model: GLFeatNet,
    onnx_path: str | Path | None = None,
    providers: Sequence[str | tuple[str, dict]] | None = None,
    threads: int | None = None,
    cache_dir: str | Path | None = None,
) -> GLFeatNet:
    """Let ONNX Runtime compute ``model``'s fusion levels in eval mode (``GLFeat._levels``); the rest of extraction
    stays the same code. Training mode keeps the torch module (it needs gradients).

    Args:
        model: the model (its weights as they are now are the ones exported).
        onnx_path: the file to use; exported there when missing. ``None``: :func:`cached_export` in ``cache_dir``.
        providers, threads: see :class:`OnnxLevels`.

    Returns:
        ``model``.

    Raises:
        ImportError: the ``onnx`` extra is not installed.
        ValueError: ``onnx_path`` holds other weights, or a provider is not available.
    """
    _require("onnxruntime")
    if onnx_path is None:
        path = cached_export(model, cache_dir)
    else:
        path = Path(onnx_path)
        if not path.is_file():
            export_onnx(model, path)
    model.__dict__["onnx_levels"] = OnnxLevels(path, providers, threads).bind(model)
    return model


def use_torch(model: GLFeatNet) -> GLFeatNet:
    """Back to the torch backend (undoes :func:`use_onnxruntime`). Returns ``model``."""
    model.__dict__.pop("onnx_levels", None)
    return model
