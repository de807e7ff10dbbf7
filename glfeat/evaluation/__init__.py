"""Benchmarks of the paper's Section III: HPatches homography metrics and relative-pose AUC.

Importable for checkpoint selection during training::

    from glfeat.evaluation import evaluate_hpatches, from_model
    res = evaluate_hpatches(root, {"ckpt": from_model("ckpt", model, max_keypoints=5000)}, threshold=3)
    res["methods"]["ckpt"]["overall"]["MMA@t"]

Command line: ``python -m glfeat.evaluation {hpatches,pose} --help``.
"""

from .baselines import (
    ALIKE_METHODS,
    METHODS,
    Extractor,
    as_extractor,
    build_extractor,
    build_extractors,
    from_model,
    limit_keypoints,
)
from .hpatches import (
    corner_error,
    estimate_homography,
    evaluate_hpatches,
    evaluate_pair,
    find_sequences,
    format_hpatches_table,
    load_sequence,
    match_errors,
    matching_score,
    mma_curve,
    repeatability,
    warp_points,
)
from .pose import (
    estimate_relative_pose,
    evaluate_pose,
    find_scenes,
    format_pose_table,
    load_scene,
    pose_auc,
    read_camera,
    relative_pose,
    rotation_error,
    translation_error,
)

__all__ = [
    "ALIKE_METHODS",
    "METHODS",
    "Extractor",
    "as_extractor",
    "build_extractor",
    "build_extractors",
    "corner_error",
    "estimate_homography",
    "estimate_relative_pose",
    "evaluate_hpatches",
    "evaluate_pair",
    "evaluate_pose",
    "find_scenes",
    "find_sequences",
    "format_hpatches_table",
    "format_pose_table",
    "from_model",
    "limit_keypoints",
    "load_scene",
    "load_sequence",
    "match_errors",
    "matching_score",
    "mma_curve",
    "pose_auc",
    "read_camera",
    "relative_pose",
    "repeatability",
    "rotation_error",
    "translation_error",
    "warp_points",
]
