"""Inputs and options are checked before the model loads: one line naming them, exit 2, nothing written.

Every test runs the CLI with model creation replaced by a spy that fails loudly, and checks that the
spy was never called and that neither the output folder nor its parent was made.
"""

import shutil

import pytest
from typer.testing import CliRunner

from structsplat_cli.app import app

runner = CliRunner()


@pytest.fixture
def out(tmp_path):
    """An output folder whose parent does not exist yet: neither may appear."""
    return tmp_path / "results" / "scene"


def _expect(args, *needles, calls, out=None, code=2):
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == code, (result.output, result.exception)
    assert "Traceback" not in result.output
    err = result.stderr.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("structsplat: error: "), err
    for needle in needles:
        assert needle in err, err
    assert calls == [], "the model was created before the error"
    if out is not None:
        assert not out.parent.exists(), "the output folder's parent was created"
    return err


def _images(tmp_path, fox, n, name="imgs"):
    folder = tmp_path / name
    folder.mkdir()
    for p in sorted(fox.iterdir())[:n]:
        shutil.copy(p, folder / p.name)
    return folder


# --- reconstruct: the input is found, read and checked first ------------------------------------

def test_missing_folder(tmp_path, out, model_calls):
    _expect(["reconstruct", tmp_path / "nope", "--out", out, "--model", "structsplat-small", "-q"],
            "nope", "no such file or folder", calls=model_calls, out=out)


def test_empty_folder(tmp_path, out, model_calls):
    (tmp_path / "empty").mkdir()
    _expect(["reconstruct", tmp_path / "empty", "--out", out, "--model", "structsplat-small", "-q"],
            "empty", "holds no images", calls=model_calls, out=out)


def test_garbage_video(tmp_path, out, model_calls):
    junk = tmp_path / "clip.mp4"
    junk.write_bytes(bytes(range(256)) * 40)
    _expect(["reconstruct", junk, "--out", out, "--model", "structsplat-small", "-q"], "clip.mp4",
            calls=model_calls, out=out)


def test_too_few_images(tmp_path, fox, out, model_calls):
    folder = _images(tmp_path, fox, 1)
    _expect(["reconstruct", folder, "--out", out, "--model", "structsplat-small", "-q"], "1 usable images",
            "2 views", calls=model_calls, out=out)


def test_chosen_image_does_not_decode(tmp_path, fox, out, model_calls):
    """A JPEG whose signature and end marker look whole but whose data does not decode."""
    folder = _images(tmp_path, fox, 2)
    victim = sorted(folder.iterdir())[1]
    data = victim.read_bytes()
    victim.write_bytes(data[:4] + b"\x00" * (len(data) - 6) + b"\xff\xd9")
    _expect(["reconstruct", folder, "--out", out, "--model", "structsplat-small", "-q"], victim.name,
            calls=model_calls, out=out)


def test_start_past_the_end_of_the_video(apple_video, out, model_calls):
    _expect(["reconstruct", apple_video, "--out", out, "--model", "structsplat-small", "--start", 100000, "-q"],
            "apple.mp4", "start=100000", calls=model_calls, out=out)


def test_seconds_on_images(fox, out, model_calls):
    _expect(["reconstruct", fox, "--out", out, "--model", "structsplat-small", "--start", "1s", "-q"],
            "seconds need a video", calls=model_calls, out=out)


# --- reconstruct: every option -----------------------------------------------------------------

