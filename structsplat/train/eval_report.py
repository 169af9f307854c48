"""The evaluation's report: each case's numbers (:class:`CaseResult`), all cases and their means
(:class:`EvalReport`), and the files ``structsplat eval --out`` writes (:func:`write_report`: ``metrics.csv``,
``metrics.json``).

:func:`structsplat.train.evaluate.evaluate` makes the report; how the numbers are made is the doc of
:mod:`structsplat.train.evaluate`.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from structsplat.data.eval_crop import EvalSummary
from structsplat.runtime.atomic import write_json_atomic
from structsplat.train.eval_cases import SkippedCase

__all__ = ["CaseResult", "EvalReport", "report_json", "write_report"]


@dataclass
class CaseResult:
    """Numbers of one case (means over its targets).

    Args:
        name: case name
        sources: source frame names [S]
        targets: target frame names [T]
        psnr: mean PSNR in dB
        ssim: mean SSIM
        lpips: mean LPIPS, or None when unavailable
        ate_rot_deg: ATE rotation of the target cameras in degrees (Sim(3) fitted on all cameras of
            the case, see :mod:`structsplat.train.evaluate`), or None with < 3 targets
        ate_pos: ATE position of the target cameras in ground-truth units (the same fit), or None
            with < 3 targets
        refine_loss: refinement loss before and after, or None without refinement [2]
        rot_err_deg: mean geodesic rotation error of the target cameras in degrees
        trans_err_rel: mean target centre error after a scale fit, as a fraction of the scene size
            (median true source depth, or the source baseline without depth; see
            :func:`~structsplat.train.eval_cameras.camera_errors`)
        depth_absrel: source depth AbsRel (median-scaled) over pixels that see a surface (synthetic:
            the sky dome left out, as real benchmarks have no depth there), or None without ground-truth depth
        depth_absrel_all: the same over every pixel, the dome at its drawn radius, or None without
            ground-truth depth
        nearest_psnr: PSNR of the nearest source shown at each target (baseline); in a hold-out case the
            better PSNR of the two input frames nearest in index to each registered target
        nearest_ssim: SSIM of that baseline (hold-out: of the input frame with the better PSNR)
        rot_identity_deg: the rotation error a model would have that predicts no rotation at all
            (every target as the first source; see
            :func:`~structsplat.train.eval_cameras.identity_rotation_error`): the baseline for ``rot_err_deg``
        cameras: the camera source the case used ("network" or "sfm")
        targets_registered: with ``sfm`` cameras, the targets registered against the sources' SfM
            (the others keep the alignment's camera; in a hold-out case they are skipped, and the
            metrics are those of the registered targets); None otherwise
        holdout: a hold-out case's record: ``every``, ``inputs`` and ``sfm_frames`` (counts),
            ``sfm_registered``, ``view_reasons`` [S], ``skipped`` (the targets that did not register),
            ``inliers`` per target [T], ``rot_err_deg`` per registered target against the ground truth
            (None without it) [T_reg] and ``seconds`` per stage (``sfm``, ``model``, ``register``,
            ``render``); None otherwise
    """

    name: str
    sources: list[str]
    targets: list[str]
    psnr: float
    ssim: float
    lpips: float | None
    ate_rot_deg: float | None = None
    ate_pos: float | None = None
    refine_loss: list[float] | None = None
    rot_err_deg: float | None = None
    trans_err_rel: float | None = None
    depth_absrel: float | None = None
    nearest_psnr: float | None = None
    nearest_ssim: float | None = None
    rot_identity_deg: float | None = None
    depth_absrel_all: float | None = None
    cameras: str = "network"
    targets_registered: int | None = None
    holdout: dict[str, Any] | None = None


@dataclass
class EvalReport:
    """All cases and their means.

    Args:
        cases: per-case results [K]
        summary: means over cases (``psnr``, ``ssim``, ``lpips`` (None if unavailable), ATE)
        settings: how the numbers were made (alignment, refinement, sizes, LPIPS)
        skipped: the cases its data could not score, with why; in no figure [J]
    """

    cases: list[CaseResult]
    summary: dict[str, Any]
    settings: dict[str, Any] = field(default_factory=dict)
    skipped: list[SkippedCase] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"summary": self.summary, "settings": self.settings, "cases": [asdict(c) for c in self.cases],
                "skipped": [asdict(c) for c in self.skipped]}


def _totals(summary: EvalSummary, results: list[CaseResult], cameras: str) -> dict:
    """The report's totals: the metric means, the means of the per-case figures (None where a case has none)
    and, with SfM cameras, how many cases and targets SfM placed."""
    totals = summary.summary()
    for key in ("ate_rot_deg", "ate_pos", "rot_err_deg", "trans_err_rel", "depth_absrel", "depth_absrel_all",
                "nearest_psnr", "nearest_ssim", "rot_identity_deg"):
        values = [getattr(r, key) for r in results]
        totals[key] = None if any(v is None for v in values) else sum(values) / len(values)
    if cameras in ("sfm", "auto"):  # hold-out cases included
        on = [r for r in results if r.cameras == "sfm"]
        totals["cases_sfm"] = len(on)
        totals["targets_registered"] = sum(r.targets_registered or 0 for r in on)
        totals["targets_sfm"] = sum(len(r.targets) for r in on)
    return totals


_CSV_FIELDS = ("name", "sources", "targets", "psnr", "ssim", "lpips", "ate_rot_deg", "ate_pos", "rot_err_deg",
               "trans_err_rel", "depth_absrel", "depth_absrel_all", "nearest_psnr", "nearest_ssim", "rot_identity_deg",
               "cameras", "targets_registered")


def write_report(report: EvalReport, folder: str | os.PathLike[str]) -> tuple[Path, Path]:
    """Write ``metrics.csv`` (one row per case) and ``metrics.json`` (summary, settings, cases).

    Args:
        report: the evaluation report
        folder: output folder (created)

    Returns:
        (csv path, json path)
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    csv_path = folder / "metrics.csv"
    tmp = csv_path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(_CSV_FIELDS)
        for c in report.cases:
            row = asdict(c)
            writer.writerow(["" if row[k] is None else (" ".join(row[k]) if isinstance(row[k], list) else row[k])
                             for k in _CSV_FIELDS])
    os.replace(tmp, csv_path)
    json_path = write_json_atomic(folder / "metrics.json", report.to_dict(), indent=2)
    return csv_path, Path(json_path)


def report_json(report: EvalReport) -> str:
    """The report as JSON text (what ``metrics.json`` holds)."""
    return json.dumps(report.to_dict(), indent=2)
