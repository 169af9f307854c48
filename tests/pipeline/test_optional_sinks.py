"""Optional sinks that fail (the fly-through encoder, a Rerun viewer that is not there) keep the saved
scene: one line on stderr, exit code 3 (partial success), ``report.json`` lists what failed."""

import json
import socket
import warnings

import av
import pytest
import rerun as rr
from typer.testing import CliRunner

from structsplat.outputs import video
from structsplat_cli.app import app
from structsplat_cli.errors import EXIT_PARTIAL

runner = CliRunner()
SCENE_FILES = {"gaussians.ply", "scene.spz", "cameras.json", "transforms.json", "colmap", "depth", "views",
               "preview.png", "viewer.html", "report.json"}


def _break_the_encoder(monkeypatch, at_frame: int = 2) -> list[int]:
    """Fault injection: libx264 fails on frame ``at_frame`` of every video (as an external library error)."""
    failed: list[int] = []
    start = video.VideoWriter._start

    def start_then_break(writer, height, width):
        start(writer, height, width)
        real = writer._stream

        class BrokenEncoder:
            def encode(self, frame=None):
                if writer.n_written >= at_frame:
                    failed.append(writer.n_written)
                    raise av.error.ExternalError(-542398533, "Generic error in an external library")
                return real.encode(frame)

        writer._stream = BrokenEncoder()

    monkeypatch.setattr(video.VideoWriter, "_start", start_then_break)
    return failed


def _one_error_line(result) -> str:
    assert "Traceback" not in result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("structsplat: error: "), result.stderr
    return lines[0]


def _entities(rrd) -> set[str]:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return {chunk.entity_path for chunk in rr.chunk.RrdReader(rrd).stream()}


def test_flythrough_encoder_error_keeps_the_scene(tmp_path, fox, small_checkpoint, monkeypatch):
    failed = _break_the_encoder(monkeypatch)
    out = tmp_path / "fox"
    result = runner.invoke(app, ["reconstruct", str(fox), "--out", str(out), "--model", str(small_checkpoint),
                                 "--frames", "4", "--rerun", "save", "--json"])
    assert failed == [2]
    assert result.exit_code == EXIT_PARTIAL == 3, result.output
    line = _one_error_line(result)
    assert line == (f"structsplat: error: {out}: the scene is saved, but flythrough failed: {out}/flythrough.mp4: "
                    "encoding frame 2 failed ([Errno -542398533] Generic error in an external library)")
    # everything else is there and published; no video, no temporary file, no partial folder beside it
    assert {p.name for p in out.iterdir()} == SCENE_FILES | {"scene.rrd"}
    assert [p.name for p in tmp_path.iterdir()] == ["fox"]
    report = json.loads((out / "report.json").read_text())
    assert set(report["failed"]) == {"flythrough"} and "encoding frame 2 failed" in report["failed"]["flythrough"]
    assert "flythrough" not in report["outputs"] and report["outputs"]["rerun"] == "scene.rrd"
    summary = json.loads(result.stdout)  # --json still tells what was written
    assert summary["failed"] == report["failed"]
    assert set(summary["outputs"]) == set(report["outputs"])
    # the recording and the preview are made without the fly-through
    entities = _entities(out / "scene.rrd")
    assert "/world/gaussians/points" in entities and not any(e.startswith("/world/flythrough") for e in entities)
    assert (out / "preview.png").stat().st_size > 0


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.mark.slow
def test_rerun_connect_with_no_viewer_keeps_the_scene(tmp_path, fox, small_checkpoint):
    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"  # nothing listens there (rerun gives up in ~10 s)
    out = tmp_path / "fox"
    result = runner.invoke(app, ["reconstruct", str(fox), "--out", str(out), "--model", str(small_checkpoint),
                                 "--frames", "3", "--rerun", f"connect={url}", "--quiet"])
    assert result.exit_code == 3, result.output
    line = _one_error_line(result)
    assert line.startswith(f"structsplat: error: {out}: the scene is saved, but rerun failed: could not send the "
                           f"recording to the Rerun viewer at {url}")
    assert {p.name for p in out.iterdir()} == SCENE_FILES | {"flythrough.mp4"}
    report = json.loads((out / "report.json").read_text())
    assert set(report["failed"]) == {"rerun"} and "flythrough" in report["outputs"]
    assert [p.name for p in tmp_path.iterdir()] == ["fox"]


def test_batch_marks_the_input_partial_and_resumes_past_it(tmp_path, fox, small_checkpoint, monkeypatch):
    _break_the_encoder(monkeypatch, at_frame=0)
    root = tmp_path / "out"
    args = ["batch", str(fox), "--out", str(root), "--model", str(small_checkpoint), "--frames", "2", "--json"]
    result = runner.invoke(app, args)
    assert result.exit_code == 3, result.output
    line = _one_error_line(result)
    assert line.startswith(f"structsplat: error: 1 input(s) saved without an optional output, first: {root}/images: "
                           "the scene is saved, but flythrough failed:")
    (item,) = json.loads(result.stdout)["items"]
    assert item["status"] == "partial" and "encoding frame 0 failed" in item["error"]
    assert {p.name for p in (root / "images").iterdir()} == SCENE_FILES
    again = runner.invoke(app, args)  # saved, so a resume does not redo it
    assert again.exit_code == 0, again.output
    assert json.loads(again.stdout)["items"][0]["status"] == "skipped"
