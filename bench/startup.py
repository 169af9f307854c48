"""Start-up figures: the imports, ``structsplat --help``, and the part of ``make demo`` outside its stages.

Each command runs in a fresh process, ``--repeat`` times; the median and the fastest are printed. The
demo is ``make demo``'s command (``structsplat reconstruct examples/fox --force``, into a temporary
folder); its stages are the ``timings`` of the ``report.json`` it writes (model loading, decoding and
structure from motion, inference, writing, fly-through, preview, viewer), and "outside the stages" is
its wall time less their sum: interpreter start-up, imports, the allocator's re-exec
(``structsplat/runtime/allocator.py``), the CLI's checks and the exit.

    .venv/bin/python bench/startup.py                   # every figure (about a minute on 2 cores)
    .venv/bin/python bench/startup.py --no-demo         # the imports and --help only
    .venv/bin/python bench/startup.py --importtime      # and the slowest imports of the demo's process
    .venv/bin/python bench/startup.py --root OTHER_TREE # the figures of another checkout (a git worktree)

``--root`` puts that tree first on ``PYTHONPATH`` (and runs the demo there), so the same virtual
environment measures an older commit. Figures are in docs/benchmarks.md ("Start-up").
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _env(root: Path, **extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(root), *filter(None, [env.get("PYTHONPATH")])])
    env.update(extra)
    return env


def _cli() -> list[str]:
    script = Path(sys.executable).with_name("structsplat")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "structsplat_cli"]


def _run(cmd: list[str], root: Path, env: dict[str, str] | None = None) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=root, env=env or _env(root), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-2000:]}")
    return wall, done


def _figure(name: str, values: list[float]) -> dict:
    return {"name": name, "median": statistics.median(values), "min": min(values), "runs": len(values)}


def timed(name: str, cmd: list[str], root: Path, repeat: int) -> dict:
    return _figure(name, [_run(cmd, root)[0] for _ in range(repeat)])


def demo(root: Path, repeat: int) -> list[dict]:
    """Wall, stages and outside-the-stages seconds of ``make demo``'s command."""
    # here, not at the top: it brings torch into this process, which only the demo's figures need
    from structsplat.outputs.folder import stage_seconds

    walls, stages, outside = [], [], []
    for _ in range(repeat):
        out = Path(tempfile.mkdtemp(prefix="startup-demo-")) / "fox"
        try:
            wall, _ = _run([*_cli(), "reconstruct", "examples/fox", "--out", str(out), "--force"], root)
            timings = json.loads((out / "report.json").read_text())["timings"]
        finally:
            shutil.rmtree(out.parent, ignore_errors=True)
        staged = stage_seconds(timings)  # "sfm" is a part of "decode"
        walls.append(wall)
        stages.append(staged)
        outside.append(wall - staged)
    return [_figure("make demo: wall", walls), _figure("make demo: its stages", stages),
            _figure("make demo: outside its stages", outside)]


def slowest_imports(root: Path, top: int = 15) -> list[tuple[float, str]]:
    """The top-level imports of the demo's (re-run) process with the most cumulative seconds."""
    out = Path(tempfile.mkdtemp(prefix="startup-it-")) / "fox"
    try:
        _, done = _run([*_cli(), "reconstruct", "examples/fox", "--out", str(out), "--force", "--quiet"], root,
                       env=_env(root, PYTHONPROFILEIMPORTTIME="1"))
    finally:
        shutil.rmtree(out.parent, ignore_errors=True)
    rows: dict[str, float] = {}
    for line in done.stderr.splitlines():
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        _, cumulative, name = line.split("|")
        if len(name) - len(name.lstrip()) <= 1:  # imported by the program itself, not by another module
            rows[name.strip()] = max(rows.get(name.strip(), 0.0), int(cumulative) / 1e6)
    return sorted(((s, n) for n, s in rows.items()), reverse=True)[:top]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=5, help="runs per import figure (default 5)")
    parser.add_argument("--demo-repeat", type=int, default=3, help="runs of the demo (default 3)")
    parser.add_argument("--no-demo", action="store_true", help="skip the demo")
    parser.add_argument("--importtime", action="store_true", help="list the demo process's slowest imports")
    parser.add_argument("--root", type=Path, default=ROOT, help="the checkout to measure (default: this one)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()
    root = args.root.resolve()
    py = sys.executable
    figures = [
        timed("python -c pass", [py, "-c", "pass"], root, args.repeat),
        timed("import torch", [py, "-c", "import torch"], root, args.repeat),
        timed("import structsplat", [py, "-c", "import structsplat"], root, args.repeat),
        timed("import structsplat.pipeline", [py, "-c", "import structsplat.pipeline"], root, args.repeat),
        timed("structsplat --help", [*_cli(), "--help"], root, args.repeat),
    ]
    if not args.no_demo:
        figures += demo(root, args.demo_repeat)
    if args.json:
        print(json.dumps({"root": str(root), "cpus": os.cpu_count(), "figures": figures}, indent=2))
    else:
        print(f"{root} ({os.cpu_count()} CPUs): seconds, median and fastest of the runs")
        width = max(len(f["name"]) for f in figures)
        for f in figures:
            print(f"  {f['name']:<{width}}  {f['median']:6.2f}  {f['min']:6.2f}  ({f['runs']} runs)")
    if args.importtime:
        print("slowest imports of the demo's process (cumulative seconds):")
        for seconds, name in slowest_imports(root):
            print(f"  {seconds:6.2f}  {name}")


if __name__ == "__main__":
    main()
