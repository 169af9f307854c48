"""Device handling end to end: the prediction stays where the model ran, the writers take one CPU copy,
``--backend auto`` follows the tensors, and a backend that cannot render there is refused before inference.

The CPU tests stand in for CUDA with spies (a recorded ``Tensor.cpu``, a gsplat probe forced usable); the
``gpu`` tests at the end run the same path on CUDA and skip without it.
"""

from __future__ import annotations

import json
import textwrap
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from typer.testing import CliRunner

import structsplat
import structsplat.outputs.reconstruction as scene_folder
from structsplat.models.inference import run_model
from structsplat.outputs.flythrough import FlythroughOptions
from structsplat.render import resolve_backend
from structsplat.render.probe import BackendStatus
from structsplat_cli.app import app

runner = CliRunner()
HAS_CUDA = torch.cuda.is_available()
FIELDS = ("means", "quats", "scales", "opacities", "colors", "extrinsics", "intrinsics", "pose_enc", "depth",
          "depth_opacity")


@pytest.fixture
def gsplat_usable(monkeypatch):
    """The gsplat probe answers usable, as on a CUDA machine with gsplat installed."""
    import structsplat.render as render
    import structsplat.render.probe as probe

    status = BackendStatus("gsplat", True, "gsplat 1.5.3 (probe forced by the test)")
    monkeypatch.setattr(probe, "probe_gsplat", lambda: status)
    monkeypatch.setattr(render, "probe_gsplat", lambda: status)
    return status


def _refused(args, *needles, calls):
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 2, (result.output, result.exception)
    err = result.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith("structsplat: error: "), err
    for needle in needles:
        assert needle in err, err
    assert calls == [], "the work started before the error"
    return err


# --- the prediction stays where it ran -----------------------------------------------------------

class _StubNet:
    """A network whose forward returns bfloat16 maps on the input's device, like autocast on CUDA."""

    def __init__(self):
        self.moved_to = None

    def to(self, device):
        self.moved_to = device
        return self

    def to_inference(self, dtype):
        return self

    def eval(self):
        return self

    def __call__(self, images, head_views_per_chunk=8):
        shapes = {"means": (1, 5, 3), "quats": (1, 5, 4), "scales": (1, 5, 3), "opacities": (1, 5),
                  "colors": (1, 5, 3), "extrinsics": (1, 2, 3, 4), "intrinsics": (1, 2, 3, 3),
                  "pose_enc": (1, 2, 9), "depth": (1, 2, 4, 4), "depth_opacity": (1, 2, 4, 4)}
        return SimpleNamespace(**{k: torch.rand(s, device=images.device).to(torch.bfloat16)
                                  for k, s in shapes.items()})


def test_run_model_returns_float32_on_the_device_without_copying_to_the_cpu(monkeypatch):
    copies = []
    original = torch.Tensor.cpu

    def recorded(self, *args, **kwargs):
        copies.append(tuple(self.shape))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(torch.Tensor, "cpu", recorded)
    net = _StubNet()
    pred = run_model(net, torch.rand(2, 3, 4, 4), torch.device("cpu"), torch.float32, 2)
    assert copies == [], "run_model copied the prediction to the CPU"
    assert net.moved_to == torch.device("cpu")
    for name in FIELDS:
        t = getattr(pred, name)
        assert t.dtype == torch.float32 and t.device.type == "cpu" and not t.requires_grad, name


@pytest.fixture
def meta_autocast(monkeypatch):
    """``torch.autocast`` accepting the meta device (as a no-op), which it refuses."""
    import contextlib

    real = torch.autocast

    def autocast(device_type, *args, **kwargs):
        return contextlib.nullcontext() if device_type == "meta" else real(device_type, *args, **kwargs)

    monkeypatch.setattr(torch, "autocast", autocast)


@pytest.mark.parametrize("preset", ["structsplat-small", "structsplat-lite", "structsplat-dl3dv"])
def test_the_forward_stays_on_a_device_that_is_not_the_cpu(preset, meta_autocast):
    """The whole forward on the meta device (shapes only, no memory), through ``run_model``: a tensor made on
    the CPU inside the model, or a host read (``.item()``, ``float(t)``), raises there, as it would cost a
    copy or a sync on CUDA. The official 1.535 B preset is built on the meta device directly."""
    from structsplat.models.presets import create_model, get_preset
    from structsplat.models.structsplat import StructSplat

    if preset == "structsplat-dl3dv":
        with torch.device("meta"):
            net = StructSplat(get_preset(preset).config()).eval()
    else:
        net = create_model(preset, random_init=True, progress=False).model
    h, w = net.image_size
    pred = run_model(net, torch.rand(2, 3, h, w), torch.device("meta"), torch.float32, 2)
    g = net.config.head.gaussians_per_pixel
    assert pred.means.shape == (1, 2 * g * h * w, 3)
    for name in FIELDS:
        t = getattr(pred, name)
        assert t.device.type == "meta" and t.dtype == torch.float32, name


