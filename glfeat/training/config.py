"""Training configuration: nested frozen dataclasses read from JSON (or TOML) files.

Every field has a default, so a config file only names what it changes. Unknown keys and out-of-range values raise
``ValueError`` naming the field. ``TrainConfig.to_dict()`` is what a run writes as ``config.json`` beside its
checkpoints, and ``load_config`` reads it back unchanged.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class ModelConfig:
    """Which network is trained and where it starts.

    Attributes:
        gem: train GLFeat with the global enhancement module (``False``: the paper's "w.o. GEM" variant).
        start: ``"alike-n"`` (encoder + fusion from ALIKE-N, GEM at its initialisation), ``"scratch"``, or the path of
            a GLFeat checkpoint to fine-tune.
        alike_weights: path of ``alike-n.pth``; ``None``: the checkpoint the trainer is given (command line:
            ``alike-n/alike-n.pth`` of ``--shared-weights``).
        bn: ``"frozen"`` keeps BatchNorm running statistics (the pretrained ones) and trains only its affine
            parameters; ``"train"`` updates them from each batch (the usual from-scratch setting).
    """

    gem: bool = True
    start: str = "alike-n"
    alike_weights: str | None = None
    bn: str = "frozen"

    def __post_init__(self) -> None:
        if self.bn not in ("frozen", "train"):
            raise ValueError(f"model.bn must be 'frozen' or 'train', got {self.bn!r}")
        if not self.start:
            raise ValueError("model.start must be 'alike-n', 'scratch' or a checkpoint path")


@dataclass(frozen=True)
class PhotometricConfig:
    """Random photometric change applied independently to every view (homography and posed triplets).

    Brightness is added, contrast multiplies around the mean, gamma and saturation are log-uniform factors, the
    per-channel gain imitates a white-balance change, blur is a Gaussian with probability ``blur_prob`` and noise is
    additive Gaussian with a standard deviation drawn from [0, ``noise``].
    """

    brightness: float = 0.2
    contrast: float = 0.35
    gamma: float = 1.8
    saturation: float = 1.5
    channel_gain: float = 0.1
    blur_prob: float = 0.25
    blur_sigma: float = 1.5
    noise: float = 0.03

    def __post_init__(self) -> None:
        for name in ("brightness", "contrast", "channel_gain", "blur_prob", "blur_sigma", "noise"):
            if getattr(self, name) < 0:
                raise ValueError(f"photometric.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.gamma < 1 or self.saturation < 1:
            raise ValueError("photometric.gamma and photometric.saturation are max factors and must be >= 1")
        if self.blur_prob > 1 or self.contrast >= 1:
            raise ValueError("photometric.blur_prob must be <= 1 and photometric.contrast < 1")


@dataclass(frozen=True)
class HomographyConfig:
    """Random homographies of the synthetic triplets. Each view is a quadrilateral of the (rescaled) source photo.

    Attributes:
        crop: side of each square view in pixels (a multiple of the cell size and of 32).
        source_scale: the source photo is resized so that its short side is ``crop * U(source_scale)``.
        max_rotation: each view is rotated by up to this many degrees (relative rotations up to twice that).
        scale: each view's zoom is log-uniform in [1/scale, scale].
        perspective: each corner moves by up to this fraction of the crop (projective distortion).
        tries: rejection-sampling attempts to keep every view inside the source before allowing a black border.
    """

    crop: int = 256
    source_scale: tuple[float, float] = (1.3, 2.0)
    max_rotation: float = 25.0
    scale: float = 1.35
    perspective: float = 0.12
    tries: int = 20

    def __post_init__(self) -> None:
        if self.crop < 32 or self.crop % 32:
            raise ValueError(f"homography.crop must be a positive multiple of 32, got {self.crop!r}")
        lo, hi = self.source_scale
        if not 0 < lo <= hi:
            raise ValueError(f"homography.source_scale must be 0 < lo <= hi, got {self.source_scale!r}")
        if self.scale < 1 or self.max_rotation < 0 or not 0 <= self.perspective < 0.5 or self.tries < 1:
            raise ValueError("homography: need scale >= 1, max_rotation >= 0, 0 <= perspective < 0.5, tries >= 1")


@dataclass(frozen=True)
class PosedConfig:
    """Co-visible triplets of the posed (Strecha) scenes for the epipolar annotation.

    Attributes:
        size: (width, height) of every training view; the whole image is resized to cover it, then zoomed by
            ``U(zoom)`` and cropped at a random place (intrinsics follow every step).
        zoom: zoom range applied after the fit.
        max_gap: a triplet's frames lie within this many positions in the scene's sequence.
        max_view_angle: and their optical axes are within this many degrees of each other (co-visibility).
        min_baseline_ratio: reject pairs whose baseline is below this fraction of the scene's median neighbour
            baseline (near-pure rotations make the epipolar geometry degenerate).
    """

    size: tuple[int, int] = (384, 256)
    zoom: tuple[float, float] = (1.0, 1.3)
    max_gap: int = 3
    max_view_angle: float = 45.0
    min_baseline_ratio: float = 0.2

    def __post_init__(self) -> None:
        w, h = self.size
        if w < 32 or h < 32 or w % 32 or h % 32:
            raise ValueError(f"posed.size must be multiples of 32, got {self.size!r}")
        if not 1 <= self.zoom[0] <= self.zoom[1]:
            raise ValueError(f"posed.zoom must satisfy 1 <= lo <= hi, got {self.zoom!r}")
        if self.max_gap < 2 or self.max_view_angle <= 0:
            raise ValueError("posed.max_gap must be >= 2 (a triplet) and posed.max_view_angle > 0")


@dataclass(frozen=True)
class DataConfig:
    """Where the data comes from and how training and validation are split.

    All paths are relative to the data root (the trainer's ``data_root_override``, else ``root``; command line:
    ``--data``, default ``$GLFEAT_DATA``). Its ``homography/`` folder is the test set and is never read by training
    or validation.

    Attributes:
        root: the data root when the trainer is given none.
        photo_dirs: folders searched recursively for training photos.
        val_photo_dirs: held-out photo folders (excluded from training) for validation homography pairs.
        posed_dir: folder of the posed scenes.
        train_scenes: posed scenes used for training (``None``: all scenes but ``val_scene``).
        val_scene: the held-out posed scene for pose validation (``None``: no pose validation).
        epipolar_fraction: probability that a step's triplet is a posed (epipolar) one rather than homography.
    """

    root: str | None = None
    photo_dirs: tuple[str, ...] = ("photos",)
    val_photo_dirs: tuple[str, ...] = ("photos/bsds500/val",)
    posed_dir: str = "posed/strecha"
    train_scenes: tuple[str, ...] | None = None
    val_scene: str | None = "Herz-Jesus-P8"
    epipolar_fraction: float = 0.5
    homography: HomographyConfig = field(default_factory=HomographyConfig)
    posed: PosedConfig = field(default_factory=PosedConfig)
    photometric: PhotometricConfig = field(default_factory=PhotometricConfig)

    def __post_init__(self) -> None:
        if not 0.0 <= self.epipolar_fraction <= 1.0:
            raise ValueError(f"data.epipolar_fraction must lie in [0, 1], got {self.epipolar_fraction!r}")
        if self.val_scene is not None and self.train_scenes is not None and self.val_scene in self.train_scenes:
            raise ValueError(f"data.val_scene {self.val_scene!r} is also in data.train_scenes")
        if any(Path(d).parts[:1] == ("homography",) for d in (*self.photo_dirs, *self.val_photo_dirs)):
            raise ValueError("the homography/ folder is the test set and may not be used for training or validation")


@dataclass(frozen=True)
class LossConfig:
    """Sampling, matching and rewards (Section II-B; DISK's values unless noted).

    Attributes:
        cell: side of the cells of the score map; one proposal per cell.
        lambda_tp: reward of a correct match (> 0).
        lambda_fp: reward of a wrong match (< 0).
        lambda_kp: reward of each accepted keypoint, per image pair (<= 0, small).
        eps_homography: a match is correct if its symmetric reprojection error is <= this (pixels).
        eps_epipolar: a match is correct if each point is within this of the other's epipolar line (eq. 7).
    """

    cell: int = 8
    lambda_tp: float = 1.0
    lambda_fp: float = -0.25
    lambda_kp: float = -0.001
    eps_homography: float = 2.0
    eps_epipolar: float = 1.5

    def __post_init__(self) -> None:
        if self.cell < 1 or 32 % self.cell:
            raise ValueError(f"loss.cell must divide 32, got {self.cell!r}")
        if self.lambda_tp <= 0:
            raise ValueError(f"loss.lambda_tp must be positive, got {self.lambda_tp!r}")
        if self.lambda_fp >= 0:
            raise ValueError(f"loss.lambda_fp must be negative, got {self.lambda_fp!r}")
        if self.lambda_kp > 0:
            raise ValueError(f"loss.lambda_kp must be <= 0 (a penalty), got {self.lambda_kp!r}")
        if self.eps_homography <= 0 or self.eps_epipolar <= 0:
            raise ValueError("loss.eps_homography and loss.eps_epipolar must be positive")


@dataclass(frozen=True)
class ScheduleConfig:
    """Steps, learning rates, warm-up and the θ_M / penalty schedules.

    The run is divided into pseudo-epochs of ``epoch_steps`` steps (DISK's chunks). θ_M is constant inside an
    epoch and raised at each epoch boundary: ``theta_start + (theta_end - theta_start) * min(1, e / theta_epochs)``.
    The penalties λ_fp and λ_kp are multiplied by DISK's ramp: 0 during the first ``penalty_warmup_steps`` steps,
    then 0.1, 0.3, 0.5, ... (``+0.2`` per epoch) up to 1. ``adapt_steps`` first steps train only the parameters whose
    names start with one of ``adapt_modules`` (e.g. GEM and conv4 after an ALIKE-N start).

    Attributes:
        steps: total optimisation steps.
        triplets_per_step: triplets whose losses are summed in one step.
        lr: Adam learning rate of new or adapted layers (``adapt_modules``, or everything from scratch).
        lr_pretrained: Adam learning rate of the layers loaded from the start checkpoint (the rest).
        weight_decay: Adam's L2 weight decay.
        grad_clip: clip the global gradient norm to this (``None``: no clipping).
    """

    steps: int = 6000
    triplets_per_step: int = 1
    lr: float = 1e-4
    lr_pretrained: float = 2e-5
    weight_decay: float = 0.0
    grad_clip: float | None = None
    epoch_steps: int = 500
    penalty_warmup_steps: int = 0
    adapt_steps: int = 0
    adapt_modules: tuple[str, ...] = ("gem.", "conv4.")
    theta_start: float = 15.0
    theta_end: float = 50.0
    theta_epochs: int = 10

    def __post_init__(self) -> None:
        if self.steps < 0 or self.triplets_per_step < 1 or self.epoch_steps < 1 or self.theta_epochs < 1:
            raise ValueError("schedule: need steps >= 0, triplets_per_step >= 1, epoch_steps >= 1, theta_epochs >= 1")
        if self.lr <= 0 or self.lr_pretrained < 0 or self.weight_decay < 0:
            raise ValueError("schedule: need lr > 0, lr_pretrained >= 0, weight_decay >= 0")
        if self.penalty_warmup_steps < 0 or self.adapt_steps < 0:
            raise ValueError("schedule: warm-up step counts must be >= 0")
        if not 0 < self.theta_start <= self.theta_end:
            raise ValueError(f"schedule: need 0 < theta_start <= theta_end, got {self.theta_start}, {self.theta_end}")
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise ValueError(f"schedule.grad_clip must be positive or null, got {self.grad_clip!r}")


@dataclass(frozen=True)
class ValidationConfig:
    """Checkpoint selection on held-out data, with inference-mode extraction and mutual-NN matching.

    The selection score is ``w_mma * MMA@3 + w_mha * MHA@3 + w_pose * AUC@10`` (homography pairs of held-out photos;
    pose AUC on the held-out posed scene); weights of absent parts are dropped and the rest renormalised.

    Attributes:
        every: validate every this many steps (and always at step 0, the start).
        pairs: number of held-out homography pairs (fixed by ``seed``).
        size: side of the validation views.
        max_keypoints: keypoints per validation view.
        pose_max_keypoints: keypoints per posed image (extracted at ``pose_resize`` long edge).
        pose_resize: long edge of the posed images at validation (``None``: full size).
        pose_max_gap: pose pairs are frames at most this far apart in the sequence.
        seed: seed of the validation pairs (independent of the training seed).
        score_temperature: validate the model with its score logit divided by this (see
            :func:`glfeat.training.trainer.calibrated`): a monotone change of S, so NMS and top-k rank keypoints as
            S does, but ``sigmoid(S / T)`` does not saturate to 1.0 in float32 once training has made S large.
            Export applies the same calibration to the shipped weights.
    """

    every: int = 500
    pairs: int = 48
    size: int = 384
    max_keypoints: int = 1024
    pose_max_keypoints: int = 2048
    pose_resize: int | None = None
    pose_max_gap: int = 3
    seed: int = 12345
    w_mma: float = 2.0
    w_mha: float = 1.0
    w_pose: float = 1.0
    score_temperature: float = 1.0

    def __post_init__(self) -> None:
        if self.score_temperature <= 0:
            raise ValueError(f"validation.score_temperature must be positive, got {self.score_temperature!r}")
        if self.every < 1 or self.pairs < 0 or self.size < 64 or self.size % 32:
            raise ValueError("validation: need every >= 1, pairs >= 0, size a multiple of 32 >= 64")
        if self.max_keypoints < 1 or self.pose_max_keypoints < 1 or self.pose_max_gap < 1:
            raise ValueError("validation: keypoint counts and pose_max_gap must be >= 1")
        if min(self.w_mma, self.w_mha, self.w_pose) < 0:
            raise ValueError("validation: score weights must be >= 0")


@dataclass(frozen=True)
class TrainConfig:
    """A whole training run. ``name`` names the run folder (``runs/<name>``) and the exported weights."""

    name: str = "glfeat"
    seed: int = 0
    device: str = "auto"
    threads: int | None = None
    log_every: int = 25
    checkpoint_every: int = 250
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name:
            raise ValueError(f"name must be a non-empty folder name, got {self.name!r}")
        if self.log_every < 1 or self.checkpoint_every < 1:
            raise ValueError("log_every and checkpoint_every must be >= 1")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be >= 1 or null, got {self.threads!r}")
        for size in (self.data.homography.crop, *self.data.posed.size):
            if size % self.loss.cell:
                raise ValueError(f"crop size {size} is not a multiple of loss.cell={self.loss.cell}")

    def to_dict(self) -> dict[str, Any]:
        return _to_plain(dataclasses.asdict(self))

    def replace(self, **changes) -> TrainConfig:
        """A copy with top-level fields replaced; nested sections take dicts of their own fields."""
        return from_dict({**self.to_dict(), **_to_plain(changes)})


def _to_plain(value):
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _to_plain(dataclasses.asdict(value))
    if isinstance(value, dict):
        return {k: _to_plain(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [_to_plain(v) for v in value]
    return value


def _build(cls, data: dict[str, Any], where: str):
    if not isinstance(data, dict):
        raise ValueError(f"config section {where or 'root'} must be a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown config keys in {where or 'root'}: {unknown}; valid: {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        sub = _SECTIONS.get((cls, name))
        if sub is not None:
            kwargs[name] = value if isinstance(value, sub) else _build(sub, value, f"{where}{name}.")
        elif isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    try:
        return cls(**kwargs)
    except TypeError as exc:  # e.g. a tuple of the wrong length
        raise ValueError(f"bad config section {where or 'root'}: {exc}") from None


_SECTIONS = {
    (TrainConfig, "model"): ModelConfig,
    (TrainConfig, "data"): DataConfig,
    (TrainConfig, "loss"): LossConfig,
    (TrainConfig, "schedule"): ScheduleConfig,
    (TrainConfig, "validation"): ValidationConfig,
    (DataConfig, "homography"): HomographyConfig,
    (DataConfig, "posed"): PosedConfig,
    (DataConfig, "photometric"): PhotometricConfig,
}


def from_dict(data: dict[str, Any]) -> TrainConfig:
    """Build a :class:`TrainConfig` from a (possibly partial) nested mapping."""
    return _build(TrainConfig, dict(data), "")


def load_config(path: str | Path) -> TrainConfig:
    """Read a ``.json`` or ``.toml`` training config."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"config file {path} does not exist")
    text = path.read_text()
    if path.suffix == ".toml":
        data = tomllib.loads(text)
    elif path.suffix == ".json":
        data = json.loads(text)
    else:
        raise ValueError(f"config file {path} must be .json or .toml")
    data.pop("_comment", None)
    return from_dict(data)