BAD_OPTIONS = [
    (["--trajectory", "loop"], "--trajectory must be one of interpolate, orbit, spiral, wander, got 'loop'"),
    (["--frames", "0"], "--frames 0"),
    (["--fps", "0"], "--fps 0"),
    (["--fps", "nan"], "--fps nan"),
    (["--size", "960"], "--size '960'"),
    (["--size", "0x540"], "--size '0x540'"),
    (["--backend", "vulkan"], "--backend must be one of"),
    (["--strategy", "best"], "--strategy must be one of auto, uniform, sharp, spread, got 'best'"),
    (["--views", "0"], "--views 0"),
    (["--start", "ten"], "--start 'ten'"),
    (["--start", "-3"], "--start '-3'"),
    (["--start", "10", "--end", "5"], "--start 10 is after --end 5"),
    (["--every", "0"], "--every 0"),
    (["--min-opacity", "1.5"], "--min-opacity 1.5"),
    (["--far-percentile", "0"], "--far-percentile 0"),
    (["--far-percentile", "101"], "--far-percentile 101"),
    (["--border", "-1"], "--border -1"),
    (["--max-gaussians", "0"], "--max-gaussians 0"),
    (["--dtype", "fp16"], "--dtype fp16"),
    (["--device", "tpu"], "--device"),
    (["--rerun", "record"], "--rerun 'record'"),
    (["--rerun", "connect="], "--rerun 'connect='"),
]


@pytest.mark.parametrize(("options", "needle"), BAD_OPTIONS, ids=[" ".join(o) for o, _ in BAD_OPTIONS])
def test_bad_option(fox, out, model_calls, options, needle):
    _expect(["reconstruct", fox, "--out", out, "--model", "structsplat-small", "-q", *options], needle,
            calls=model_calls, out=out)


def test_backend_not_usable_here(fox, out, model_calls):
    from structsplat.render.probe import probe_gsplat

    if probe_gsplat().usable:
        pytest.skip("gsplat can run here")
    _expect(["reconstruct", fox, "--out", out, "--model", "structsplat-small", "-q", "--backend", "gsplat"],
            "--backend gsplat: not usable here", calls=model_calls, out=out)


def test_cuda_asked_without_cuda(fox, out, model_calls):
    import torch

    if torch.cuda.is_available():
        pytest.skip("CUDA is available")
    _expect(["reconstruct", fox, "--out", out, "--model", "structsplat-small", "-q", "--device", "cuda"],
            "--device cuda: CUDA is not available", calls=model_calls, out=out)


def _order_spies(monkeypatch, decoder_module, *model_modules) -> list[str]:
    """Record "decode" when ``decoder_module.load_views`` runs and "model" when a model is created (which
    then fails as missing weights would); returns the list the events go into."""
    import structsplat.models.presets as presets
    from structsplat.errors import CheckpointError

    events: list[str] = []
    load_views = decoder_module.load_views

    def decode(*args, **kwargs):
        events.append("decode")
        return load_views(*args, **kwargs)

    def no_weights(*args, **kwargs):
        events.append("model")
        raise CheckpointError("structsplat-small: official weights not on this machine")

    monkeypatch.setattr(decoder_module, "load_views", decode)
    for module in (presets, *model_modules):
        monkeypatch.setattr(module, "create_model", no_weights)
    return events


def test_input_is_decoded_before_the_model_and_a_model_error_leaves_no_folder(fox, out, monkeypatch):
    """The order is options, input, model; a model that cannot load leaves no output folder or parent."""
    import structsplat.pipeline as pipeline

    events = _order_spies(monkeypatch, pipeline, pipeline)
    _expect(["reconstruct", fox, "--out", out, "--model", "structsplat-small", "-q"], "weights not on this machine",
            calls=[], out=out)
    assert events == ["decode", "model"]


# --- render ------------------------------------------------------------------------------------

@pytest.mark.parametrize(("options", "needle"), [
    (["--trajectory", "loop"], "--trajectory must be one of"),
    (["--frames", "0"], "--frames 0"),
    (["--fps", "-30"], "--fps -30"),
    (["--size", "axb"], "--size 'axb'"),
    (["--backend", "vulkan"], "--backend must be one of"),
])
def test_render_checks_options_before_reading_the_scene(tmp_path, monkeypatch, options, needle):
    import structsplat.formats.scene as scene_files

    scene = tmp_path / "scene"
    scene.mkdir()
    loads = []
    monkeypatch.setattr(scene_files, "load_scene", lambda *a, **k: loads.append(a))
    _expect(["render", scene, "--flythrough", "-q", *options], needle, calls=loads)
    assert not (scene / "renders").exists()


# --- batch -------------------------------------------------------------------------------------

