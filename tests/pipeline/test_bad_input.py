"""Every bad input: one clear line naming it, exit 2 (input/usage) or 1 (failure), no traceback, no output."""

import shutil

import pytest
import torch
from safetensors.torch import save_file
from typer.testing import CliRunner

from structsplat_cli.app import app

runner = CliRunner()


def _expect(args, code, *needles, out=None):
    result = runner.invoke(app, ["reconstruct", *map(str, args)])
    assert result.exit_code == code, result.output
    err = result.stderr.strip()
    assert "Traceback" not in result.output
    assert len(err.splitlines()) == 1, err
    assert err.startswith("structsplat: error: ")
    for needle in needles:
        assert needle in err, err
    if out is not None:
        assert not out.exists()
        assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
    return err


@pytest.fixture
def out(tmp_path):
    return tmp_path / "out"


def _images(tmp_path, fox, n):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for p in sorted(fox.iterdir())[:n]:
        shutil.copy(p, folder / p.name)
    return folder


def test_missing_path(tmp_path, out, small_checkpoint):
    _expect([tmp_path / "nope", "--out", out, "--model", small_checkpoint, "-q"], 2, "nope", out=out)


def test_empty_folder(tmp_path, out, small_checkpoint):
    (tmp_path / "empty").mkdir()
    _expect([tmp_path / "empty", "--out", out, "--model", small_checkpoint, "-q"], 2, "empty", out=out)


def test_too_few_images(tmp_path, fox, out, small_checkpoint):
    folder = _images(tmp_path, fox, 1)
    _expect([folder, "--out", out, "--model", small_checkpoint, "-q"], 2, "1 usable images", "2 views", out=out)


def test_truncated_image(tmp_path, fox, out, small_checkpoint):
    folder = _images(tmp_path, fox, 3)
    victim = sorted(folder.iterdir())[1]
    victim.write_bytes(victim.read_bytes()[:2000])
    _expect([folder, "--out", out, "--model", small_checkpoint, "-q"], 2, victim.name, out=out)


def test_not_an_image_despite_its_name(tmp_path, fox, out, small_checkpoint):
    folder = _images(tmp_path, fox, 2)
    (folder / "zz_notes.jpg").write_text("this is text, not a JPEG")
    _expect([folder, "--out", out, "--model", small_checkpoint, "-q"], 2, "zz_notes.jpg", out=out)


def test_zero_length_and_unreadable_video(tmp_path, out, small_checkpoint):
    (tmp_path / "empty.mp4").write_bytes(b"")
    _expect([tmp_path / "empty.mp4", "--out", out, "--model", small_checkpoint, "-q"], 2, "empty.mp4", out=out)
    (tmp_path / "junk.mov").write_bytes(b"\x00" * 5000)
    _expect([tmp_path / "junk.mov", "--out", out, "--model", small_checkpoint, "-q"], 2, "junk.mov", out=out)


def test_video_shorter_than_views(tmp_path, apple_video, out, small_checkpoint):
    _expect([apple_video, "--out", out, "--model", small_checkpoint, "--views", 80, "-q"], 2, "apple.mp4",
            out=out)


def test_output_cannot_be_written(tmp_path, fox, small_checkpoint):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    _expect([fox, "--out", blocker / "sub", "--model", small_checkpoint, "-q"], 2, "cannot create")


def test_unknown_model_name(fox, out):
    _expect([fox, "--out", out, "--model", "structsplat-huge", "-q"], 2, "unknown model 'structsplat-huge'",
            out=out)


def test_checkpoint_missing_corrupt_or_of_another_model(tmp_path, fox, out, small_checkpoint):
    ckpt = tmp_path / "ckpt"
    shutil.copytree(small_checkpoint, ckpt)
    (ckpt / "model.safetensors").unlink()
    _expect([fox, "--out", out, "--model", ckpt, "-q"], 2, "model.safetensors", out=out)
    (ckpt / "model.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00garbage!")
    _expect([fox, "--out", out, "--model", ckpt, "-q"], 2, "not a readable safetensors file", out=out)
    save_file({"aggregator.camera_token": torch.zeros(1, 2, 1, 8)}, str(ckpt / "model.safetensors"))
    _expect([fox, "--out", out, "--model", ckpt, "-q"], 2, "keys do not fit", out=out)
    (ckpt / "structsplat.json").write_text("{not json")
    _expect([fox, "--out", out, "--model", ckpt, "-q"], 2, "not a valid structsplat checkpoint config", out=out)


