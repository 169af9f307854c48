"""``structsplat.train.evaluate`` still gives every name it gave before the split into ``eval_cases``,
``eval_cameras`` and ``eval_report``: the same objects, by plain imports."""

from __future__ import annotations

import structsplat.train as train_package
from structsplat.train import eval_cameras, eval_cases, eval_report, evaluate

#: the public names ``evaluate`` gave before the split
BEFORE = ("ALIGNMENTS", "CAMERA_SOURCES", "RESAMPLE_MODES", "MIN_ATE_TARGETS", "SFM_OPTIONS", "CaseResult", "EvalCase",
          "EvalReport", "HoldOut", "RefineConfig", "RefineResult", "SceneRefine", "SfmCameras", "camera_errors",
          "cases_from_data", "depth_absrel", "evaluate", "hold_out_case", "identity_rotation_error", "place_sources",
          "refine_target_poses", "register_targets", "report_json", "rotation_6d_to_matrix", "write_report")


def test_evaluate_gives_the_names_of_its_parts():
    for name in BEFORE:
        assert hasattr(evaluate, name), name
    for part in (eval_cases, eval_cameras, eval_report):
        for name in part.__all__:
            assert name in evaluate.__all__, f"{part.__name__}.{name}"
            assert getattr(evaluate, name) is getattr(part, name), f"{part.__name__}.{name}"


def test_the_lazy_names_of_the_train_package():
    # (``structsplat.train.evaluate`` itself is the submodule once imported, the function before)
    for name in ("EvalReport", "cases_from_data", "write_report"):
        assert getattr(train_package, name) is getattr(evaluate, name), name