def test_batch_of_only_unusable_inputs_loads_no_model(tmp_path, out, model_calls):
    (tmp_path / "empty").mkdir()
    junk = tmp_path / "clip.mp4"
    junk.write_bytes(b"\x00" * 4096)
    err = _expect(["batch", tmp_path / "empty", junk, "--out", out, "--model", "structsplat-small", "-q"],
                  "empty", "holds no images", "1 more unusable", calls=model_calls, out=out)
    assert "clip.mp4" not in err  # one line: the first reason, and how many more


def test_batch_with_nothing_usable_left_to_do_loads_no_model(tmp_path, model_calls):
    """A finished scene is skipped and an unusable input is recorded as failed; the model is never made."""
    import json

    (tmp_path / "in" / "scene_a").mkdir(parents=True)
    (tmp_path / "in" / "broken.mp4").write_bytes(b"")
    root = tmp_path / "out"
    (root / "scene_a").mkdir(parents=True)
    (root / "scene_a" / "report.json").write_text("{}")
    result = runner.invoke(app, ["batch", str(tmp_path / "in" / "scene_a"), str(tmp_path / "in" / "broken.mp4"),
                                 "--out", str(root), "--model", "structsplat-small", "--json"])
    assert result.exit_code == 1, (result.output, result.exception)
    assert model_calls == []
    assert result.stderr.strip().startswith("structsplat: error: 1 input(s) failed, first:")
    items = {i["name"]: i for i in json.loads(result.stdout)["items"]}
    assert items["scene_a"]["status"] == "skipped"
    assert items["broken"]["status"] == "failed" and "broken.mp4" in items["broken"]["error"]
    assert (root / "scene_a" / "report.json").read_text() == "{}"


def test_batch_decodes_before_the_model_and_a_model_error_leaves_no_root(tmp_path, fox, monkeypatch):
    import structsplat.batch.local

    events = _order_spies(monkeypatch, structsplat.batch.local)
    root = tmp_path / "scenes"
    _expect(["batch", _images(tmp_path, fox, 2), "--out", root, "--model", "structsplat-small", "-q",
             "--workers", "0"], "weights not on this machine", calls=[])
    assert events == ["decode", "model"]
    assert not root.exists()


@pytest.mark.parametrize(("options", "needle"), [
    (["--frames", "0"], "--frames 0"),
    (["--backend", "vulkan"], "--backend must be one of"),
    (["--strategy", "best"], "--strategy must be one of"),
    (["--views", "0"], "--views 0"),
    (["--workers", "-1"], "--workers -1"),
    (["--dtype", "half"], "--dtype half"),
])
def test_batch_bad_option(fox, out, model_calls, options, needle):
    _expect(["batch", fox, "--out", out, "--model", "structsplat-small", "-q", *options], needle,
            calls=model_calls, out=out)


# --- eval --------------------------------------------------------------------------------------

@pytest.mark.parametrize(("options", "needle"), [
    (["--backend", "vulkan"], "--backend must be one of"),
    (["--target-pose-lr", "0"], "--target-pose-lr 0"),
])
def test_eval_bad_option(tmp_path, model_calls, options, needle):
    _expect(["eval", "structsplat-small", tmp_path, "--weights", tmp_path / "w.safetensors", "-q", *options],
            needle, calls=model_calls)



# --- the real entry point, in a fresh process ---------------------------------------------------

@pytest.mark.parametrize(("make", "options", "needle"), [
    ("empty", [], "holds no images"),
    ("empty", ["--frames", "0"], "--frames 0"),
])
def test_fresh_process(tmp_path, out, make, options, needle):
    """``python -m structsplat_cli`` imports the option checks before anything else; one line, exit 2."""
    import subprocess
    import sys

    (tmp_path / make).mkdir()
    # a checkpoint folder that would fail loudly, were it ever opened
    proc = subprocess.run([sys.executable, "-m", "structsplat_cli", "reconstruct", str(tmp_path / make),
                           "--out", str(out), "--model", str(tmp_path / "no-such-checkpoint"), "-q", *options],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("structsplat: error: ") and needle in lines[0], proc.stderr
    assert "no-such-checkpoint" not in proc.stderr
    assert not out.parent.exists()