def _cpu(native: bool):
    from structsplat.runtime.cpu import CpuInfo

    return lambda: CpuInfo("test CPU", "AVX512" if native else "AVX2", native, ("amx_bf16",) if native else ())


def test_out_of_memory_names_the_option_that_fits(fox, out, small_checkpoint, monkeypatch):
    import structsplat.models.inference as inference
    import structsplat.runtime.device as device
    from structsplat.models.structsplat import StructSplat

    def boom(self, images, **kwargs):
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 GiB")

    monkeypatch.setattr(StructSplat, "forward", boom)
    for module in (device, inference):  # --dtype auto's choice, the error's hint
        monkeypatch.setattr(module, "cpu_info", _cpu(native=False))  # emulated bf16: never suggested
    _expect([fox, "--out", out, "--model", small_checkpoint, "--views", 4, "-q"], 1, "out of memory",
            "running 4 views on cpu: try --low-memory or --views 2", out=out)
    for module in (device, inference):
        monkeypatch.setattr(module, "cpu_info", _cpu(native=True))
    _expect([fox, "--out", out, "--model", small_checkpoint, "--views", 4, "-q", "--dtype", "fp32"], 1,
            "out of memory", "try --low-memory, --views 2 or --dtype bf16", out=out)
    # native bf16: --dtype auto runs bf16 already, so it is not suggested again
    _expect([fox, "--out", out, "--model", small_checkpoint, "--views", 4, "-q"], 1,
            "running 4 views on cpu: try --views 2", out=out)
    _expect([fox, "--out", out, "--model", small_checkpoint, "--views", 4, "-q", "--low-memory", "--dtype", "bf16"],
            1, "running 4 views on cpu: try --views 2", out=out)
    # bf16 on the CPU decodes view by view already, so --low-memory would change nothing
    _expect([fox, "--out", out, "--model", small_checkpoint, "--views", 4, "-q", "--dtype", "bf16"],
            1, "running 4 views on cpu: try --views 2", out=out)


def test_failure_while_writing_leaves_nothing(fox, out, small_checkpoint, monkeypatch):
    import structsplat.formats.ply as ply

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ply, "write_ply", broken)  # looked up at call time by structsplat.outputs.exports
    _expect([fox, "--out", out, "--model", small_checkpoint, "-q"], 1, "No space left", out=out)


def test_offline_official_model_says_what_to_place(fox, out, monkeypatch, tmp_path):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "cache"))
    _expect([fox, "--out", out, "-q", "--model", "structsplat-dl3dv"], 2, "facebook/VGGT-1B/model.safetensors",
            "config.json", "DazzlingSun/structsplat/pytorch_model.bin", "structsplat weights download", out=out)


def test_cameras_no_reader_accepts_are_refused(fox, small_checkpoint):
    """Weights that predict a field of view past 180 degrees fail with one line, before anything is written,
    where the predicted cameras are used (with SfM's cameras the network's are not)."""
    import torch

    import structsplat
    from structsplat.errors import StructsplatError

    model = structsplat.create_model(small_checkpoint)
    fc2 = model.model.camera_head.pose_branch.fc2
    with torch.no_grad():
        fc2.weight.zero_()
        fc2.bias.copy_(torch.tensor([0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.25, 1.0, 1.0]))  # 4 iterations: FoV 4 rad
    with pytest.raises(StructsplatError, match=r"predicted camera '\w+' has focal lengths fx=-.*180 degrees"):
        structsplat.reconstruct(fox, views=2, model=model, cameras="network")
