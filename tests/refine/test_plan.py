"""What ``--refine`` means for a reconstruction (``refine_plan``) and how many frames are held back."""

from __future__ import annotations

import pytest
import torch

from structsplat.refine import RefineFrames
from structsplat.refine.scene import AUTO_STEPS, default_validation, refine_plan


def test_auto_refines_the_lite_model_only_and_only_with_frames_to_validate_on():
    assert refine_plan("auto", "structsplat-lite", 12).steps == AUTO_STEPS
    assert refine_plan("auto", "structsplat-lite", 12, seconds=5.0).seconds == 5.0
    official = refine_plan("auto", "structsplat-dl3dv", 12)
    assert official.steps is None and "as the paper has it" in official.reason
    two = refine_plan("auto", "structsplat-lite", 2)
    assert two.steps is None and "fewer than 3" in two.reason


def test_off_and_counts():
    assert refine_plan("off", "structsplat-lite", 12).steps is None
    assert refine_plan(0, "structsplat-lite", 12).steps is None
    asked = refine_plan(25, "structsplat-dl3dv", 2, seconds=3.0)
    assert (asked.steps, asked.seconds) == (25, 3.0)
    with pytest.raises(ValueError, match="step count"):
        refine_plan(-1, "structsplat-lite", 12)


@pytest.mark.parametrize(("frames", "views", "held"), [(2, 2, 0), (3, 2, 0), (4, 2, 1), (11, 2, 1), (12, 2, 2)])
def test_frames_held_back(frames, views, held):
    fr = RefineFrames(torch.zeros(frames, 3, 4, 4), torch.zeros(frames, 3, 4), torch.eye(3).expand(frames, 3, 3),
                      [f"f{i}" for i in range(frames)], ["fit"] * frames, views=[i < views for i in range(frames)])
    assert default_validation(fr) == held
