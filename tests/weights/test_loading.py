import os
import pickle
import random

import pytest
import torch
from safetensors.torch import save_file

from structsplat.errors import CheckpointError
from structsplat.weights.loading import (
    compare_keys,
    count_parameters,
    load_into,
    load_state_dict,
    manifest_shapes,
)


def _state():
    return {"a.weight": torch.randn(3, 4), "a.bias": torch.randn(3), "b.weight": torch.randn(2, 3)}


def test_safetensors_and_torch_files_load_the_same(tmp_path):
    state = _state()
    save_file(state, tmp_path / "w.safetensors")
    torch.save(state, tmp_path / "w.pt")
    torch.save({"state_dict": state, "epoch": 3}, tmp_path / "wrapped.bin")
    for name in ("w.safetensors", "w.pt", "wrapped.bin"):
        loaded = load_state_dict(tmp_path / name)
        assert set(loaded) == set(state)
        for k in state:
            assert torch.equal(loaded[k], state[k])


def test_prefix_filter_and_strip(tmp_path):
    torch.save(_state(), tmp_path / "w.pt")
    loaded = load_state_dict(tmp_path / "w.pt", prefix="a.", strip_prefix=True)
    assert set(loaded) == {"weight", "bias"}
    with pytest.raises(CheckpointError, match="no tensors with prefix 'zzz.'"):
        load_state_dict(tmp_path / "w.pt", prefix="zzz.")


class _Evil:
    """Unpickling this would run a shell command that creates a marker file."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_malicious_pickle_is_refused_and_never_executed(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "pytorch_model.bin"
    with open(path, "wb") as f:
        pickle.dump({"weight": _Evil(marker)}, f)
    with pytest.raises(CheckpointError, match=r"refused: loading it would unpickle code \(posix.system\)"):
        load_state_dict(path)
    assert not marker.exists()
    # the same payload inside torch's zip container
    torch.save({"weight": torch.zeros(1), "evil": _Evil(marker)}, tmp_path / "model.pt")
    with pytest.raises(CheckpointError, match=r"model\.pt: refused"):
        load_state_dict(tmp_path / "model.pt")
    assert not marker.exists()


def test_missing_empty_and_corrupt_files(tmp_path):
    with pytest.raises(CheckpointError, match="checkpoint file not found"):
        load_state_dict(tmp_path / "nope.safetensors")
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="empty.pt: checkpoint file is empty"):
        load_state_dict(tmp_path / "empty.pt")
    (tmp_path / "bad.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all")
    with pytest.raises(CheckpointError, match="bad.safetensors: not a readable safetensors file"):
        load_state_dict(tmp_path / "bad.safetensors")
    save_file(_state(), tmp_path / "trunc.safetensors")
    data = (tmp_path / "trunc.safetensors").read_bytes()
    (tmp_path / "trunc.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="trunc.safetensors"):
        load_state_dict(tmp_path / "trunc.safetensors")
    rng = random.Random(0)
    for i in range(20):  # garbage of many shapes: every one is a clean CheckpointError
        (tmp_path / f"junk{i}.bin").write_bytes(bytes(rng.randrange(256) for _ in range(200 + 50 * i)))
        with pytest.raises(CheckpointError, match=f"junk{i}.bin: not a readable torch checkpoint"):
            load_state_dict(tmp_path / f"junk{i}.bin")


def test_key_report_names_checkpoint_and_first_keys():
    expected = {f"layer.{i}.weight": (4, 4) for i in range(10)}
    found = {f"layer.{i}.weight": torch.zeros(4, 4) for i in range(3, 10)}
    found["layer.9.weight"] = torch.zeros(4, 5)
    found["extra.bias"] = torch.zeros(1)
    report = compare_keys(expected, found, "ckpt.safetensors")
    assert not report.ok
    assert report.missing == ["layer.0.weight", "layer.1.weight", "layer.2.weight"]
    assert report.unexpected == ["extra.bias"]
    assert report.mismatched == [("layer.9.weight", (4, 4), (4, 5))]
    msg = report.message()
    assert msg.startswith("ckpt.safetensors: keys do not fit")
    assert "3 missing (layer.0.weight, layer.1.weight, layer.2.weight)" in msg
    assert "layer.9.weight: expected [4, 4], found [4, 5]" in msg
    many = compare_keys({f"k{i}": (1,) for i in range(20)}, {}, "x").message(limit=2)
    assert "k0, k1, … 18 more" in many


def test_load_into_is_strict_and_assigns():
    module = torch.nn.Linear(4, 3)
    state = {"weight": torch.randn(3, 4), "bias": torch.randn(3)}
    load_into(module, state, "lin.pt")
    assert module.weight.data_ptr() == state["weight"].data_ptr()  # adopted, not copied
    with pytest.raises(CheckpointError, match=r"lin.pt: keys do not fit: 1 missing \(bias\)"):
        load_into(torch.nn.Linear(4, 3), {"weight": torch.randn(3, 4)}, "lin.pt")


def test_meta_model_takes_checkpoint_tensors_without_copy(tmp_path):
    save_file({"weight": torch.randn(3, 4), "bias": torch.randn(3)}, tmp_path / "w.safetensors")
    with torch.device("meta"):
        module = torch.nn.Linear(4, 3)
    state = load_state_dict(tmp_path / "w.safetensors")
    load_into(module, state, "w.safetensors")
    assert module.weight.device.type == "cpu"
    assert torch.equal(module.weight, state["weight"])


def test_bundled_manifest_counts_match_the_official_models():
    vggt = manifest_shapes("vggt_1b")
    assert count_parameters(vggt, "aggregator.") == 909_112_320
    assert count_parameters(vggt, "camera_head.") == 216_174_610
    gp = manifest_shapes("structsplat_dl3dv")
    assert len(gp) == 101
    assert count_parameters(gp) == 213_492_244
