import json

from typer.testing import CliRunner

import structsplat
from structsplat_cli.main import app

runner = CliRunner()


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.stdout.strip() == f"structsplat {structsplat.__version__}"


def test_help_lists_commands():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in ("info", "reconstruct"):
        assert command in result.stdout


def test_info_json_reports_versions_devices_backends():
    result = runner.invoke(app, ["info", "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["structsplat"] == structsplat.__version__
    assert data["packages"]["torch"]
    assert "cpu" in data["devices"]
    backends = data["render_backends"]
    assert set(backends) == {"gsplat", "cpu", "torch"}
    assert backends["torch"]["usable"] is True
    alloc = data["allocator"]
    assert alloc["this_process"] == "system" or alloc["this_process"].startswith("mimalloc ")
    if alloc["heavy_commands"] != "system":  # the preload line scripts can copy names that library
        assert alloc["for_scripts"].startswith(f"LD_PRELOAD={alloc['heavy_commands']}")
    else:
        assert alloc["reason"]


def test_info_table():
    result = runner.invoke(app, ["info"])
    assert result.exit_code == 0, result.output
    assert "Render backends" in result.stdout
    assert "Memory allocator:" in result.stdout
    assert "torch" in result.stdout
