"""Benchmark ``batch`` on this machine: local against ``--ray`` with 1 and 2 workers, and Ray's cost per task.

Inputs: 10 two-photo scenes cut from examples/fox and examples/apple_video/frames, plus the apple
video (11 scenes), written to a temporary folder. Each run is the CLI in a fresh process
(``structsplat batch ... --no-flythrough -q``) into an empty output folder, timed end to end (start-up,
model load, every scene written): scenes per minute = 11 / wall time. The Ray runs use a throwaway
two-node cluster on the loopback (tools/ray_local_cluster.py, one CPU per node, started once, not
timed) and ``--ray-cpus-per-worker 1``, so each worker runs torch on one thread; the local runs are
shown with one thread (as one Ray worker) and with the machine's cores. "s/scene" is the median time
of one input as the batch measured it (decode to folder published, without start-up).

Ray's overhead per task is measured two ways: the round trip of a trivial call to a worker actor
(mean of 200), and, from the 2-worker run's batch_report.json, the driver's time per input beyond
the worker's own (``finished - started - seconds``: the result's way back, the driver's bookkeeping).

Usage: ``python bench/batch_ray.py [--model structsplat-lite] [--skip-local]``
"""

from __future__ import annotations

import argparse
import importlib.util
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
_spec = importlib.util.spec_from_file_location("ray_local_cluster", ROOT / "tools" / "ray_local_cluster.py")
ray_local_cluster = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ray_local_cluster)


def make_inputs(folder: Path) -> list[Path]:
    """Two-photo scenes from the examples, and the example video [11]."""
    out = []
    for stem, photos in (("fox", sorted((ROOT / "examples" / "fox" / "images").iterdir())),
                         ("apple", sorted((ROOT / "examples" / "apple_video" / "frames").iterdir()))):
        for k in range(len(photos) // 2):
            scene = folder / f"{stem}{k}"
            scene.mkdir(parents=True)
            for p in photos[2 * k: 2 * k + 2]:
                shutil.copy(p, scene / p.name)
            out.append(scene)
    shutil.copy(ROOT / "examples" / "apple_video" / "apple.mp4", folder / "apple.mp4")
    return [*out, folder / "apple.mp4"]


def run_batch(inputs: list[Path], out: Path, model: str, env: dict, extra: list[str]) -> float:
    """Seconds of one ``structsplat batch`` process, which must finish every input."""
    cmd = [sys.executable, "-m", "structsplat_cli", "batch", *map(str, inputs), "--out", str(out), "--model", model,
           "--no-flythrough", "-q", *extra]
    t0 = time.perf_counter()
    result = subprocess.run(cmd, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(extra) or 'local'}: exit {result.returncode}: {result.stderr[-2000:]}")
    return seconds


def scene_seconds(out: Path) -> float:
    """Median seconds of one input as the batch measured it (decode to folder published)."""
    return statistics.median(i["seconds"] for i in json.loads((out / "batch_report.json").read_text())["items"])


def driver_overhead(out: Path) -> float:
    """Median seconds per input that the driver adds to the worker's time (from batch_report.json)."""
    items = json.loads((out / "batch_report.json").read_text())["items"]
    return statistics.median(i["finished"] - i["started"] - i["seconds"] for i in items)


def call_overhead(cluster, calls: int = 200) -> float:
    """Mean seconds of a trivial worker-actor call, in a driver process of its own."""
    code = f"""
import time, ray
from structsplat.batch.ray_worker import SceneWorker
ray.init(address={cluster.address!r}, logging_level="ERROR", log_to_driver=False)
w = ray.remote(SceneWorker).options(num_cpus=1).remote("structsplat-lite", 1)
ray.get(w.info.remote())
t0 = time.perf_counter()
for _ in range({calls}):
    ray.get(w.info.remote())
print((time.perf_counter() - t0) / {calls})
"""
    result = subprocess.run([sys.executable, "-c", code], env=cluster.env(), capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(result.stderr[-2000:])
    return float(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="structsplat-lite")
    parser.add_argument("--skip-local", action="store_true")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-batch-ray-"))
    rows = []
    try:
        inputs = make_inputs(work / "in")
        n = len(inputs)
        base = {**os.environ, "STRUCTSPLAT_ALLOCATOR": os.environ.get("STRUCTSPLAT_ALLOCATOR", "mimalloc"),
                "PYTHONPATH": str(ROOT)}
        if not args.skip_local:
            for threads in (1, os.cpu_count() or 1):
                env = {**base, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
                s = run_batch(inputs, work / f"local{threads}", args.model, env, [])
                rows.append((f"local batch, torch {threads} thread(s)", s, scene_seconds(work / f"local{threads}")))
        with ray_local_cluster.LocalCluster(nodes=2, cpus_per_node=1) as cluster:
            for workers, gather in ((1, False), (2, False), (2, True)):
                name = f"ray{workers}{'g' if gather else ''}"
                s = run_batch(inputs, work / name, args.model, cluster.env(),
                              ["--ray", cluster.address, "--ray-cpus-per-worker", "1", "--ray-workers", str(workers),
                               *(["--gather"] if gather else [])])
                rows.append((f"--ray, {workers} worker(s){' --gather' if gather else ''}", s, scene_seconds(work / name)))
            overhead = driver_overhead(work / "ray2")
            call = call_overhead(cluster)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"{n} scenes, model {args.model}, {os.cpu_count()} CPU cores")
    print(f"{'run':40} {'wall s':>8} {'scenes/min':>11} {'s/scene':>8}")
    for label, s, per in rows:
        print(f"{label:40} {s:8.1f} {60 * n / s:11.1f} {per:8.2f}")
    print(f"Ray call round trip to a worker actor: {1000 * call:.2f} ms (mean of 200)")
    print(f"driver time per input beyond the worker's (2 workers, median): {1000 * overhead:.1f} ms")


if __name__ == "__main__":
    main()