def test_reconstruction_cpu_is_itself_when_everything_is_there(fox, small_checkpoint):
    rec = structsplat.reconstruct(fox, views=2, model=structsplat.create_model(small_checkpoint))
    assert rec.cpu() is rec
    assert rec.gaussians.means.device.type == "cpu" and rec.settings["device"] == "cpu"


def test_save_writes_from_one_cpu_copy_and_renders_the_gaussians_where_they_are(tmp_path, fox, small_checkpoint,
                                                                                 monkeypatch):
    """``save`` calls ``cpu()`` once; PLY, SPZ, COLMAP, depths and cameras come from that copy, while the
    fly-through and the preview render the reconstruction's own Gaussians (on CUDA: gsplat)."""
    rec = structsplat.reconstruct(fox, views=2, model=structsplat.create_model(small_checkpoint))
    copies = []

    def cpu(self):  # a distinct copy, as it is from CUDA
        copy = replace(self, gaussians=self.gaussians.to(copy=True), cameras=self.cameras.to(copy=True),
                       depths=self.depths.clone(), views=self.views.clone())
        copies.append(copy)
        return copy

    monkeypatch.setattr(scene_folder.Reconstruction, "cpu", cpu)
    seen = {}
    write_flythrough, write_exports = scene_folder.write_flythrough, scene_folder.write_exports
    colmap = scene_folder.write_colmap_text

    def fly(path, gaussians, cameras, *args, **kwargs):
        seen["fly"], seen["fly_cameras"] = gaussians, cameras
        return write_flythrough(path, gaussians, cameras, *args, **kwargs)

    def exp(folder, gaussians, formats):
        seen["exports"] = gaussians
        return write_exports(folder, gaussians, formats)

    def col(folder, cameras, gaussians, **kwargs):
        seen["colmap"] = (cameras, gaussians)
        return colmap(folder, cameras, gaussians, **kwargs)

    monkeypatch.setattr(scene_folder, "write_flythrough", fly)
    monkeypatch.setattr(scene_folder, "write_exports", exp)
    monkeypatch.setattr(scene_folder, "write_colmap_text", col)
    paths = rec.save(tmp_path / "out", flythrough=FlythroughOptions(frames=3))
    assert len(copies) == 1, "save made more than one CPU copy"
    host = copies[0]
    assert seen["fly"] is rec.gaussians, "the fly-through did not render the reconstruction's Gaussians"
    assert seen["fly_cameras"] is host.cameras
    assert seen["exports"] is host.gaussians and seen["colmap"] == (host.cameras, host.gaussians)
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert {"write", "flythrough", "preview", "inference"} <= set(report["timings"])
    assert set(paths) >= {"gaussians", "flythrough", "preview", "depth", "colmap"}


def test_preview_without_a_video_renders_the_reconstructions_gaussians(tmp_path, fox, small_checkpoint,
                                                                        monkeypatch):
    import structsplat.outputs.flythrough as flythrough

    rec = structsplat.reconstruct(fox, views=2, model=structsplat.create_model(small_checkpoint))
    monkeypatch.setattr(scene_folder.Reconstruction, "cpu",
                        lambda self: replace(self, gaussians=self.gaussians.to(copy=True)))
    rendered = []
    render_frames = flythrough.render_frames

    def spy(gaussians, cameras, **kwargs):
        rendered.append((gaussians, kwargs.get("backend")))
        return render_frames(gaussians, cameras, **kwargs)

    monkeypatch.setattr(flythrough, "render_frames", spy)
    rec.save(tmp_path / "out", flythrough=None)
    assert len(rendered) == 1 and rendered[0][0] is rec.gaussians and rendered[0][1] == "auto"


# --- auto follows the tensors; gsplat needs a toolkit to build ------------------------------------

