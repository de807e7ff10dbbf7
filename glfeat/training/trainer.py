"""The training loop: data, the policy-gradient step, Adam, the schedule, validation, checkpoints and resume.

A run folder holds:

* ``config.json``: the full :class:`TrainConfig` (what ``--config`` resolved to);
* ``manifest.json``: every training and validation file (path, size, SHA-256), the posed scenes and triplets, the
  validation set;
* ``metrics.jsonl``: one JSON object per line, ``{"type": "train", ...}`` every ``log_every`` steps (means over
  those steps) and ``{"type": "val", ...}`` at every validation (step 0, the start, included);
* ``train_state.pth``: model, optimiser, step, best score and RNG state, written atomically every
  ``checkpoint_every`` steps; a run restarted on the same folder resumes from it;
* ``best.pth``: the best model by validation score, as a GLFeat checkpoint ``GLFeat.from_pretrained`` loads;
* ``checkpoints/stepNNNNNN.pth``: the model at every validation, in the same format (to re-select later);
* ``run_info.json``: machine, versions, wall time and step rate.

Randomness per step is derived from ``(seed, step)``, so a resumed run draws the same data and keypoints as an
uninterrupted one.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from ..config import GLFeatConfig
from ..data import DATA_ENV, SHARED_WEIGHTS_ENV
from ..model import GLFeat
from .config import TrainConfig
from .data import (
    HomographyTriplets,
    PosedTriplets,
    Triplet,
    list_images,
    load_scenes,
    manifest,
    scene_names,
)
from .rewards import annotate, reinforce_loss, reward_matrix
from .sampling import MatchDistribution, calibrated, sample_keypoints, sampled_descriptors, score_logits

STATE_FILE = "train_state.pth"
BEST_FILE = "best.pth"
METRICS_FILE = "metrics.jsonl"
REVALIDATED_FILE = "best_revalidated.pth"
REVALIDATION_FILE = "revalidation.jsonl"
CHECKPOINT_DIR = "checkpoints"


# ------------------------------------------------------------------------------------------------------ model
def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} requested but CUDA is not available")
    return torch.device(name)


def alike_weights_path(cfg: TrainConfig, alike_weights: str | Path | None = None) -> Path:
    """The ALIKE-N checkpoint of an ``alike-n`` start: ``model.alike_weights`` if the config names one, else
    ``alike_weights``.

    Raises:
        ValueError: neither is given.
    """
    if cfg.model.alike_weights:
        return Path(cfg.model.alike_weights)
    if alike_weights is None:
        raise ValueError(
            "model.start='alike-n' needs the ALIKE-N checkpoint: set model.alike_weights in the config or pass "
            f"alike_weights (command line: --shared-weights DIR or ${SHARED_WEIGHTS_ENV})"
        )
    return Path(alike_weights)


def build_model(cfg: TrainConfig, alike_weights: str | Path | None = None) -> GLFeat:
    """The network at its starting point (``model.start``); ``alike_weights`` as in :func:`alike_weights_path`."""
    m = cfg.model
    if m.start == "scratch":
        torch.manual_seed(cfg.seed)
        model = GLFeat(GLFeatConfig(gem=m.gem))
        model.weights_name = "scratch"
    elif m.start == "alike-n":
        path = alike_weights_path(cfg, alike_weights)
        if not path.is_file():
            raise ValueError(f"model.start='alike-n' but the ALIKE-N weights {path} do not exist")
        sd = torch.load(path, map_location="cpu", weights_only=True)
        torch.manual_seed(cfg.seed)  # GEM's initialisation
        model = GLFeat.from_alike_state_dict(sd, gem=m.gem)
    else:
        path = Path(m.start)
        if not path.is_file():
            raise ValueError(f"model.start must be 'alike-n', 'scratch' or a checkpoint file; {path} does not exist")
        model = GLFeat.from_pretrained(path, device="cpu")
        if model.config.gem != m.gem:
            raise ValueError(f"checkpoint {path} has gem={model.config.gem} but model.gem={m.gem}")
    return model


def build_architecture(cfg: TrainConfig) -> GLFeat:
    """The network ``cfg`` trains, for loading a state dict into: the start's weights are only read where the
    architecture comes from them (a checkpoint start)."""
    if cfg.model.start in ("scratch", "alike-n"):
        return GLFeat(GLFeatConfig(gem=cfg.model.gem))
    return build_model(cfg)


def set_train_mode(model: torch.nn.Module, bn: str) -> None:
    """``model.train()``, with BatchNorm layers kept in eval mode (running statistics frozen) if ``bn == 'frozen'``."""
    model.train()
    if bn == "frozen":
        for mod in model.modules():
            if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm):
                mod.eval()


def is_adapted(name: str, cfg: TrainConfig) -> bool:
    """Whether a parameter is trained during the adaptation stage and at the full learning rate ``lr``."""
    if cfg.model.start == "scratch":
        return True
    return any(name.startswith(p) for p in cfg.schedule.adapt_modules)


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Adam:
    s = cfg.schedule
    new = [p for n, p in model.named_parameters() if is_adapted(n, cfg)]
    old = [p for n, p in model.named_parameters() if not is_adapted(n, cfg)]
    groups = [{"params": new, "lr": s.lr, "name": "adapted"}]
    if old:
        groups.append({"params": old, "lr": s.lr_pretrained, "name": "pretrained"})
    return torch.optim.Adam(groups, lr=s.lr, weight_decay=s.weight_decay)


def set_trainable(model: torch.nn.Module, cfg: TrainConfig, adapt_only: bool) -> None:
    for n, p in model.named_parameters():
        p.requires_grad_(is_adapted(n, cfg) or not adapt_only)


# --------------------------------------------------------------------------------------------------- schedule
def schedule_at(step: int, cfg: TrainConfig) -> dict:
    """θ_M, the penalty ramp and the stage at a step (see :class:`ScheduleConfig`)."""
    s = cfg.schedule
    w = s.penalty_warmup_steps
    if w > 0:
        epoch = 0 if step < w else 1 + (step - w) // s.epoch_steps
        ramp = 0.0 if epoch == 0 else (0.1 if epoch == 1 else min(1.0, 0.1 + 0.2 * epoch))
    else:
        epoch = step // s.epoch_steps
        ramp = 1.0
    theta = s.theta_start + (s.theta_end - s.theta_start) * min(1.0, epoch / s.theta_epochs)
    return {
        "epoch": epoch,
        "theta": theta,
        "ramp": ramp,
        "lambda_fp": cfg.loss.lambda_fp * ramp,
        "lambda_kp": cfg.loss.lambda_kp * ramp,
        "adapt_only": step < s.adapt_steps and cfg.model.start != "scratch",
    }


# ------------------------------------------------------------------------------------------------------- loss
def triplet_loss(
    model: GLFeat, triplet: Triplet, cfg: TrainConfig, sched: dict, generator: torch.Generator, device: torch.device
) -> tuple[torch.Tensor | None, dict]:
    """The summed policy-gradient loss over all view pairs of one triplet, and statistics.

    Descriptors are computed only at the sampled keypoints (the fast path with gradients); the dense score logits
    give the keypoint distribution.
    """
    images = triplet.images.to(device)
    levels = model.levels(images.contiguous(memory_format=torch.channels_last))
    logits = score_logits(model, levels)
    kps = sample_keypoints(logits, cfg.loss.cell, generator)
    descs = [sampled_descriptors(model, levels, b, k.xy) for b, k in enumerate(kps)]
    cells = logits.shape[1] * logits.shape[2] // cfg.loss.cell**2
    total: torch.Tensor | None = None
    stats: dict[str, float] = defaultdict(float)
    v = triplet.num_views
    for a in range(v):
        for b in range(a + 1, v):
            ka, kb = kps[a], kps[b]
            if ka.xy.shape[0] == 0 or kb.xy.shape[0] == 0:
                continue
            eps = cfg.loss.eps_homography if triplet.kind == "homography" else cfg.loss.eps_epipolar
            correct = annotate(triplet.kind, ka.xy, kb.xy, triplet.geometry[a, b], eps)
            rewards = reward_matrix(correct, cfg.loss.lambda_tp, sched["lambda_fp"])
            match = MatchDistribution(descs[a], descs[b], sched["theta"])
            loss, st = reinforce_loss(match, rewards, ka.logp, kb.logp, sched["lambda_kp"])
            total = loss if total is None else total + loss
            for key, val in st.items():
                stats[key] += val
            stats["pairs"] += 1
    stats["accepted"] = float(np.mean([k.xy.shape[0] for k in kps])) / max(cells, 1)
    stats["keypoints_per_image"] = float(np.mean([k.xy.shape[0] for k in kps]))
    return total, dict(stats)


# ---------------------------------------------------------------------------------------------------- helpers
def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)


def _comparable(config: dict) -> dict:
    """A config without the fields that may change on resume: those that do not change the training trajectory
    (the total number of steps, validation, logging and checkpoint intervals, device, threads)."""
    out = json.loads(json.dumps(config))
    out.get("schedule", {}).pop("steps", None)
    for key in ("validation", "log_every", "checkpoint_every"):
        out.pop(key, None)
    out.pop("device", None)
    out.pop("threads", None)
    return out


def _machine() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "host_cpu": cpu,
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


class MetricsLog:
    """Append-only JSON-lines log; on resume, lines from steps after the resumed one are dropped."""

    def __init__(self, path: Path, resume_step: int | None) -> None:
        self.path = path
        if resume_step is not None and path.exists():
            kept = []
            for line in path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if rec.get("step", 0) <= resume_step:
                    kept.append(line)
            path.write_text("".join(k + "\n" for k in kept))
        elif resume_step is None and path.exists():
            path.unlink()

    def write(self, record: dict) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")


def step_rng(seed: int, step: int, salt: int = 0) -> np.random.Generator:
    return np.random.default_rng([seed, step, salt])


def step_generator(seed: int, step: int, device: torch.device) -> torch.Generator:
    g = torch.Generator(device=device)
    g.manual_seed((seed * 1_000_003 + step) % (2**63))
    return g


# ------------------------------------------------------------------------------------------------------ train
@dataclass
class RunState:
    """What the steps of :meth:`Trainer.run` hand on to each other.

    Attributes:
        model, optimizer: what is trained, and how.
        log: the run's ``metrics.jsonl``.
        step: optimisation steps done.
        wall: seconds spent training and validating, over the whole run (resumes included).
        best: ``{"score", "step", "metrics"}`` of the best validation so far.
        resumed: whether the state was read from ``train_state.pth``.
        adapt_only: the stage the parameters are set up for (``None`` before the first step).
    """

    model: GLFeat
    optimizer: torch.optim.Optimizer
    log: MetricsLog | None = None
    step: int = 0
    wall: float = 0.0
    best: dict = field(default_factory=lambda: {"score": -math.inf, "step": None})
    resumed: bool = False
    adapt_only: bool | None = None


class TrainWindow:
    """Per-step statistics since the last ``train`` record; the record holds their means."""

    MEANS = ("loss", "reward", "matches", "tp", "keypoints_per_image", "accepted")

    def __init__(self) -> None:
        self.values: dict[str, list[float]] = defaultdict(list)
        self.restart_clock()

    def restart_clock(self) -> None:
        """Time the step rate from now (after a validation, which is not a training step)."""
        self.start = time.perf_counter()

    def add(self, stats: dict[str, float], kinds: list[str]) -> None:
        """One step's summed triplet statistics and the kinds of its triplets."""
        for k in self.MEANS:
            self.values[k].append(stats.get(k, 0.0) / len(kinds))
        self.values["precision"].append(stats.get("tp", 0.0) / max(stats.get("matches", 0.0), 1e-9))
        self.values["epipolar"].append(kinds.count("epipolar") / len(kinds))

    def record(self, step: int, sched: dict, wall: float) -> dict:
        """The ``train`` record of the window."""
        elapsed = time.perf_counter() - self.start
        rec = {"type": "train", "step": step, **{k: float(np.mean(v)) for k, v in self.values.items()}}
        rec.update(
            theta=sched["theta"],
            ramp=sched["ramp"],
            adapt_only=sched["adapt_only"],
            steps_per_second=len(self.values["loss"]) / max(elapsed, 1e-9),
            wall_seconds=wall,
        )
        return rec

    def reset(self) -> None:
        """Start a new window."""
        self.values = defaultdict(list)
        self.restart_clock()


