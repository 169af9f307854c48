"""One exception-to-exit-code map for every command: bad input 2, failure while running 1, saved without
an optional output 3, one line, a traceback only with --debug.

Each command is run through the CLI with one function it calls after its option checks replaced by one
that raises; the same exception must give the same exit code and the same kind of line everywhere.
"""

import errno
from pathlib import Path

import pytest
from typer.testing import CliRunner

from structsplat.errors import CheckpointError, PartialOutputError, StructsplatError
from structsplat_cli.app import app

runner = CliRunner()
FOX = Path(__file__).parents[1] / "examples" / "fox" / "images"


def _reconstruct(tmp_path, monkeypatch, raiser):
    import structsplat.pipeline as pipeline

    monkeypatch.setattr(pipeline, "load_views", raiser)
    return ["reconstruct", str(FOX), "--out", str(tmp_path / "out"), "-q"]


def _render(tmp_path, monkeypatch, raiser):
    import structsplat.formats.scene as scene_files

    monkeypatch.setattr(scene_files, "load_scene", raiser)
    (tmp_path / "scene").mkdir()
    return ["render", str(tmp_path / "scene"), "-q"]


def _batch(tmp_path, monkeypatch, raiser):
    import structsplat.batch.local
    import structsplat.models.presets as presets

    monkeypatch.setattr(presets, "create_model", lambda *a, **k: object())
    monkeypatch.setattr(structsplat.batch.local, "run_batch", raiser)
    return ["batch", str(FOX), "--out", str(tmp_path / "out"), "-q"]


def _eval(tmp_path, monkeypatch, raiser):
    import structsplat_cli.eval

    monkeypatch.setattr(structsplat_cli.eval, "_run", raiser)
    return ["eval", "structsplat-small", str(tmp_path), "-q"]


def _train(tmp_path, monkeypatch, raiser):
    import structsplat.train.config as config

    monkeypatch.setattr(config, "load_config", raiser)
    (tmp_path / "run.yaml").write_text("steps: 1\n")
    return ["train", str(tmp_path / "run.yaml"), "--quiet"]


def _weights(tmp_path, monkeypatch, raiser):
    import structsplat_cli.weights

    monkeypatch.setattr(structsplat_cli.weights, "official_cache_status", raiser)
    return ["weights", "list"]


def _info(tmp_path, monkeypatch, raiser):
    import structsplat_cli.info

    monkeypatch.setattr(structsplat_cli.info, "collect", raiser)
    return ["info"]


COMMANDS = {"reconstruct": _reconstruct, "render": _render, "batch": _batch, "eval": _eval, "train": _train,
            "weights": _weights, "info": _info}

# (exception, exit code, words the one line must hold)
MAP = [
    (ValueError("scene.json: not valid JSON"), 2, ["scene.json: not valid JSON"]),
    (FileNotFoundError("data root /x is not a folder"), 2, ["data root /x is not a folder"]),
    (StructsplatError("input.mp4: the file has no video stream"), 2, ["input.mp4: the file has no video stream"]),
    (CheckpointError("ckpt: keys do not fit"), 2, ["ckpt: keys do not fit"]),
    (OSError(errno.ENOSPC, "No space left on device"), 1, ["No space left on device"]),
    (PermissionError(errno.EACCES, "Permission denied"), 1, ["Permission denied"]),
    (MemoryError("Unable to allocate 9.00 GiB"), 1, ["out of memory", "9.00 GiB"]),
    (RuntimeError("shape mismatch\nsecond line"), 1, ["unexpected error: RuntimeError: shape mismatch", "--debug"]),
    (KeyboardInterrupt(), 1, ["interrupted"]),
    (PartialOutputError("out", {"rerun": "could not send the recording"}, {}), 3,
     ["out: the scene is saved, but rerun failed: could not send the recording"]),
]


def _raising(exc):
    def raiser(*args, **kwargs):
        raise exc

    return raiser


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize(("exc", "code", "words"), MAP, ids=[type(e).__name__ for e, _, _ in MAP])
def test_one_map_for_every_command(tmp_path, monkeypatch, command, exc, code, words):
    args = COMMANDS[command](tmp_path, monkeypatch, _raising(exc))
    result = runner.invoke(app, args)
    assert result.exit_code == code, (result.output, repr(result.exception))
    assert "Traceback" not in result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("structsplat: error: "), result.stderr
    for word in words:
        assert word in lines[0], lines[0]
    if command == "train" and isinstance(exc, KeyboardInterrupt):
        assert lines[0].endswith("interrupted; resume with --resume from the last checkpoint")
    if command == "reconstruct":
        assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("command", list(COMMANDS))
def test_debug_shows_the_traceback_then_the_line(tmp_path, monkeypatch, command):
    args = COMMANDS[command](tmp_path, monkeypatch, _raising(RuntimeError("boom")))
    quiet = runner.invoke(app, args)
    shown = runner.invoke(app, [*args, "--debug"])
    assert quiet.exit_code == shown.exit_code == 1
    assert "Traceback" not in quiet.stderr
    assert "Traceback" in shown.stderr and "RuntimeError: boom" in shown.stderr
    assert shown.stderr.strip().splitlines()[-1] == quiet.stderr.strip()