def test_auto_takes_gsplat_for_cuda_tensors_and_cpu_for_cpu_tensors(gsplat_usable):
    assert resolve_backend("auto", torch.device("cuda")) == "gsplat"
    assert resolve_backend("auto", torch.device("cuda", 1)) == "gsplat"
    assert resolve_backend("auto", torch.device("cpu")) == "cpu"
    assert resolve_backend("gsplat", torch.device("cpu")) == "gsplat"  # named: rasterize then says why not


def test_auto_on_cuda_without_gsplat_takes_the_torch_reference(monkeypatch):
    import structsplat.render as render

    monkeypatch.setattr(render, "probe_gsplat", lambda: BackendStatus("gsplat", False, "not installed"))
    assert resolve_backend("auto", torch.device("cuda")) == "torch"
    assert resolve_backend("auto", torch.device("cpu")) == "cpu"


@pytest.fixture
def cuda_machine(monkeypatch):
    """A machine where torch sees CUDA and gsplat 1.5.3 (the PyPI wheel, no compiled extension) is installed."""
    import structsplat.render.probe as probe

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(probe, "_module_version", lambda name: "1.5.3" if name == "gsplat" else None)
    monkeypatch.setattr(probe, "_gsplat_prebuilt", lambda: False)
    return probe


def test_gsplat_without_a_cuda_toolkit_is_not_usable_and_says_so_in_one_line(cuda_machine, monkeypatch):
    probe = cuda_machine
    monkeypatch.setattr(probe, "cuda_toolkit", lambda: None)
    status = probe.probe_gsplat.__wrapped__()
    assert not status.usable
    assert "no CUDA toolkit (nvcc)" in status.detail and "CUDA_HOME" in status.detail
    assert "\n" not in status.detail
    monkeypatch.setattr(probe, "cuda_toolkit", lambda: "/usr/local/cuda/bin/nvcc")
    assert probe.probe_gsplat.__wrapped__().usable
    monkeypatch.setattr(probe, "cuda_toolkit", lambda: None)
    monkeypatch.setattr(probe, "_gsplat_prebuilt", lambda: True)  # a source build needs no toolkit
    assert probe.probe_gsplat.__wrapped__().usable


def test_cuda_toolkit_and_prebuilt_extension_are_found_without_importing_gsplat(tmp_path, monkeypatch):
    import structsplat.render.probe as probe

    root = tmp_path / "cuda"
    (root / "bin").mkdir(parents=True)
    (root / "bin" / "nvcc").write_text("#!/bin/sh\n")
    monkeypatch.setenv("CUDA_HOME", str(root))
    assert probe.cuda_toolkit() == str(root / "bin" / "nvcc")
    site = tmp_path / "site"
    (site / "gsplat").mkdir(parents=True)
    (site / "gsplat" / "__init__.py").write_text("raise ImportError('imported by the probe')\n")
    monkeypatch.syspath_prepend(str(site))
    assert not probe._gsplat_prebuilt()
    (site / "gsplat" / "csrc.cpython-311-x86_64-linux-gnu.so").write_bytes(b"")
    assert probe._gsplat_prebuilt()


# --- an explicit backend that cannot run is refused before inference ------------------------------

def test_reconstruct_gsplat_on_the_cpu_is_refused_before_the_model(fox, tmp_path, gsplat_usable, model_calls):
    out = tmp_path / "res" / "scene"
    _refused(["reconstruct", fox, "--out", out, "--model", "structsplat-small", "-q", "--backend", "gsplat",
              "--device", "cpu"], "--backend gsplat: renders CUDA tensors only", "--device cpu", calls=model_calls)
    assert not out.parent.exists()


def test_batch_gsplat_on_the_cpu_is_refused(fox, tmp_path, gsplat_usable, model_calls):
    _refused(["batch", fox, "--out", tmp_path / "b", "--model", "structsplat-small", "-q", "--backend", "gsplat",
              "--device", "cpu"], "--backend gsplat: renders CUDA tensors only", calls=model_calls)
    assert not (tmp_path / "b").exists()


def test_eval_gsplat_on_the_cpu_is_refused(tmp_path, gsplat_usable, model_calls):
    _refused(["eval", "structsplat-small", tmp_path, "--backend", "gsplat", "--device", "cpu"],
             "--backend gsplat: renders CUDA tensors only", calls=model_calls)
    _refused(["eval", "structsplat-small", tmp_path, "--device", "tpu"], "--device 'tpu'", calls=model_calls)


