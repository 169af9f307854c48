"""``ConvNextBackbone`` (torch alone) against transformers' ``DINOv3ConvNextBackbone``: the same module."""

from __future__ import annotations

import pytest
import torch

from structsplat.models.convnext import ConvNextBackbone, ConvNextConfig

transformers = pytest.importorskip("transformers")

SIZES = [([16, 32, 64, 128], [1, 1, 2, 1]), ([24, 48, 96, 192], [1, 1, 2, 1])]


def _config(sizes, depths, **kw):
    return transformers.DINOv3ConvNextConfig(hidden_sizes=sizes, depths=depths, hidden_act="gelu",
                                             layer_norm_eps=1e-6, layer_scale_init_value=1e-6, **kw)


@pytest.mark.parametrize(("sizes", "depths"), SIZES)
def test_same_parameters_from_the_same_seed(sizes, depths):
    cfg = _config(sizes, depths, drop_path_rate=0.0)
    torch.manual_seed(3)
    theirs = transformers.DINOv3ConvNextBackbone(cfg)
    rng_theirs = torch.get_rng_state()
    torch.manual_seed(3)
    ours = ConvNextBackbone(cfg)
    assert torch.equal(torch.get_rng_state(), rng_theirs)  # what is built after draws the same numbers
    a, b = theirs.state_dict(), ours.state_dict()
    assert list(a) == list(b)
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_same_maps_bit_for_bit(dtype):
    torch.manual_seed(0)
    theirs = transformers.DINOv3ConvNextBackbone(_config(*SIZES[1])).to(dtype).eval()
    ours = ConvNextBackbone(ConvNextConfig(hidden_sizes=SIZES[1][0], depths=SIZES[1][1])).to(dtype).eval()
    ours.load_state_dict(theirs.state_dict())
    x = torch.rand(3, 3, 64, 128).to(dtype)
    with torch.no_grad():
        want = theirs(x, output_hidden_states=True).hidden_states
        got = ours(x, output_hidden_states=True).hidden_states
    assert len(got) == len(want) == 5
    assert all(torch.equal(g, w) for g, w in zip(got, want, strict=True))


def test_drop_path_in_training_only():
    torch.manual_seed(0)
    net = ConvNextBackbone(ConvNextConfig(hidden_sizes=[8, 8, 8, 8], depths=[1, 1, 1, 1], drop_path_rate=0.5))
    x = torch.rand(4, 3, 32, 32)
    with torch.no_grad():
        net.eval()
        plain = net(x).feature_maps[-1]
        assert torch.equal(net(x).feature_maps[-1], plain)
        net.train()
        assert not torch.equal(net(x).feature_maps[-1], plain)


def test_meta_device_and_config_fields():
    with torch.device("meta"):
        net = ConvNextBackbone(ConvNextConfig(hidden_sizes=[192, 384, 768, 1536], depths=[3, 3, 27, 3]))
    assert sum(p.numel() for p in net.parameters()) == 196_227_264
    assert ConvNextConfig.from_any(_config([1, 2, 3, 4], [1, 1, 1, 1])).hidden_sizes == [1, 2, 3, 4]
