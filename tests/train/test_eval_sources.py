"""``eval --sources N``: evaluation cases with N sources ``gap`` frames apart and the targets spread
between the first and the last; two sources give the frames of the official spacing."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from structsplat.data.sampling import ViewSample, evaluation_views, spread_targets, target_offsets
from structsplat.data.synthetic import SyntheticConfig
from structsplat.train.eval_cases import cases_from_data
from structsplat_cli.app import app

ROOT = Path(__file__).resolve().parents[2]
FOX = ROOT / "examples/fox"
DTU = ROOT / "tests/fixtures/scenes/dtu_scan24"  # 12 frames
WEIGHTS = ROOT / "tests/fixtures/structsplat_small/weights.safetensors"


def test_two_sources_give_the_official_frames():
    for gap in range(1, 30):
        for k in range(0, gap):
            assert evaluation_views(gap, k) == ViewSample((0, gap), target_offsets(gap, k))
            assert evaluation_views(gap, k, 2) == ViewSample((0, gap), target_offsets(gap, k))
    # The case builders: the default and num_sources=2 are the frames of (0, g) and round(i·g/(T+1)),
    # g the gap clamped to the scene.
    for root, gap, k in ((DTU, 6, 3), (DTU, 20, 2), (FOX, 10, 4), (FOX, 10, 2)):
        (default,) = cases_from_data([root], gap=gap, num_targets=k)
        (two,) = cases_from_data([root], gap=gap, num_targets=k, num_sources=2)
        g = min(gap, len(default.scene) - 1)
        assert default.views == two.views == ViewSample((0, g), target_offsets(g, k))
    (clamped,) = cases_from_data([DTU], gap=20, num_targets=2, num_sources=2)
    assert clamped.views.sources == (0, 11) and clamped.views.targets == (4, 7)
    syn = SyntheticConfig(size=(112, 196))
    for case, seed in zip(cases_from_data(["synthetic:1000000+3"], gap=10, num_targets=0, synthetic=syn),
                          range(1000000, 1000003), strict=True):
        assert case.views == ViewSample((0, 10), target_offsets(10, 2 + seed % 3))


def test_four_sources_and_targets_strictly_between_never_on_a_source():
    for gap in range(2, 12):
        for k in range(1, 3 * gap - 3 + 1):  # 3·gap − 1 frames inside, 2 of them sources
            v = evaluation_views(gap, k, 4)
            assert v.sources == (0, gap, 2 * gap, 3 * gap)
            assert len(v.targets) == k == len(set(v.targets))
            assert list(v.targets) == sorted(v.targets)
            assert all(0 < t < 3 * gap for t in v.targets)
            assert not set(v.targets) & set(v.sources)
    # Evenly spread: round(i·30/5) for 4 targets on sources 0, 10, 20, 30 (none lands on a source).
    assert evaluation_views(10, 4, 4).targets == (6, 12, 18, 24)
    # Positions on a source move to the nearest free frame (the earlier of two): 2, 4, 6, 8, 10 with
    # sources 0, 4, 8, 12 -> 4 to 3, 8 to 7.
    assert evaluation_views(4, 5, 4).targets == (2, 3, 6, 7, 10)
    assert spread_targets((0, 1, 2, 3), 0) == ()
    # Too few free frames between the first and the last source: one clear line.
    with pytest.raises(ValueError, match="leave 3 free frames") as err:
        evaluation_views(2, 4, 4)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="at least 2 sources"):
        evaluation_views(10, 4, 1)


def test_case_builder_takes_num_sources():
    (case,) = cases_from_data([DTU], gap=3, num_targets=4, num_sources=4)
    assert case.views.sources == (0, 3, 6, 9)
    assert len(case.views.targets) == 4 and all(0 < t < 9 and t % 3 for t in case.views.targets)
    (clamped,) = cases_from_data([DTU], gap=10, num_targets=2, num_sources=4)  # 12 frames: gap 11 // 3 = 3
    assert clamped.views.sources == (0, 3, 6, 9)
    syn = SyntheticConfig(size=(112, 196))
    (s3,) = cases_from_data(["synthetic:1000000+1"], gap=10, num_targets=3, num_sources=3, synthetic=syn)
    assert s3.views.sources == (0, 10, 20) and s3.views.targets == (5, 9, 15)  # 10 moves to 9
    with pytest.raises(ValueError, match="need 31 frames"):
        cases_from_data(["synthetic:1000000+1"], gap=10, num_targets=3, num_sources=4, synthetic=syn)
    with pytest.raises(ValueError, match="at least 2 sources"):
        cases_from_data([DTU], num_sources=1)


def test_cli_sources_option(monkeypatch):
    res = CliRunner().invoke(app, ["eval", "structsplat-small", str(DTU), "--sources", "1"])
    assert res.exit_code == 2
    assert res.output.strip() == "structsplat: error: --sources 1: give at least 2 sources"
    import structsplat.train.eval_cases

    seen = {}

    def stop(*args, **kwargs):
        seen.update(kwargs)
        raise ValueError("stopped after the cases")

    monkeypatch.setattr(structsplat.train.eval_cases, "cases_from_data", stop)
    base = ["eval", "structsplat-small", str(DTU), "--weights", str(WEIGHTS), "-q"]
    res = CliRunner().invoke(app, [*base, "--sources", "4", "--gap", "3"])
    assert res.exit_code == 2 and "stopped after the cases" in res.output
    assert seen["num_sources"] == 4 and seen["gap"] == 3 and seen["num_targets"] == 4
    res = CliRunner().invoke(app, base)
    assert res.exit_code == 2 and seen["num_sources"] == 2
    res = CliRunner().invoke(app, ["eval", "--help"])
    assert "--sources" in res.output