def test_render_gsplat_on_the_cpu_is_refused_before_reading_the_scene(tmp_path, gsplat_usable, monkeypatch):
    import structsplat.formats.scene as scene_files

    loads = []
    monkeypatch.setattr(scene_files, "load_scene", lambda *a, **k: loads.append(a))
    scene = tmp_path / "scene"
    scene.mkdir()
    _refused(["render", scene, "-q", "--backend", "gsplat", "--device", "cpu"],
             "--backend gsplat: renders CUDA tensors only", calls=loads)
    if not HAS_CUDA:
        _refused(["render", scene, "-q", "--device", "cuda"], "--device cuda: CUDA is not available", calls=loads)


def test_render_moves_the_scene_to_the_device_and_auto_follows(tmp_path, fox, small_checkpoint, monkeypatch):
    import structsplat.outputs.flythrough as flythrough

    rec = structsplat.reconstruct(fox, views=2, model=structsplat.create_model(small_checkpoint))
    rec.save(tmp_path / "scene", flythrough=None, preview=False)
    backends = []
    rasterize = flythrough.rasterize

    def spy(means, *args, **kwargs):
        out = rasterize(means, *args, **kwargs)
        backends.append((means.device.type, out[2].backend))
        return out

    monkeypatch.setattr(flythrough, "rasterize", spy)
    result = runner.invoke(app, ["render", str(tmp_path / "scene"), "-q", "--device", "cpu"])
    assert result.exit_code == 0, (result.output, result.exception)
    assert backends and set(backends) == {("cpu", "cpu")}


def test_train_gsplat_on_the_cpu_is_refused_before_training(tmp_path, gsplat_usable, monkeypatch):
    import structsplat.train.loop as loop
    from structsplat_cli.app import app as cli

    started = []
    monkeypatch.setattr(loop, "train", lambda *a, **k: started.append(a))
    fox = Path(__file__).parents[2] / "examples" / "fox"
    cfg = tmp_path / "run.yaml"
    cfg.write_text(textwrap.dedent(f"""
        model: {{preset: structsplat-small, render_backend: gsplat}}
        data: {{roots: [{fox}], gap: 10, num_targets: 1}}
        steps: 1
        device: cpu
    """))
    result = runner.invoke(cli, ["train", str(cfg), "--quiet"])
    assert result.exit_code == 2, (result.output, result.exception)
    err = result.stderr.strip()
    assert err == ("structsplat: error: model.render_backend gsplat: renders CUDA tensors only, and device cpu "
                   "keeps the Gaussians on the CPU; use device cuda, or model.render_backend auto or cpu"), err
    assert started == []


# --- on CUDA ----------------------------------------------------------------------------------------

@pytest.mark.gpu
@pytest.mark.skipif(not HAS_CUDA, reason="needs CUDA (the CPU tests above stand in for it here)")
def test_reconstruct_on_cuda_keeps_the_prediction_there_and_writes_from_one_copy(tmp_path, fox, small_checkpoint):
    from structsplat.render.probe import probe_gsplat

    rec = structsplat.reconstruct(fox, views=2, model=structsplat.create_model(small_checkpoint), device="cuda")
    assert rec.gaussians.means.is_cuda and rec.cameras.extrinsics.is_cuda and rec.depths.is_cuda
    assert rec.views.device.type == "cpu" and rec.settings["device"].startswith("cuda")
    host = rec.cpu()
    assert host is not rec and host.gaussians.means.device.type == "cpu"
    assert torch.equal(host.gaussians.means, rec.gaussians.means.cpu())
    assert resolve_backend("auto", rec.gaussians.means.device) == ("gsplat" if probe_gsplat().usable else "torch")
    paths = rec.save(tmp_path / "out", flythrough=FlythroughOptions(frames=4))
    assert set(paths) >= {"gaussians", "flythrough", "preview"}
    assert rec.gaussians.means.is_cuda  # save did not move the caller's reconstruction


@pytest.mark.gpu
@pytest.mark.skipif(not HAS_CUDA, reason="needs CUDA")
def test_cli_reconstruct_on_cuda_with_auto_backend(tmp_path, fox, small_checkpoint):
    result = runner.invoke(app, ["reconstruct", str(fox), "--out", str(tmp_path / "o"), "--model",
                                 str(small_checkpoint), "--device", "cuda", "--frames", "4", "--quiet"])
    assert result.exit_code == 0, (result.output, result.exception)
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    assert report["settings"]["device"].startswith("cuda")
