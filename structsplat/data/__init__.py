"""Datasets of scenes on disk for training and evaluation.

- :mod:`structsplat.data.scenes`: scene folders with ground-truth cameras (``read_scene``) and the
  official annotation files (``read_eval_annotations``, ``read_train_annotations``);
- :mod:`structsplat.data.sampling`: the official training view sampling and ``load_scene_views``
  (model-size images with their ground-truth cameras);
- :mod:`structsplat.data.eval_crop`: the evaluation transform (resize + centre crop to 256×256)
  and the target-view metrics after it.
"""

from structsplat.data.eval_crop import EVAL_SIZE, EvalSummary, TargetMetrics, eval_crop, target_metrics
from structsplat.data.sampling import (
    OFFICIAL_GAP,
    OFFICIAL_NUM_SOURCES,
    OFFICIAL_NUM_TARGETS,
    Views,
    ViewSample,
    load_scene_views,
    load_views,
    sample_training_views,
    step_rng,
    views_for_entry,
)
from structsplat.data.scenes import (
    EvalEntry,
    Scene,
    TrainEntry,
    read_eval_annotations,
    read_scene,
    read_train_annotations,
    write_eval_annotations,
)

__all__ = [
    "EVAL_SIZE",
    "OFFICIAL_GAP",
    "OFFICIAL_NUM_SOURCES",
    "OFFICIAL_NUM_TARGETS",
    "EvalEntry",
    "EvalSummary",
    "Scene",
    "TargetMetrics",
    "TrainEntry",
    "ViewSample",
    "Views",
    "eval_crop",
    "load_scene_views",
    "load_views",
    "read_eval_annotations",
    "read_scene",
    "read_train_annotations",
    "sample_training_views",
    "step_rng",
    "target_metrics",
    "views_for_entry",
    "write_eval_annotations",
]
