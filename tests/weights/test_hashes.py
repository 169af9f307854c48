"""Pinned sha256 sums of the official files (``weights verify``) and the hash cache behind report.json."""

import hashlib
import json
import os
import re
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

import structsplat
from structsplat.weights import hashes
from structsplat.weights.hashes import NOT_PINNED, file_sha256
from structsplat.weights.sources import OFFICIAL
from structsplat.weights.verify import verify_file
from structsplat_cli.app import app

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[2]
SMALL = ROOT / "tests" / "fixtures" / "structsplat_small"
DECODER = "DazzlingSun/structsplat/pytorch_model.bin"


@pytest.fixture
def hash_calls(monkeypatch):
    """Every file the hash cache had to read, in order (the real hash still runs)."""
    calls: list[Path] = []
    real = hashes.sha256_file

    def spy(path, *args, **kwargs):
        calls.append(Path(path))
        return real(path, *args, **kwargs)

    monkeypatch.setattr(hashes, "sha256_file", spy)
    return calls


@pytest.fixture
def cache_file(tmp_path, monkeypatch):
    monkeypatch.setenv("STRUCTSPLAT_CACHE", str(tmp_path / "structsplat-cache"))
    return tmp_path / "structsplat-cache" / hashes.HASH_CACHE_NAME


# ------------------------------------------------------------------------------------------ hash cache
def test_a_second_hash_does_not_read_the_file_and_a_changed_file_is_read_again(tmp_path, cache_file, hash_calls):
    weights = tmp_path / "w.bin"
    weights.write_bytes(b"a" * 1000)
    want = hashlib.sha256(b"a" * 1000).hexdigest()
    assert file_sha256(weights) == want
    assert file_sha256(weights) == want
    assert hash_calls == [weights]  # read once
    entry = json.loads(cache_file.read_text())["files"][str(weights.resolve())]
    assert entry == {"size": 1000, "mtime_ns": weights.stat().st_mtime_ns, "sha256": want}
    assert sorted(p.name for p in cache_file.parent.iterdir()) == [cache_file.name]  # no temporary left

    st = weights.stat()
    os.utime(weights, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))  # touched: same bytes, new mtime
    assert file_sha256(weights) == want and len(hash_calls) == 2

    weights.write_bytes(b"b" * 1000)  # same size, new content
    os.utime(weights, ns=(st.st_atime_ns, st.st_mtime_ns + 2_000_000))
    assert file_sha256(weights) == hashlib.sha256(b"b" * 1000).hexdigest() and len(hash_calls) == 3
    weights.write_bytes(b"b" * 999)  # another size
    assert file_sha256(weights) == hashlib.sha256(b"b" * 999).hexdigest() and len(hash_calls) == 4
    assert file_sha256(weights, refresh=True) and len(hash_calls) == 5  # verify's way: always read


def test_a_link_is_cached_under_its_target(tmp_path, cache_file, hash_calls):
    (tmp_path / "blob").write_bytes(b"x" * 10)
    (tmp_path / "link.bin").symlink_to(tmp_path / "blob")
    assert file_sha256(tmp_path / "link.bin") == file_sha256(tmp_path / "blob")
    assert hash_calls == [(tmp_path / "blob").resolve()]


def test_a_broken_or_unwritable_cache_costs_a_hash_and_nothing_else(tmp_path, monkeypatch, hash_calls):
    weights = tmp_path / "w.bin"
    weights.write_bytes(b"abc")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / hashes.HASH_CACHE_NAME).write_text("{not json")
    monkeypatch.setenv("STRUCTSPLAT_CACHE", str(broken))
    assert file_sha256(weights) == hashlib.sha256(b"abc").hexdigest()
    assert json.loads((broken / hashes.HASH_CACHE_NAME).read_text())["format"] == 1  # rewritten whole
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    monkeypatch.setenv("STRUCTSPLAT_CACHE", str(blocked / "sub"))  # cannot be created
    assert file_sha256(weights) == hashlib.sha256(b"abc").hexdigest()
    assert len(hash_calls) == 2


