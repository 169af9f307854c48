import json

import torch
from safetensors.torch import save_file
from typer.testing import CliRunner

from structsplat_cli.app import app

runner = CliRunner()


FILES = ("facebook/VGGT-1B", "model.safetensors", "dinov3-convnext-large", "config.json",
         "DazzlingSun/structsplat", "pytorch_model.bin")


def test_download_offline_names_every_file_without_touching_the_network(tmp_path, monkeypatch, network_spy):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    result = runner.invoke(app, ["weights", "download", "--cache", str(tmp_path), "--quiet"])
    # HF_HUB_OFFLINE is honoured before anything else: no lookup, no connection, no huggingface_hub download
    assert not network_spy.touched
    assert result.exit_code == 1
    err = result.stderr
    assert "Traceback" not in err
    for expected in (*FILES, str(tmp_path)):
        assert expected in err


def test_download_with_the_hub_unreachable_probes_once_and_never_downloads(tmp_path, monkeypatch, network_spy,
                                                                            hub_online):
    monkeypatch.setenv("HF_ENDPOINT", "http://127.0.0.1:9")  # discard port: connection refused
    result = runner.invoke(app, ["weights", "download", "--cache", str(tmp_path), "--quiet"])
    assert result.exit_code == 1
    # offline is decided by one bounded probe of the endpoint (a metadata request through huggingface_hub's
    # client), before the first hub download (of which there is none); the other roles do not ask again
    assert network_spy.hub_calls == []
    assert [c[:2] for c in network_spy.connects] == [("127.0.0.1", 9)]
    assert network_spy.connects[0][2] is not None and network_spy.connects[0][2] <= 5.0
    assert "unreachable" in result.stderr and "Traceback" not in result.stderr
    for expected in FILES:
        assert expected in result.stderr


def test_download_of_the_gated_dinov3_says_accept_the_licence_then_log_in(tmp_path, hub_server):
    hub_server.status = 403
    hub_server.headers = {"X-Error-Code": "GatedRepo"}
    result = runner.invoke(app, ["weights", "download", "dinov3", "--cache", str(tmp_path), "--quiet"])
    assert result.exit_code == 1
    err = result.stderr
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "HTTP 403" in err and "accept the licence on the model page" in err
    assert f"{hub_server.url}/facebook/dinov3-convnext-large-pretrain-lvd1689m" in err
    assert "hf auth login" in err and "HF_TOKEN" in err
    assert [r[0] for r in hub_server.requests] == ["HEAD"]  # no download was started


def test_download_is_a_noop_when_cached(tmp_path, monkeypatch, make_hub_cache):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    snap = make_hub_cache(tmp_path, "DazzlingSun/structsplat", {"pytorch_model.bin": b"x"})
    result = runner.invoke(app, ["weights", "download", "structsplat", "--cache", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert str(snap) in result.stderr


def test_unknown_role_is_a_usage_error():
    result = runner.invoke(app, ["weights", "download", "nope"])
    assert result.exit_code == 2
    assert "unknown weights 'nope'" in result.stderr


def test_list_shows_cached_files(tmp_path, make_hub_cache):
    make_hub_cache(tmp_path, "facebook/VGGT-1B", {"model.pt": b"x" * 10})
    result = runner.invoke(app, ["weights", "list", "--cache", str(tmp_path), "--json"])
    assert result.exit_code == 0, result.output
    files = {(f["role"], f["file"]): f for f in json.loads(result.stdout)["files"]}
    assert files[("vggt", "model.pt")]["bytes"] == 10  # the .pt alternative is recognised
    assert files[("structsplat", "pytorch_model.bin")]["path"] is None


def test_verify_reports_mismatch_and_missing(tmp_path):
    save_file({"gaussian_predictor.proj.weight": torch.zeros(3)}, tmp_path / "bad.safetensors")
    result = runner.invoke(app, ["weights", "verify", "structsplat", "--path", str(tmp_path / "bad.safetensors")])
    assert result.exit_code == 1
    assert "bad.safetensors: keys do not fit" in result.stderr
    assert "Traceback" not in result.stderr
    result = runner.invoke(app, ["weights", "verify", "vggt", "--cache", str(tmp_path)])
    assert result.exit_code == 1
    assert "not in the cache" in result.stderr
