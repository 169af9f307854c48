import json
import os
import platform
import shlex
import subprocess
import sys

from typer.testing import CliRunner

import structsplat
from structsplat.runtime import allocator
from structsplat_cli.app import app

runner = CliRunner()
LINUX_WHEEL = sys.platform.startswith("linux") and platform.machine() in ("x86_64", "aarch64")


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.stdout.strip() == f"structsplat {structsplat.__version__}"


def test_help_lists_commands():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in ("info", "reconstruct"):
        assert command in result.stdout


def _info_json(monkeypatch, choice: str | None) -> dict:
    if choice is None:
        monkeypatch.delenv(allocator.ENV_CHOICE, raising=False)
    else:
        monkeypatch.setenv(allocator.ENV_CHOICE, choice)
    result = runner.invoke(app, ["info", "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def _mimalloc_mapped() -> bool:
    with open("/proc/self/maps") as f:
        return any("libmimalloc" in line for line in f)


def test_info_json_reports_versions_devices_backends(monkeypatch):
    data = _info_json(monkeypatch, None)
    assert data["structsplat"] == structsplat.__version__
    assert data["packages"]["torch"]
    assert "cpu" in data["devices"]
    backends = data["render_backends"]
    assert set(backends) == {"gsplat", "cpu", "torch"}
    assert backends["torch"]["usable"] is True
    alloc = data["allocator"]
    assert alloc["commands"] == ["reconstruct", "refine", "render", "batch", "train", "eval"]
    if sys.platform.startswith("linux"):  # what this process runs on, as the kernel has it mapped
        assert alloc["this_process"].startswith("mimalloc ") == _mimalloc_mapped()
    if not LINUX_WHEEL:
        assert alloc["heavy_commands"] == "system" and alloc["reason"] and "for_scripts" not in alloc
        return
    lib = allocator.bundled_mimalloc()  # a dependency here, so the default is to preload it
    assert alloc["heavy_commands"] == str(lib) and alloc["reason"] == ""
    # the line printed for scripts really runs a Python script on mimalloc, with its settings
    script = ("import os, sys; maps = open('/proc/self/maps').read(); "
              "print('libmimalloc' in maps, os.environ['MIMALLOC_ARENA_RESERVE'])")
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", allocator.ENV_MARKER)}
    out = subprocess.run(["sh", "-c", f"{alloc['for_scripts']} {shlex.quote(sys.executable)} -c {shlex.quote(script)}"],
                         env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", allocator.MIMALLOC_SETTINGS["MIMALLOC_ARENA_RESERVE"]]


def test_info_json_with_the_system_allocator_chosen(monkeypatch):
    alloc = _info_json(monkeypatch, "system")["allocator"]
    assert alloc["heavy_commands"] == "system" and "for_scripts" not in alloc
    assert alloc["reason"] == ("STRUCTSPLAT_ALLOCATOR=system" if sys.platform.startswith("linux")
                               else "LD_PRELOAD is Linux only")


def test_info_table():
    result = runner.invoke(app, ["info"])
    assert result.exit_code == 0, result.output
    assert "Render backends" in result.stdout
    assert "Memory allocator:" in result.stdout
    assert "torch" in result.stdout
