"""The default fly-through size: the views' own, scaled by a whole factor when they are small."""

from __future__ import annotations

import av
import torch

from structsplat.outputs.flythrough import FlythroughOptions, default_size, write_flythrough
from structsplat.types import Cameras, Gaussians


def test_small_views_get_a_whole_factor_and_large_ones_their_size():
    assert default_size(196, 112) == (392, 224)
    assert default_size(112, 196) == (224, 392)
    assert default_size(518, 294) == (518, 294)
    assert default_size(98, 56) == (392, 224)


def test_a_small_model_writes_a_video_at_the_scaled_size(tmp_path):
    n = 500
    g = torch.Generator().manual_seed(0)
    means = torch.randn(n, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 3.0])
    gauss = Gaussians(means, torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
                      torch.full((n, 3), 0.05), torch.full((n,), 0.8), torch.rand(n, 3, generator=g))
    k = torch.tensor([[100.0, 0, 98], [0, 100.0, 56], [0, 0, 1]])
    ext = torch.eye(3, 4).repeat(2, 1, 1)
    ext[1, 0, 3] = -0.2
    cams = Cameras(ext, k.repeat(2, 1, 1), 196, 112)
    path, path_cams = write_flythrough(tmp_path / "f.mp4", gauss, cams, FlythroughOptions(frames=4, backend="torch"))
    assert (path_cams.width, path_cams.height) == (392, 224)
    with av.open(str(path)) as c:
        frame = next(c.decode(video=0))
    assert (frame.width, frame.height) == (392, 224)
    explicit = write_flythrough(tmp_path / "g.mp4", gauss, cams, FlythroughOptions(frames=2, size=(196, 112),
                                                                                    backend="torch"))[1]
    assert (explicit.width, explicit.height) == (196, 112)
