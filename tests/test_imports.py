"""Which heavy modules the light paths import (docs/benchmarks.md, "Start-up"): modules, never times.

Each case runs in a fresh interpreter, which prints its ``sys.modules`` at the end. The bundled
``structsplat-lite`` model never needs transformers (its ConvNeXt is ``structsplat.models.convnext``),
and a reconstruction from photos without ``--rerun``, Ray or a video needs neither rerun, Ray nor PyAV.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOX = ROOT / "examples" / "fox" / "images"
#: Never imported by a plain reconstruction with the bundled model (torch._dynamo: a meta-device build
#: that draws with normal_ imports it, about a second).
NEVER = ("transformers", "rerun", "ray", "torch._dynamo")
#: Only imported where used: a video (PyAV), a fly-through render (numba), structure from motion (pycolmap).
WHERE_USED = ("av", "numba", "pycolmap", "scipy", "sympy")


def _modules(code: str, tmp_path: Path) -> set[str]:
    script = code + "\nimport json as _j, sys as _s\nprint('MODULES=' + _j.dumps(sorted(_s.modules)))\n"
    env = {**os.environ, "STRUCTSPLAT_ALLOCATOR": "system"}
    done = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    line = next(x for x in done.stdout.splitlines() if x.startswith("MODULES="))
    return set(json.loads(line.removeprefix("MODULES=")))


def _absent(modules: set[str], names) -> list[str]:
    return [n for n in names if n in modules]


def test_import_structsplat_imports_no_torch(tmp_path):
    mods = _modules("import structsplat", tmp_path)
    assert "torch" not in mods and "numpy" not in mods
    assert not _absent(mods, NEVER + WHERE_USED)


def test_cli_help_imports_no_torch(tmp_path):
    code = ("import sys\nsys.argv = ['structsplat', '--help']\nfrom structsplat_cli.main import main\n"
            "try:\n    main()\nexcept SystemExit:\n    pass\n")
    mods = _modules(code, tmp_path)
    assert "structsplat_cli.reconstruct" in mods
    assert "torch" not in mods and "numpy" not in mods and "cv2" not in mods
    assert not _absent(mods, NEVER + WHERE_USED)


def test_a_heavy_command_re_runs_before_typer_is_imported(tmp_path):
    """The process that re-runs itself under the allocator imports neither typer nor the commands (the re-run
    imports them): ``os.execve`` is replaced by a print of ``sys.modules`` at the moment of the re-run."""
    from structsplat.runtime.allocator import preload_library

    if preload_library({})[0] is None:
        pytest.skip("no allocator to preload here (not Linux, or cmeel-mimalloc missing)")
    code = ("import json, os, sys\n"
            "def execve(path, argv, env):\n"
            "    print('MODULES=' + json.dumps(sorted(sys.modules)), flush=True)\n"
            "    os._exit(0)\n"
            "os.execve = execve\n"
            "sys.argv = ['structsplat', 'reconstruct', 'photos', '--out', 'out']\n"
            "from structsplat_cli.main import main\nmain()\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("STRUCTSPLAT_ALLOCATOR")}
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=600)
    line = next((x for x in done.stdout.splitlines() if x.startswith("MODULES=")), None)
    assert line is not None, f"no re-run: {done.stderr[-2000:]}"
    mods = set(json.loads(line.removeprefix("MODULES=")))
    assert "structsplat.runtime.allocator" in mods
    assert not _absent(mods, ("typer", "click", "rich", "structsplat_cli.app", "structsplat_cli.reconstruct",
                              "torch", "numpy"))


def test_the_start_up_imports_run_with_the_collector_paused(tmp_path):
    """A heavy command imports torch (the pipeline) and typer (the app) with the cyclic garbage collector
    off, turns it on again after them, and freezes what is alive when the command ends, before the
    interpreter's exit: a frozen object is in no generation ``gc.get_objects`` walks
    (structsplat_cli/main.py, structsplat_cli/startup.py)."""
    code = ("import gc, sys\nseen = {}\n"
            "class Spy:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name in ('typer', 'torch'):\n            seen.setdefault(name, gc.isenabled())\n"
            "sys.meta_path.insert(0, Spy())\n"
            "import structsplat_cli.startup as st\nreal, late = st.freeze_for_exit, []\n"
            "def spy():\n    late.append({'made by the command': []})\n    real()\n"
            "st.freeze_for_exit = spy\n"
            "sys.argv = ['structsplat', 'reconstruct', '--help']\nfrom structsplat_cli.main import main\n"
            "try:\n    main()\nexcept SystemExit:\n    pass\n"
            "walked = len(late) != 1 or any(o is late[0] for o in gc.get_objects())\n"
            "print('SEEN=' + repr((seen, gc.isenabled(), walked)))\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "STRUCTSPLAT_ALLOCATOR": "system"})
    assert done.returncode == 0, done.stderr[-3000:]
    line = next(x for x in done.stdout.splitlines() if x.startswith("SEEN="))
    assert line == "SEEN=({'torch': False, 'typer': False}, True, False)"  # the pipeline first, then the app


def test_pipeline_imports_no_heavy_module(tmp_path):
    mods = _modules("import structsplat\nstructsplat.reconstruct\nimport structsplat.pipeline", tmp_path)
    assert "torch" in mods and "structsplat.models.semantic" in mods
    assert not _absent(mods, NEVER + WHERE_USED)
    assert "cv2" in mods  # structsplat.cameras imports cv2 before pycolmap (their zlib clash)


def test_building_the_bundled_model_imports_no_transformers(tmp_path):
    mods = _modules("import structsplat\nstructsplat.create_model('structsplat-lite')", tmp_path)
    assert not _absent(mods, NEVER + WHERE_USED)


@pytest.mark.slow
def test_plain_reconstruct_with_the_bundled_model(tmp_path):
    code = (f"import structsplat\nrec = structsplat.reconstruct({str(FOX)!r}, views=2, model='structsplat-lite', "
            f"cameras='network')\nrec.save({str(tmp_path / 'out')!r}, flythrough=None)\n")
    mods = _modules(code, tmp_path)
    assert (tmp_path / "out" / "gaussians.ply").is_file()
    assert not _absent(mods, NEVER + ("av", "pycolmap"))  # numba renders the preview: used


def test_the_optimizer_preload_imports_what_the_first_optimizer_would(tmp_path):
    code = ("import sys, torch\nfrom structsplat.refine.loop import preload_optimizer\n"
            "assert 'torch._dynamo' not in sys.modules\nt = preload_optimizer()\nt.join(600)\n"
            "assert not t.is_alive() and t.daemon\n")
    assert "torch._dynamo" in _modules(code, tmp_path)


@pytest.mark.parametrize(("kwargs", "preloads"), [
    ({}, True),  # the bundled model, SfM cameras: refined by default
    ({"refine": "off"}, False),
    ({"cameras": "network"}, False),  # auto: only the views have cameras
    ({"cameras": "network", "refine": 20}, True),  # asked: the views are fitted
    ({"model": "structsplat-dl3dv", "refine": "auto"}, False),  # auto keeps the official model as it is
])
def test_reconstruct_preloads_the_optimizer_only_where_it_may_refine(monkeypatch, kwargs, preloads):
    """The preload starts before the frames are decoded, and only where the refinement may run."""
    import structsplat.pipeline as pipeline
    from structsplat.models.presets import LITE_PRESET

    events = []

    class Stop(Exception):
        pass

    def decode(*args, **kw):
        events.append("decode")
        raise Stop

    def load(model, weights, reporter, timings):
        return type("Loaded", (), {"name": model})()

    monkeypatch.setattr(pipeline, "preload_optimizer", lambda: events.append("preload"))
    monkeypatch.setattr(pipeline, "_decode_views", decode)
    monkeypatch.setattr(pipeline, "_load_model", load)
    monkeypatch.setattr(pipeline, "auto_view_limit", lambda *a: 8)
    with pytest.raises(Stop):
        pipeline.reconstruct(FOX, **{"model": LITE_PRESET, **kwargs})
    assert events == (["preload", "decode"] if preloads else ["decode"])
