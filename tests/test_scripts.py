"""The scripts of ``tools/`` and ``bench/`` still import: a module moved or renamed in the package breaks a
script nobody runs in the suite otherwise (``tools/viewer/compare.py`` once lost ``test_viewer``).

Each script is loaded as a module (its ``main`` not run) in one fresh interpreter, from the repository root
as its docstring runs it; importing one starts nothing (no browser, no cluster, no model).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.relative_to(REPO).as_posix() for p in [*REPO.glob("tools/**/*.py"), *REPO.glob("bench/*.py")]
                 if "node_modules" not in p.parts)


def test_every_script_of_tools_and_bench_imports():
    assert "tools/viewer/compare.py" in SCRIPTS and "bench/startup.py" in SCRIPTS
    code = textwrap.dedent("""
        import importlib.util, json, sys, traceback
        failed = {}
        for path in sys.argv[1:]:
            name = "script_" + path.replace("/", "_").removesuffix(".py")
            spec = importlib.util.spec_from_file_location(name, path)
            module = importlib.util.module_from_spec(spec)
            try:
                spec.loader.exec_module(module)
            except BaseException:
                failed[path] = traceback.format_exc(limit=3).strip().splitlines()[-1]
        print(json.dumps(failed))
    """)
    result = subprocess.run([sys.executable, "-c", code, *SCRIPTS], cwd=REPO, capture_output=True, text=True,
                            timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    failed = json.loads(result.stdout.strip().splitlines()[-1])
    assert not failed, failed
