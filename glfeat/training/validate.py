"""Validation for checkpoint selection, on data kept out of training.

* Held-out photos as synthetic homography pairs (fixed by a seed): HPatches metrics of
  :func:`glfeat.evaluation.evaluate_pair` at 3 px (Rep, MS, MMA@3, MHA@3).
* One held-out posed scene: relative-pose AUC of :func:`glfeat.evaluation.evaluate_pose`.

Features come from inference-mode extraction (``model.extract``: NMS, top-k) and mutual-NN matching, exactly as at
test time. The real homography benchmark (``homography/``) is the test set and is never used here.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from ..evaluation import evaluate_pair, evaluate_pose, from_model
from .config import TrainConfig
from .data import validation_pairs
from .sampling import calibrated

THRESHOLD = 3.0


class Validator:
    """Builds the fixed validation set once; ``validator(model)`` returns a dict of metrics and ``score``."""

    def __init__(self, cfg: TrainConfig, root: Path, val_photos: list[str]) -> None:
        v = cfg.validation
        self.cfg = cfg
        self.pairs = (
            validation_pairs(root, val_photos, v.pairs, v.size, v.seed, cfg.data.homography, cfg.data.photometric)
            if v.pairs
            else []
        )
        self.pose_root = Path(root) / cfg.data.posed_dir
        self.scene = cfg.data.val_scene
        if self.scene is not None and not (self.pose_root / self.scene / "images").is_dir():
            raise ValueError(f"validation scene {self.scene!r} not found under {self.pose_root}")

    def describe(self) -> dict:
        """What the validation set is (for the run's manifest)."""
        return {
            "homography_pairs": [p[3] for p in self.pairs],
            "homography_size": self.cfg.validation.size,
            "seed": self.cfg.validation.seed,
            "pose_scene": self.scene,
            "pose_max_gap": self.cfg.validation.pose_max_gap,
        }

    def __call__(self, model, score_temperature: float | None = None) -> dict:
        v = self.cfg.validation
        start = time.perf_counter()
        was_training = model.training
        model.eval()
        temperature = v.score_temperature if score_temperature is None else float(score_temperature)
        trained = model
        model = calibrated(model, temperature)
        out: dict = {"score_temperature": temperature}
        try:
            if self.pairs:
                ext = from_model("val", model, max_keypoints=v.max_keypoints)
                recs = []
                for img_a, img_b, h_ab, _ in self.pairs:
                    fa, fb = ext(img_a), ext(img_b)
                    recs.append(evaluate_pair(fa, fb, ext.match(fa, fb), h_ab, threshold=THRESHOLD))
                out["hom_mma3"] = float(np.mean([r["mma"][2] for r in recs]))
                out["hom_mha3"] = float(np.mean([r["corner_error"] <= THRESHOLD for r in recs]))
                out["hom_rep"] = float(np.mean([r["rep"] for r in recs]))
                out["hom_ms"] = float(np.mean([r["ms"] for r in recs]))
                out["hom_nf"] = float(np.mean([0.5 * (r["keypoints0"] + r["keypoints1"]) for r in recs]))
                out["hom_matches"] = float(np.mean([r["matches"] for r in recs]))
            if self.scene is not None:
                ext = from_model("val", model, max_keypoints=v.pose_max_keypoints, resize=v.pose_resize)
                res = evaluate_pose(self.pose_root, [self.scene], {"val": ext}, max_gap=v.pose_max_gap)
                overall = res["methods"]["val"]["overall"]
                out["pose_auc5"] = float(overall["AUC"]["5"])
                out["pose_auc10"] = float(overall["AUC"]["10"])
                out["pose_auc20"] = float(overall["AUC"]["20"])
                out["pose_matches"] = float(overall["matches"] or 0.0)
        finally:
            trained.train(was_training)
        parts = [("hom_mma3", v.w_mma), ("hom_mha3", v.w_mha), ("pose_auc10", v.w_pose)]
        used = [(out[k], w) for k, w in parts if k in out and w > 0]
        total = sum(w for _, w in used)
        out["score"] = sum(x * w for x, w in used) / total if total > 0 else math.nan
        out["seconds"] = time.perf_counter() - start
        return out