def test_report_json_hashes_a_checkpoint_once_then_again_when_it_changes(tmp_path, cache_file, hash_calls):
    from structsplat.models.presets import create_model, save_checkpoint

    model = create_model("structsplat-small", weights=SMALL / "weights.safetensors").model
    ckpt = save_checkpoint(model, tmp_path / "ckpt", preset="structsplat-small")
    weights = ckpt / "model.safetensors"
    loaded = create_model(ckpt)
    fox = ROOT / "examples" / "fox"

    def run(name):
        rec = structsplat.reconstruct(fox, views=2, model=loaded)
        rec.save(tmp_path / name, flythrough=None, preview=False, colmap=False, depth=False)
        return json.loads((tmp_path / name / "report.json").read_text())["weights"]["model"]

    first, second = run("a"), run("b")
    assert first["sha256"] == second["sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()
    assert hash_calls.count(weights.resolve()) == 1  # the second run did not read the weights again
    st = weights.stat()
    os.utime(weights, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    assert run("c")["sha256"] == first["sha256"]
    assert hash_calls.count(weights.resolve()) == 2


# -------------------------------------------------------------------------------------------- pinned sums
def test_the_shipped_pins_name_every_official_weight_file_and_pin_only_real_sums():
    shipped = hashes._shipped_pins()
    wanted = {f"{spec.repo_id}/{name}" for spec in OFFICIAL.values() for name in (*spec.files, *spec.alternatives)
              if not name.endswith(".json")}
    assert set(shipped) == wanted
    for name, sha in shipped.items():
        assert sha is None or re.fullmatch(r"[0-9a-f]{64}", sha), name


def test_the_official_file_is_known_by_its_name(tmp_path):
    assert hashes.official_name("vggt", tmp_path / "model.pt") == "facebook/VGGT-1B/model.pt"
    assert hashes.official_name("vggt", tmp_path / "model.safetensors") == "facebook/VGGT-1B/model.safetensors"
    assert hashes.official_name("structsplat", tmp_path / "decoder.bin") == DECODER  # a renamed copy, by suffix
    assert hashes.official_name("custom", tmp_path / "model.pt") is None


@pytest.fixture
def decoder_file(tmp_path, monkeypatch):
    """A stand-in decoder file, checked against a stand-in manifest of its own shapes."""
    path = tmp_path / "pytorch_model.bin"
    torch.save({"gaussian_predictor.proj.weight": torch.arange(6.0).view(2, 3)}, path)
    import structsplat.weights.verify as verify

    monkeypatch.setattr(verify, "manifest_shapes", lambda section: {"gaussian_predictor.proj.weight": (2, 3)})
    return path


def _verify(path):
    return runner.invoke(app, ["weights", "verify", "structsplat", "--path", str(path)])


def test_verify_a_pinned_file_that_matches_is_ok(decoder_file, monkeypatch):
    digest = hashlib.sha256(decoder_file.read_bytes()).hexdigest()
    monkeypatch.setattr(hashes, "official_pins", lambda: {DECODER: digest})
    result = _verify(decoder_file)
    assert result.exit_code == 0, result.output
    assert "keys ok, sha256 ok (pinned)" in result.stdout


def test_verify_a_pinned_file_that_differs_fails_in_one_line(decoder_file, monkeypatch):
    monkeypatch.setattr(hashes, "official_pins", lambda: {DECODER: "0" * 64})
    result = _verify(decoder_file)
    assert result.exit_code == 1
    err = result.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    digest = hashlib.sha256(decoder_file.read_bytes()).hexdigest()
    assert f"pytorch_model.bin: sha256 {digest} is not the pinned {'0' * 64} of {DECODER}" in err
    assert "sha256 MISMATCH (pinned)" in result.stdout


def test_verify_an_unpinned_official_file_says_so_instead_of_ok(decoder_file):
    assert hashes.official_pins().get(DECODER) is None  # nothing is pinned for it in the shipped file
    result = _verify(decoder_file)
    assert result.exit_code == 0, result.output
    assert f"keys ok, {NOT_PINNED}; shapes checked" in result.stdout
    assert "sha256 ok" not in result.stdout
    data = json.loads(runner.invoke(app, ["weights", "verify", "structsplat", "--path", str(decoder_file),
                                          "--json"]).stdout)
    (entry,) = data["files"]
    assert entry["official"] == DECODER and entry["sha256_pinned"] is None and entry["sha256_pin_ok"] is None
    assert entry["sha256_status"].startswith(NOT_PINNED)


def test_an_unpinned_file_in_the_hub_cache_still_has_the_download_record_checked(tmp_path, make_hub_cache,
                                                                                  decoder_file):
    data = decoder_file.read_bytes()
    snap = make_hub_cache(tmp_path / "hub", "DazzlingSun/structsplat", {"pytorch_model.bin": data})
    res = verify_file(snap / "pytorch_model.bin", "structsplat")
    assert res.ok and res.pin_ok is None and res.cache_ok is True
    assert res.sha_status() == f"{NOT_PINNED}; shapes checked; matches the sum the hub cache recorded"
    (snap / "pytorch_model.bin").resolve().write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    res = verify_file(snap / "pytorch_model.bin", "structsplat")
    assert not res.ok and res.sha_status() == "sha256 MISMATCH (hub cache record)"
    assert "the hub cache recorded at download" in res.sha_problems()[0]
