"""``load_reconstruction`` reads back what ``Reconstruction.save`` wrote: Gaussians, cameras, views, depths and
the report's frames, model and settings; a missing depth map reads as zeros, a missing view or report fails."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from structsplat.errors import StructsplatError
from structsplat.inputs.frames import Frame
from structsplat.pipeline import Reconstruction, load_reconstruction
from structsplat.types import Cameras, Gaussians

H, W = 12, 16


def _reconstruction(root: Path) -> Reconstruction:
    g = torch.Generator().manual_seed(0)
    n = 40
    gaussians = Gaussians(means=torch.randn(n, 3, generator=g) + torch.tensor([0.0, 0.0, 4.0]),
                          quats=torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=1),
                          scales=torch.rand(n, 3, generator=g) * 0.1 + 0.01,
                          opacities=torch.rand(n, generator=g) * 0.9 + 0.05, colors=torch.rand(n, 3, generator=g))
    extrinsics = torch.eye(4)[:3].repeat(2, 1, 1)
    extrinsics[1, 0, 3] = 0.5
    intrinsics = torch.tensor([[20.0, 0.0, 8.0], [0.0, 21.0, 6.0], [0.0, 0.0, 1.0]]).repeat(2, 1, 1)
    cameras = Cameras(extrinsics, intrinsics, W, H, ["a", "b"], ["source", "source"])
    frames = [Frame(source=root / "a.jpg", index=0, timestamp=None, name="a", reason="first"),
              Frame(source=root / "b.jpg", index=1, timestamp=None, name="b", reason="spread", score=0.25)]
    return Reconstruction(gaussians=gaussians, cameras=cameras, depths=torch.rand(2, H, W, generator=g) + 1.0,
                          views=torch.rand(2, 3, H, W, generator=g), frames=frames, model="structsplat-lite",
                          transposed=True, settings={"views": 2, "strategy": "auto"})


def test_a_saved_reconstruction_reads_back(tmp_path):
    rec = _reconstruction(tmp_path)
    rec.save(tmp_path / "scene", flythrough=None, preview=False, viewer=False, colmap=False, export=("ply",))
    back = load_reconstruction(tmp_path / "scene")
    assert back.frames == rec.frames and back.model == rec.model and back.transposed
    assert back.settings == rec.settings and back.timings == {} and back.frame_source is None
    for name in ("means", "quats", "scales", "opacities", "colors"):
        torch.testing.assert_close(getattr(back.gaussians, name), getattr(rec.gaussians, name))
    assert back.cameras.names == ["a", "b"] and (back.cameras.width, back.cameras.height) == (W, H)
    torch.testing.assert_close(back.cameras.extrinsics, rec.cameras.extrinsics)
    torch.testing.assert_close(back.cameras.intrinsics, rec.cameras.intrinsics)
    assert torch.equal(back.depths, rec.depths)  # .npy keeps float32 exactly
    assert back.views.shape == rec.views.shape
    torch.testing.assert_close(back.views, rec.views, atol=0.5 / 255 + 1e-6, rtol=0)  # 8-bit PNG

    (tmp_path / "scene" / "depth" / "b.npy").unlink()
    assert torch.equal(load_reconstruction(tmp_path / "scene").depths[1], torch.zeros(H, W))
    (tmp_path / "scene" / "views" / "a.png").unlink()
    with pytest.raises(StructsplatError, match="a.png: the view is missing"):
        load_reconstruction(tmp_path / "scene")
    (tmp_path / "scene" / "report.json").unlink()
    with pytest.raises(StructsplatError, match="report.json: not found"):
        load_reconstruction(tmp_path / "scene")
    with pytest.raises(StructsplatError, match="not a scene folder"):
        load_reconstruction(tmp_path / "nothing")
