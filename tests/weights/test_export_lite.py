"""tools/export_lite.py: a lite checkpoint becomes shipped weights with a record that load_bundled accepts."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from structsplat.models import presets
from structsplat.models.presets import LITE_PRESET, create_model
from structsplat.train.checkpoint import save_training_checkpoint
from structsplat.weights.sources import sha256_file


def _run(folder: Path, model, steps: list[tuple[int, float]]) -> None:
    """A run folder with metrics records (step, steps/s) and a checkpoint at the last step."""
    folder.mkdir()
    (folder / "metrics.jsonl").write_text("".join(json.dumps({"step": s, "steps_per_s": r}) + "\n" for s, r in steps))
    save_training_checkpoint(folder, steps[-1][0], model, {}, {}, {}, preset=LITE_PRESET)


def test_a_two_stage_run_is_exported_with_both_stages_and_loads_back(tmp_path, monkeypatch, tool):
    torch.manual_seed(0)
    model = create_model(LITE_PRESET, random_init=True).model
    _run(tmp_path / "first", model, [(10, 1.0), (20, 0.5)])  # 10 s + 20 s
    # the second stage resumed at step 20; step 30 was logged twice (stopped and resumed): counted once
    _run(tmp_path / "second", model, [(30, 1.0), (40, 0.1), (30, 1.0), (40, 0.1), (50, 0.1)])
    out = tmp_path / "bundled"
    assert tool("export_lite").main([str(tmp_path / "second"), "--out", str(out), "--config", "recipes/lite/gtcam.yaml",
                         "--after", str(tmp_path / "first"), "--after-step", "20"]) == 0
    record = json.loads((out / f"{LITE_PRESET}.json").read_text())
    weights = out / f"{LITE_PRESET}.safetensors"
    assert record["sha256"] == sha256_file(weights) and record["bytes"] == weights.stat().st_size
    training = record["training"]
    assert training["step"] == 50 and training["config"] == "recipes/lite/gtcam.yaml"
    assert [s["steps"] for s in training["stages"]] == [[0, 20], [20, 50]]
    # 2 cores × (10 + 20 s, then 10 + 100 + 100 s)
    assert training["cpu_hours"] == round(2 * (30 + 210) / 3600, 2)
    assert "--resume-from RUN0/checkpoints/step_0000020" in training["command"]
    monkeypatch.setattr(presets, "BUNDLED_DIR", out)
    loaded = create_model(LITE_PRESET)
    assert loaded.sha256["model"] == record["sha256"]
    for name, value in model.state_dict().items():
        if value.is_floating_point():
            torch.testing.assert_close(loaded.model.state_dict()[name], value.half().float(), atol=0, rtol=0)
    assert tool("export_lite").main([str(tmp_path / "second"), "--out", str(out), "--after", str(tmp_path / "first")]) == 2


def test_a_chain_of_three_stages_records_each_with_the_last_ones_overrides(tmp_path, tool):
    torch.manual_seed(1)
    model = create_model(LITE_PRESET, random_init=True).model
    _run(tmp_path / "first", model, [(10, 1.0)])  # 10 s
    _run(tmp_path / "second", model, [(20, 0.5)])  # steps 10-20: 20 s
    _run(tmp_path / "third", model, [(25, 0.5), (40, 0.25)])  # steps 20-25, 25-40: 10 + 60 s
    out = tmp_path / "bundled"
    args = [str(tmp_path / "third"), "--out", str(out), "--config", "recipes/lite/gtcam.yaml",
            "--after", str(tmp_path / "first"), "--after-step", "10",
            "--after", str(tmp_path / "second"), "--after-step", "20", "--after-config", "recipes/lite/scratch.yaml",
            "--after-config", "recipes/lite/gtcam.yaml", "--overrides=--steps=40"]
    assert tool("export_lite").main(args) == 0
    training = json.loads((out / f"{LITE_PRESET}.json").read_text())["training"]
    assert [(s["config"], s["steps"]) for s in training["stages"]] == [
        ("recipes/lite/scratch.yaml", [0, 10]), ("recipes/lite/gtcam.yaml", [10, 20]),
        ("recipes/lite/gtcam.yaml", [20, 40])]
    assert training["stages"][-1]["overrides"] == "--steps=40"
    assert training["cpu_hours"] == round(2 * (10 + 20 + 70) / 3600, 2)
    command = training["command"]
    assert "--resume-from RUN0/checkpoints/step_0000010 --output_dir=RUN1 --stop_after=20" in command
    assert "--resume-from RUN1/checkpoints/step_0000020 --steps=40 --output_dir=RUN" in command
    # a config for one --after of two is refused
    assert tool("export_lite").main(args[:-5] + ["--after-config", "recipes/lite/scratch.yaml"]) == 2


def test_an_earlier_stages_overrides_are_recorded_in_its_stage_and_its_command(tmp_path, tool):
    torch.manual_seed(2)
    model = create_model(LITE_PRESET, random_init=True).model
    _run(tmp_path / "first", model, [(10, 1.0)])
    _run(tmp_path / "second", model, [(20, 0.5)])
    _run(tmp_path / "third", model, [(30, 0.5)])
    out = tmp_path / "bundled"
    base = [str(tmp_path / "third"), "--out", str(out), "--config", "recipes/lite/gtcam.yaml",
            "--after", str(tmp_path / "first"), "--after-step", "10",
            "--after", str(tmp_path / "second"), "--after-step", "20"]
    args = base + ["--after-overrides=", "--after-overrides=--steps=20 --schedule.decay_ratio=0.1",
                   "--overrides=--steps=30"]
    assert tool("export_lite").main(args) == 0
    training = json.loads((out / f"{LITE_PRESET}.json").read_text())["training"]
    assert "overrides" not in training["stages"][0]
    assert training["stages"][1]["overrides"] == "--steps=20 --schedule.decay_ratio=0.1"
    assert training["stages"][2]["overrides"] == "--steps=30"
    command = training["command"]
    assert ("--resume-from RUN0/checkpoints/step_0000010 --steps=20 --schedule.decay_ratio=0.1 "
            "--output_dir=RUN1 --stop_after=20") in command
    assert "--after RUN1 --after-step 20 --after-config recipes/lite/scratch.yaml " \
           "--after-overrides='--steps=20 --schedule.decay_ratio=0.1'" in command
    # overrides for one --after of two are refused
    assert tool("export_lite").main(base + ["--after-overrides=--steps=20"]) == 2


def test_a_run_from_shipped_weights_is_recorded_after_their_stages(tmp_path, tool):
    torch.manual_seed(3)
    model = create_model(LITE_PRESET, random_init=True).model
    _run(tmp_path / "first", model, [(10, 1.0)])  # 10 s
    _run(tmp_path / "second", model, [(20, 0.5)])  # steps 10-20: 20 s
    shipped = tmp_path / "shipped"
    assert tool("export_lite").main([str(tmp_path / "second"), "--out", str(shipped), "--after", str(tmp_path / "first"),
                                     "--after-step", "10"]) == 0
    before = json.loads((shipped / f"{LITE_PRESET}.json").read_text())
    # a new run from those weights (a fresh optimiser: its steps count from 0)
    _run(tmp_path / "fine", model, [(5, 0.5), (8, 0.25)])  # 10 + 12 s
    out = tmp_path / "bundled"
    args = [str(tmp_path / "fine"), "--out", str(out), "--config", "recipes/lite/surfaces.yaml",
            "--from-record", str(shipped / f"{LITE_PRESET}.json")]
    assert tool("export_lite").main(args) == 0
    training = json.loads((out / f"{LITE_PRESET}.json").read_text())["training"]
    assert training["step"] == 28 and training["config"] == "recipes/lite/surfaces.yaml"
    assert [s["steps"] for s in training["stages"]] == [[0, 10], [10, 20], [20, 28]]
    assert training["stages"][-1]["from_weights_sha256"] == before["sha256"]
    assert training["cpu_hours"] == round(before["training"]["cpu_hours"] + 2 * 22 / 3600, 2)
    command = training["command"]
    assert command.startswith(before["training"]["command"] + "; ")
    assert "structsplat train recipes/lite/surfaces.yaml --model.weights=START --output_dir=RUN" in command
    assert before["sha256"] in command and "--from-record START.json" in command
    # and a chain after them: the fine run, then a second one resumed from its step 8 (steps 8-12: 16 s)
    _run(tmp_path / "again", model, [(12, 0.25)])
    chain = [str(tmp_path / "again"), "--out", str(out), "--config", "recipes/lite/surfaces.yaml",
             "--from-record", str(shipped / f"{LITE_PRESET}.json"), "--after", str(tmp_path / "fine"),
             "--after-step", "8", "--after-config", "recipes/lite/surfaces.yaml", "--overrides=--steps=12"]
    assert tool("export_lite").main(chain) == 0
    training = json.loads((out / f"{LITE_PRESET}.json").read_text())["training"]
    assert training["step"] == 32
    assert [s["steps"] for s in training["stages"]] == [[0, 10], [10, 20], [20, 28], [28, 32]]
    assert training["stages"][2]["from_weights_sha256"] == before["sha256"]
    assert training["cpu_hours"] == round(before["training"]["cpu_hours"] + 2 * (22 + 16) / 3600, 2)
    command = training["command"]
    assert "structsplat train recipes/lite/surfaces.yaml --model.weights=START --output_dir=RUN0" in command
    assert "--resume-from RUN0/checkpoints/step_0000008 --steps=12 --output_dir=RUN" in command
