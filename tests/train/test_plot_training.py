"""tools/plot_training.py: the records of a chain of stages, each to the step the next started from."""

from __future__ import annotations

import json
from pathlib import Path

import pytest


def _metrics(folder: Path, steps: list[int], evals: list[int]) -> Path:
    folder.mkdir()
    rows = [{"step": s, "loss": 1.0 / s, "steps_per_s": 1.0} for s in steps]
    rows += [{"step": s, "eval_psnr": 20.0 + s / 100} for s in evals]
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return folder


def test_a_chain_of_three_stages_reads_each_to_its_step_and_redone_steps_once(tmp_path, tool):
    a = _metrics(tmp_path / "a", [10, 20, 30], [20, 30])  # the next stage started from step 20
    b = _metrics(tmp_path / "b", [30, 40, 30, 40, 50], [40])  # stopped and resumed once; continued from 40
    c = _metrics(tmp_path / "c", [50, 60], [60])
    train, evals = tool("plot_training")._read(c, cores=2, after=[a, b], after_step=[20, 40])
    assert [r["step"] for r in train] == [10, 20, 30, 40, 50, 60]
    assert [r["step"] for r in evals] == [20, 40, 60]
    assert train[-1]["cpu_hours"] == 2 * 60 / 3600  # 1 step/s from 0 to 60, 2 cores
    with pytest.raises(SystemExit, match="one --after-step for each --after"):
        tool("plot_training").main([str(c), "--out", str(tmp_path / "x.png"), "--after", str(a)])
