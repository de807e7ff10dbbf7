"""Training GLFeat with the paper's scheme (Section II-B, after DISK): probabilistic keypoints and matches, rewards
from epipolar (posed scenes) or homography (photos) annotation, and the policy gradient of the expected reward.

Run ``python -m glfeat.training --config configs/<name>.json`` (or ``glfeat train ...``); export a run's best model
with ``python -m glfeat.training export runs/<name> --out glfeat/weights/glfeat.pth``.
"""

from .config import TrainConfig, from_dict, load_config
from .rewards import (
    annotate,
    epipolar_correct,
    fundamental_from_cameras,
    homography_correct,
    reinforce_loss,
    reward_matrix,
)
from .sampling import Keypoints, MatchDistribution, calibrated, sample_keypoints, sampled_descriptors, score_logits
from .trainer import Trainer, export_checkpoint, revalidate, train

__all__ = [
    "Keypoints",
    "MatchDistribution",
    "TrainConfig",
    "Trainer",
    "annotate",
    "calibrated",
    "epipolar_correct",
    "export_checkpoint",
    "from_dict",
    "fundamental_from_cameras",
    "homography_correct",
    "load_config",
    "reinforce_loss",
    "revalidate",
    "reward_matrix",
    "sample_keypoints",
    "sampled_descriptors",
    "score_logits",
    "train",
]