class Trainer:
    """Everything a run needs; :meth:`run` trains to ``cfg.schedule.steps`` (resuming when possible).

    Args:
        cfg: the run's config.
        run_dir: the run folder (see the module docstring).
        data_root_override: the data root the config's data paths are relative to; default ``cfg.data.root``.
        alike_weights: the ALIKE-N checkpoint of an ``alike-n`` start whose config does not name one.

    Raises:
        ValueError: no data root (neither argument nor ``data.root``), or it is not a folder; the training and
            validation data are inconsistent.
    """

    def __init__(
        self,
        cfg: TrainConfig,
        run_dir: str | Path,
        data_root_override: str | Path | None = None,
        alike_weights: str | Path | None = None,
    ) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.alike_weights = alike_weights
        self.root = self._data_root(data_root_override)
        self.device = resolve_device(cfg.device)
        self.val_photos, self.train_photos = self._split_photos()
        d = cfg.data
        self.homography = (
            HomographyTriplets(self.root, self.train_photos, d.homography, d.photometric)
            if d.epipolar_fraction < 1.0
            else None
        )
        self.posed = self._posed_triplets() if d.epipolar_fraction > 0.0 else None
        from .validate import Validator

        self.validator = Validator(cfg, self.root, self.val_photos)

    def _data_root(self, override: str | Path | None) -> Path:
        root = override or self.cfg.data.root
        if root is None:
            raise ValueError(
                "no data root: pass data_root_override or set data.root in the config "
                f"(command line: --data DIR or ${DATA_ENV})"
            )
        root = Path(root)
        if not root.is_dir():
            raise ValueError(f"data root {root} does not exist (command line: --data DIR or ${DATA_ENV})")
        return root

    def _split_photos(self) -> tuple[list[str], list[str]]:
        """The validation and the training photos, which must not overlap."""
        d = self.cfg.data
        val = list_images(self.root, d.val_photo_dirs) if self.cfg.validation.pairs else []
        train = list_images(self.root, d.photo_dirs, exclude=d.val_photo_dirs)
        overlap = set(val) & set(train)
        if overlap:
            raise ValueError(f"{len(overlap)} validation photos are also training photos, e.g. {sorted(overlap)[0]}")
        return val, train

    def _posed_triplets(self) -> PosedTriplets:
        """The triplets of the training scenes (``data.train_scenes``, default all but ``data.val_scene``)."""
        d = self.cfg.data
        posed_root = self.root / d.posed_dir
        names = list(d.train_scenes) if d.train_scenes is not None else scene_names(posed_root)
        names = [n for n in names if n != d.val_scene]
        if not names:
            raise ValueError(f"data.epipolar_fraction > 0 but no training scenes under {posed_root}")
        return PosedTriplets(load_scenes(posed_root, names), d.posed, d.photometric)

    # -------------------------------------------------------------------------------------------- files
    def write_run_files(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        config = self.cfg.to_dict()
        path = self.run_dir / "config.json"
        if path.exists():
            old = json.loads(path.read_text())
            if _comparable(old) != _comparable(config):
                raise ValueError(
                    f"{self.run_dir} already holds a run with a different config; use another --run-dir "
                    "(only schedule.steps, device and threads may change on resume)"
                )
        _write_json(path, config)
        groups = {"train_photos": self.train_photos, "val_photos": self.val_photos}
        if self.posed is not None:
            groups["train_posed"] = [
                p.relative_to(self.root).as_posix()
                for sc in self.posed.scenes
                for p in (
                    *sc.image_paths,
                    *(sc.folder / "gt_dense_cameras" / (q.name + ".camera") for q in sc.image_paths),
                )
            ]
        man = manifest(self.root, groups)
        man["train_posed_triplets"] = (
            [[self.posed.scenes[si].name, list(t)] for si, t in self.posed.triplets] if self.posed else []
        )
        man["validation"] = self.validator.describe()
        man["test_set_excluded"] = "homography/ (never read by training or validation)"
        _write_json(self.run_dir / "manifest.json", man)

    # --------------------------------------------------------------------------------------------- state
    def save_state(self, model, optimizer, step: int, best: dict, wall: float) -> None:
        _atomic_save(
            {
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "step": step,
                "best": best,
                "wall_seconds": wall,
                "config": self.cfg.to_dict(),
            },
            self.run_dir / STATE_FILE,
        )

    def model_checkpoint(self, model, step: int, metrics: dict, wall: float) -> dict:
        return model.checkpoint(
            f"{self.cfg.name}-step{step}",
            step=step,
            start=self.cfg.model.start,
            validation=metrics,
            wall_seconds=wall,
        )

    # ----------------------------------------------------------------------------------------------- run
    def sample_triplet(self, step: int, index: int) -> Triplet:
        rng = step_rng(self.cfg.seed, step, index)
        use_posed = self.posed is not None and (
            self.homography is None or rng.uniform() < self.cfg.data.epipolar_fraction
        )
        return self.posed.sample(rng) if use_posed else self.homography.sample(rng)  # type: ignore[union-attr]

    def run(self, resume: bool = True, progress: bool = True) -> dict:
        """Train (or resume) to ``cfg.schedule.steps``.

        Returns:
            ``{"step", "best", "wall_seconds"}``.
        """
        self._limit_threads()
        self.write_run_files()
        state = self._start(resume)
        set_train_mode(state.model, self.cfg.model.bn)
        if not state.resumed:
            self._validate_start(state, progress)
        self._train_steps(state, progress)
        self._write_run_info(state)
        return {"step": state.step, "best": state.best, "wall_seconds": state.wall}

    def _limit_threads(self) -> None:
        if self.cfg.threads:
            torch.set_num_threads(self.cfg.threads)
            import cv2

            cv2.setNumThreads(self.cfg.threads)

    def _start(self, resume: bool) -> RunState:
        """The model at its start, or as ``train_state.pth`` left it when resuming; the metrics log to match."""
        model = build_model(self.cfg, self.alike_weights).to(self.device)
        state = RunState(model, make_optimizer(model, self.cfg))
        path = self.run_dir / STATE_FILE
        if resume and path.exists():
            self._restore(state, path)
        state.log = MetricsLog(self.run_dir / METRICS_FILE, state.step if state.resumed else None)
        return state

    def _restore(self, state: RunState, path: Path) -> None:
        saved = torch.load(path, map_location=self.device, weights_only=False)
        if _comparable(saved["config"]) != _comparable(self.cfg.to_dict()):
            raise ValueError(f"{path} was written by a different config")
        state.model.load_state_dict(saved["model"])
        state.optimizer.load_state_dict(saved["optimizer"])
        state.step, state.wall, state.best = int(saved["step"]), float(saved["wall_seconds"]), saved["best"]
        state.resumed = True

    def _validate_start(self, state: RunState, progress: bool) -> None:
        """Validate the start (step 0), which counts in the wall time, and save the state."""
        started = time.perf_counter()
        rec = self._validate(state)
        state.wall += time.perf_counter() - started
        self.save_state(state.model, state.optimizer, state.step, state.best, state.wall)
        if progress:
            print(f"[val] step 0: {_short(rec)}", file=sys.stderr, flush=True)

    def _train_steps(self, state: RunState, progress: bool) -> None:
        """Optimisation steps up to ``schedule.steps``, each followed by what is due: a ``train`` record every
        ``log_every`` steps, a validation every ``validation.every`` and the state every ``checkpoint_every`` (all
        three at the last step)."""
        from tqdm import tqdm

        cfg, total = self.cfg, self.cfg.schedule.steps
        mininterval = 1.0 if sys.stderr.isatty() else 60.0
        bar = tqdm(total=total, initial=state.step, desc=cfg.name, mininterval=mininterval, disable=not progress)
        window = TrainWindow()
        while state.step < total:
            started = time.perf_counter()
            sched = schedule_at(state.step, cfg)
            self._enter_stage(state, sched["adapt_only"])
            stats, kinds = self._optimisation_step(state, sched)
            window.add(stats, kinds)
            bar.update(1)
            if _due(state.step, cfg.log_every, total):
                self._log_train(state, window, sched, bar)
            if _due(state.step, cfg.validation.every, total):
                rec = self._validate(state)
                if progress:
                    print(f"\n[val] step {state.step}: {_short(rec)}", file=sys.stderr, flush=True)
                window.restart_clock()
            state.wall += time.perf_counter() - started
            if _due(state.step, cfg.checkpoint_every, total):
                self.save_state(state.model, state.optimizer, state.step, state.best, state.wall)
        bar.close()

    def _enter_stage(self, state: RunState, adapt_only: bool) -> None:
        """Set which parameters train when the stage (adaptation or everything) changes."""
        if adapt_only != state.adapt_only:
            state.adapt_only = adapt_only
            set_trainable(state.model, self.cfg, adapt_only)

    def _optimisation_step(self, state: RunState, sched: dict) -> tuple[dict[str, float], list[str]]:
        """One Adam step on the summed loss of ``schedule.triplets_per_step`` triplets.

        Returns:
            the triplets' summed statistics (and ``loss``) and their kinds.
        """
        cfg = self.cfg
        state.optimizer.zero_grad(set_to_none=True)
        stats: dict[str, float] = defaultdict(float)
        kinds = []
        for t in range(cfg.schedule.triplets_per_step):
            triplet = self.sample_triplet(state.step, t)
            kinds.append(triplet.kind)
            gen = step_generator(cfg.seed * 31 + t, state.step, self.device)
            loss, st = triplet_loss(state.model, triplet, cfg, sched, gen, self.device)
            if loss is not None and loss.requires_grad:
                loss.backward()
                stats["loss"] += float(loss.detach())
            for k, val in st.items():
                stats[k] += val
        if cfg.schedule.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(state.model.parameters(), cfg.schedule.grad_clip)
        state.optimizer.step()
        state.step += 1
        return stats, kinds

    @staticmethod
    def _log_train(state: RunState, window: TrainWindow, sched: dict, bar) -> None:
        """Write the window's ``train`` record and start a new window."""
        rec = window.record(state.step, sched, state.wall)
        state.log.write(rec)
        bar.set_postfix(loss=f"{rec['loss']:.3g}", reward=f"{rec['reward']:.3g}", prec=f"{rec['precision']:.2f}")
        window.reset()

    def _validate(self, state: RunState) -> dict:
        """Validate the model at the current step: write its checkpoint (and ``best.pth`` if it is the best so far)
        and a ``val`` record."""
        at = state.step
        metrics = self.validator(state.model)
        set_train_mode(state.model, self.cfg.model.bn)
        ckpt = self.model_checkpoint(state.model, at, metrics, state.wall)
        (self.run_dir / CHECKPOINT_DIR).mkdir(exist_ok=True)
        _atomic_save(ckpt, self.run_dir / CHECKPOINT_DIR / f"step{at:06d}.pth")
        # without any validation data (score NaN) there is nothing to select by: the latest model is kept
        if metrics["score"] > state.best["score"] or math.isnan(metrics["score"]):
            state.best = {"score": metrics["score"], "step": at, "metrics": metrics}
            _atomic_save(ckpt, self.run_dir / BEST_FILE)
        rec = {"type": "val", "step": at, **metrics, "wall_seconds": state.wall, "best_step": state.best["step"]}
        state.log.write(rec)
        return rec

    def _write_run_info(self, state: RunState) -> None:
        info = {"machine": _machine(), "device": str(self.device), "threads": torch.get_num_threads()}
        info.update(
            steps=state.step,
            wall_seconds=state.wall,
            overall_steps_per_second=state.step / state.wall if state.wall > 0 else None,
            best=state.best,
        )
        _write_json(self.run_dir / "run_info.json", info)


def _due(step: int, every: int, total: int) -> bool:
    """Whether something done every ``every`` steps (and at the last step) is due after ``step`` steps."""
    return step % every == 0 or step == total


def _short(rec: dict) -> str:
    keys = ("score", "hom_mma3", "hom_mha3", "hom_rep", "pose_auc10", "seconds")
    return " ".join(f"{k}={rec[k]:.4f}" for k in keys if k in rec and isinstance(rec[k], float))


def train(
    cfg: TrainConfig,
    run_dir: str | Path,
    data_root_override: str | Path | None = None,
    resume: bool = True,
    progress: bool = True,
    alike_weights: str | Path | None = None,
) -> dict:
    """Train (or resume) a run; see :class:`Trainer`."""
    return Trainer(cfg, run_dir, data_root_override, alike_weights).run(resume=resume, progress=progress)


# ----------------------------------------------------------------------------------------------------- export
def _read_jsonl(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def read_metrics(run_dir: str | Path) -> list[dict]:
    """The records of a run's ``metrics.jsonl``."""
    return _read_jsonl(Path(run_dir) / METRICS_FILE)


def read_run_config(run_dir: Path) -> TrainConfig:
    """The config of a run folder (its ``config.json``).

    Raises:
        ValueError: ``run_dir`` is not a training run folder.
    """
    cfg_path = run_dir / "config.json"
    if not cfg_path.is_file():
        raise ValueError(f"{run_dir} is not a training run folder (no config.json)")
    from .config import from_dict

    return from_dict(json.loads(cfg_path.read_text()))


class StoredModel(NamedTuple):
    """A model of a run folder, the step it was saved at and its validation metrics (``None`` if never validated)."""

    model: GLFeat
    step: int
    metrics: dict | None


def export_checkpoint(
    run_dir: str | Path,
    out: str | Path,
    which: str = "best",
    name: str | None = None,
    score_temperature: float | None = None,
) -> dict:
    """Write a run's best, last or ``step<N>`` model as a self-describing GLFeat checkpoint for
    ``GLFeat.from_pretrained``.

    The metadata holds the training config, the data manifest, the start (``alike-n`` or ``scratch``), the number of
    steps, the validation figures of the exported step and of step 0 (the start), the validation curve and the run's
    machine and wall time. The score row is calibrated by ``score_temperature`` (:func:`calibrated`; default: the
    temperature the exported checkpoint was validated with), so the shipped model is the one that was validated.

    Returns:
        the metadata written (without the state dict).
    """
    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    curve = [r for r in read_metrics(run_dir) if r.get("type") == "val"]
    stored = load_stored_model(run_dir, cfg, which, curve)
    if score_temperature is None:
        score_temperature = float((stored.metrics or {}).get("score_temperature", 1.0))
    meta = export_metadata(run_dir, cfg, stored, score_temperature, curve)
    save_export(calibrated(stored.model, score_temperature), name or cfg.name, meta, out)
    return meta


def load_stored_model(run_dir: Path, cfg: TrainConfig, which: str, curve: list[dict]) -> StoredModel:
    """The model ``which`` names: ``best``, ``revalidated``, ``step<N>`` (a validated checkpoint) or ``last`` (the
    training state, with its metrics from the validation ``curve`` if that step was validated).

    Raises:
        ValueError: ``which`` is none of these, or its file does not exist.
    """
    if which == "last":
        src = run_dir / STATE_FILE
        if not src.is_file():
            raise ValueError(f"{src} does not exist")
        state = torch.load(src, map_location="cpu", weights_only=False)
        model = build_architecture(cfg)
        model.load_state_dict(state["model"])
        step = int(state["step"])
        return StoredModel(model, step, next((r for r in reversed(curve) if r["step"] == step), None))
    src = _validated_checkpoint(run_dir, which)
    if not src.is_file():
        raise ValueError(f"{src} does not exist (no validation at that step)")
    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    return StoredModel(GLFeat.from_pretrained(src, device="cpu"), int(ckpt["step"]), ckpt.get("validation"))


def _validated_checkpoint(run_dir: Path, which: str) -> Path:
    if which == "best":
        return run_dir / BEST_FILE
    if which == "revalidated":
        return run_dir / REVALIDATED_FILE
    if which.startswith("step") and which[4:].isdigit():
        return run_dir / CHECKPOINT_DIR / f"step{int(which[4:]):06d}.pth"
    raise ValueError(f"which must be 'best', 'revalidated', 'last' or 'step<N>', got {which!r}")


def export_metadata(
    run_dir: Path, cfg: TrainConfig, stored: StoredModel, score_temperature: float, curve: list[dict]
) -> dict:
    """The metadata of an exported checkpoint (see :func:`export_checkpoint`)."""
    manifest_path = run_dir / "manifest.json"
    info_path = run_dir / "run_info.json"
    meta = {
        "steps": stored.step,
        "start": cfg.model.start,
        "score_temperature": score_temperature,
        "gem": cfg.model.gem,
        "validation": stored.metrics,
        "validation_start": next((r for r in curve if r["step"] == 0), None),
        "validation_curve": [
            {k: r.get(k) for k in ("step", "score", "hom_mma3", "hom_mha3", "hom_rep", "hom_ms", "pose_auc10")}
            for r in curve
        ],
        "revalidation": [
            {k: r.get(k) for k in ("step", "score_temperature", "score", "hom_mma3", "hom_mha3", "hom_rep", "hom_ms")}
            | {"pose_auc10": r.get("pose_auc10")}
            for r in _read_jsonl(run_dir / REVALIDATION_FILE)
        ],
        "training_config": cfg.to_dict(),
        "data_manifest": json.loads(manifest_path.read_text()) if manifest_path.exists() else None,
        "run_info": json.loads(info_path.read_text()) if info_path.exists() else None,
    }
    if cfg.model.start == "alike-n":
        meta["derived_from"] = (
            "ALIKE-N (Zhao et al., IEEE TMM 2022; github Shiaoming/ALIKE, models/alike-n.pth), BSD 3-Clause licence: "
            "the encoder and fusion layers were initialised from it"
        )
    return meta


def save_export(model: GLFeat, name: str, meta: dict, out: str | Path) -> None:
    """``model`` in eval mode as a GLFeat checkpoint named ``name`` with ``meta``, at ``out``."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.eval()
    torch.save(model.checkpoint(name, **meta), out)


# ------------------------------------------------------------------------------------------------- revalidate
def revalidate(
    run_dir: str | Path,
    temperatures: tuple[float, ...] | list[float] = (1.0,),
    data_root_override: str | Path | None = None,
    progress: bool = True,
    alike_weights: str | Path | None = None,
) -> dict:
    """Validate every stored model of a run again (step 0 rebuilt from the config, ``best.pth``, every
    ``checkpoints/step*.pth``) at each score temperature, and keep the best (step, temperature) pair.

    Writes ``revalidation.jsonl`` (one record per model and temperature) and ``best_revalidated.pth`` (the model's
    trained weights; its ``validation`` holds the winning ``score_temperature``, which export applies).
    ``alike_weights`` is only read when step 0 of an ``alike-n`` run has no stored checkpoint.

    Returns:
        ``{"best": {"step", "score_temperature", "metrics"}, "records": [...]}``.
    """
    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    if not temperatures or any(t <= 0 for t in temperatures):
        raise ValueError(f"temperatures must be positive numbers, got {temperatures!r}")
    trainer = Trainer(cfg, run_dir, data_root_override, alike_weights)
    records, best = [], {"score": -math.inf}
    log_path = run_dir / REVALIDATION_FILE
    log_path.write_text("")
    for step, path in sorted(_stored_models(run_dir).items()):
        model = build_model(cfg, alike_weights) if path is None else GLFeat.from_pretrained(path, device="cpu")
        model = model.to(trainer.device).eval()
        for t in temperatures:
            metrics = trainer.validator(model, score_temperature=t)
            rec = {"type": "reval", "step": step, "source": str(path) if path else "init", **metrics}
            records.append(rec)
            with open(log_path, "a") as f:
                f.write(json.dumps(rec) + "\n")
            if progress:
                print(f"[reval] step {step} T={t:g}: {_short(rec)}", file=sys.stderr, flush=True)
            if metrics["score"] > best["score"]:
                best = {"score": metrics["score"], "step": step, "score_temperature": t, "metrics": metrics}
                ckpt = trainer.model_checkpoint(model, step, metrics, wall=math.nan)
                _atomic_save(ckpt, run_dir / REVALIDATED_FILE)
    return {"best": best, "records": records}


def _stored_models(run_dir: Path) -> dict[int, Path | None]:
    """Step -> checkpoint of every stored model of a run (``best.pth``, ``checkpoints/step*.pth``); step 0 maps to
    ``None`` (rebuilt from the config) unless a checkpoint of it is stored."""
    stored: dict[int, Path | None] = {0: None}
    for path in [run_dir / BEST_FILE, *sorted((run_dir / CHECKPOINT_DIR).glob("step*.pth"))]:
        if path.is_file():
            stored[int(torch.load(path, map_location="cpu", weights_only=True)["step"])] = path
    return stored
