"""recipes/lite/: the script runs the stages the bundled structsplat-lite weights record, with their
configs and overrides (every config loading is tests/train/test_losses_config.py)."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

from structsplat.train.config import load_config

ROOT = Path(__file__).resolve().parents[2]
# the record names the configs where they were when the weights were trained
FORMER = {"examples/train_lite.yaml": "recipes/lite/scratch.yaml",
          "examples/train_lite_gtcam.yaml": "recipes/lite/gtcam.yaml",
          "examples/train_lite_surfaces.yaml": "recipes/lite/surfaces.yaml"}


def test_the_recipe_script_runs_every_recorded_stage_with_its_config_and_overrides():
    record = json.loads((ROOT / "structsplat/weights/bundled/structsplat-lite.json").read_text())
    script = (ROOT / "recipes/lite/reproduce.sh").read_text()
    stages = record["training"]["stages"]
    assert len(stages) == 6
    for stage in stages:
        config = FORMER.get(stage["config"], stage["config"])
        assert (ROOT / config).is_file(), config
        assert Path(config).name in script
        for override in shlex.split(stage.get("overrides", "")):
            assert override in script, override
    for config in FORMER.values():
        load_config(ROOT / config, shlex.split("--steps=1900 --optim.lr=1.0e-4"))
