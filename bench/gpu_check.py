"""One GPU check for issue 16: rasterizer parity, model forward speed and memory, reconstruct end to end.

Prints one table (a CUDA column, a CPU column and their ratio) and, with ``--json OUT``, writes it as JSON
(rewritten after every section, so a run cut short still leaves what it measured). Rows:

- ``raster.<fixture>.*``: every fixture of ``tests/fixtures/raster``, rendered in RGB+ED forward and, where
  the fixture has loss weights (tiny, small), backward, with ``bench/gsplat_parity.py``'s comparison
  (imported, not copied) and the README's strict tolerances. CUDA column: gsplat against the stored
  fixture, the torch reference (on CUDA) and the cpu backend against gsplat, gsplat's times. CPU column:
  the torch reference (on the CPU) against the stored fixture, the cpu backend against it, the cpu
  backend's times. A cell reads "ok 0.031 (colors_robust)": the worst max |Δ| / tolerance and its key.
- ``model.<dtype>.<views>v.*``: the full official preset (``structsplat-dl3dv``, 1.535 B parameters) with
  random weights, source-only forwards ``model(images[None])`` at 294×518: the median of ``--repeat``
  timed forwards after ``--warmup`` (CUDA events on the GPU, ``perf_counter`` on the CPU) and the peak GPU
  memory, in bf16 / fp16 (autocast) and fp32, at 2, 8 and 32 views. On the CPU the model runs as
  ``reconstruct`` runs it (``to_inference``: fp32, or bf16 cast in place; there is no fp16 CPU path), at
  ``--cpu-views`` only and with ``--cpu-repeat`` forwards. ``model.host_syncs``: host synchronisations
  in one profiled 2-view forward (``aten::_local_scalar_dense``, i.e. ``.item()``/``float()``,
  ``aten::nonzero``, and on CUDA the ``cuda*Synchronize`` runtime calls).
- ``reconstruct.*``: ``structsplat.reconstruct`` on ``examples/fox`` with the default ``auto`` model (the
  bundled structsplat-lite where the official weights are not cached) and ``Reconstruction.save`` with a
  ``--frames`` fly-through, after one warm-up run (``--no-reconstruct-warmup``: none): the time split and the
  fly-through per frame with the backend ``auto`` took (gsplat on CUDA). ``--reconstruct-refine`` is
  reconstruct's ``refine`` (default ``auto``: the lite model's 60 steps).
- ``refine.<layout>.*``: ``bench/refine.py``'s refinement step (render, loss, backward, Adam) on the
  lite and official layouts: gsplat on CUDA, the cpu backend on the CPU (lite only with ``--quick``); the
  median of ``--refine-steps`` steps after ``--refine-warmup``.
- ``gsplat.first_call_s``: the first gsplat render of the process (its CUDA extension built on first use
  and cached, or loaded from that cache); ``tests.gpu``: ``pytest -m gpu`` on this machine.

Usage::

    python bench/gpu_check.py --json gpu_check.json          # on the GPU machine, ~6 min on one H100
    python bench/gpu_check.py --device cpu --quick            # the CPU path, a couple of minutes

``--quick`` takes small sizes and repeats and the ``structsplat-small`` preset (56×98) instead of the
1.5 B one. ``--budget-s`` (default 450) skips what would start after that many seconds, so a run stays
within 8 minutes. Exit status 1 when a parity cell is over tolerance or a cell failed, else 0.

The test suite's CPU run (tests/pipeline/test_gpu_check.py) fills every row with the least work:
``--quick --cpu-views 2 --cpu-repeat 1 --raster-repeat 1 --frames 2 --no-reconstruct-warmup
--reconstruct-refine 2 --refine-steps 1 --refine-warmup 0``; its numbers are not measurements.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import gsplat_parity  # noqa: E402  (bench/gsplat_parity.py: the parity logic, imported)
import torch  # noqa: E402

FIXTURES = ROOT / "tests" / "fixtures" / "raster"
FOX = ROOT / "examples" / "fox"
DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16, "fp32": torch.float32}
VIEWS = (2, 8, 32)
FULL_PRESET, QUICK_PRESET = "structsplat-dl3dv", "structsplat-small"
RECONSTRUCT_STEPS = ("load_model", "decode", "inference", "refine", "write", "flythrough", "preview")
NO_CUDA = "n/a (no CUDA)"


def fixture_names() -> list[str]:
    """Every raster fixture (``tests/fixtures/raster/*.safetensors``)."""
    return sorted(p.stem for p in FIXTURES.glob("*.safetensors"))


def row_ids(fixtures: list[str] | None = None) -> list[str]:
    """The id of every row the check prints, in order (the same on every machine and setting)."""
    ids = ["gsplat.first_call_s"]
    for name in fixtures or fixture_names():
        ids += [f"raster.{name}.{k}" for k in ("ref_vs_stored", "torch_vs_ref", "cpu_vs_ref", "fwd_ms",
                                               "fwd_bwd_ms")]
    ids += ["model.build_s"]
    for views in VIEWS:
        for dt in DTYPES:
            ids += [f"model.{dt}.{views}v.ms", f"model.{dt}.{views}v.peak_gib"]
    ids += ["model.host_syncs"]
    ids += [f"reconstruct.{k}_s" for k in (*RECONSTRUCT_STEPS, "total")]
    ids += ["reconstruct.flythrough_ms_per_frame", "reconstruct.flythrough_backend", "reconstruct.gaussians"]
    for layout in REFINE_LAYOUTS:
        ids += [f"refine.{layout}.step_ms", f"refine.{layout}.peak_gb"]
    ids += ["tests.gpu"]
    return ids


class Table:
    """Rows with a CUDA and a CPU cell each; written as JSON after every section."""

    def __init__(self, json_path: Path | None, settings: dict, environment: dict):
        self.rows: dict[str, dict] = {}
        self.json_path, self.settings, self.environment = json_path, settings, environment
        self.failures: list[str] = []

    def row(self, rid: str, what: str, unit: str = "", note: str = "") -> dict:
        if rid not in self.rows:
            self.rows[rid] = {"id": rid, "what": what, "unit": unit, "cuda": None, "cpu": None, "note": note}
        return self.rows[rid]

    def set(self, rid: str, column: str, value) -> None:
        self.rows[rid][column] = value
        if isinstance(value, str) and (value.startswith("OVER") or value.startswith("error")):
            self.failures.append(f"{rid} [{column}]: {value}")

    def fill(self, column: str, value: str) -> None:
        """Cells of ``column`` nothing was measured for."""
        for r in self.rows.values():
            if r[column] is None:
                r[column] = value

    def as_json(self) -> dict:
        rows = []
        for r in self.rows.values():
            out = dict(r)
            out["cpu_over_cuda"] = _ratio(r["cpu"], r["cuda"]) if r["unit"] in ("ms", "s") else None
            rows.append(out)
        return {"format": "structsplat-gpu-check", "version": 1, "settings": self.settings,
                "environment": self.environment, "rows": rows, "failures": self.failures}

    def save(self) -> None:
        if self.json_path is not None:
            from structsplat.runtime.atomic import write_json_atomic

            write_json_atomic(self.json_path, self.as_json())

    def markdown(self) -> str:
        lines = ["| row | CUDA | CPU | CPU / CUDA | note |", "| --- | ---: | ---: | ---: | --- |"]
        for r in self.as_json()["rows"]:
            unit = f" ({r['unit']})" if r["unit"] else ""
            ratio = f"{r['cpu_over_cuda']:.1f}×" if r["cpu_over_cuda"] is not None else ""
            lines.append(f"| {r['id']}{unit} | {_cell(r['cuda'])} | {_cell(r['cpu'])} | {ratio} | {r['note']} |")
        return "\n".join(lines)


def _ratio(a, b) -> float | None:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and b > 0:
        return a / b
    return None


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"
    return str(v)


class Clock:
    """The run's time budget: what would start after ``budget`` seconds is skipped."""

    def __init__(self, budget: float):
        self.start, self.budget = time.perf_counter(), budget

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def left(self, needed: float = 0.0) -> bool:
        return self.elapsed() + needed <= self.budget


SKIPPED = "skipped (time budget)"


def _error(exc: BaseException) -> str:
    text = (str(exc).strip().splitlines() or [""])[0][:160]
    return f"error: {type(exc).__name__}: {text}"


# ------------------------------------------------------------------------------------------- raster
def _parity_cell(row: dict) -> str:
    worst_key, worst = "-", 0.0
    for key, value in (row["diffs"] or {}).items():
        if value / gsplat_parity.TOL[key] >= worst:
            worst_key, worst = key, value / gsplat_parity.TOL[key]
    if row["grads"]:
        g = max(row["grads"].values()) / gsplat_parity.TOL["grad"]
        if g >= worst:
            worst_key, worst = "grads", g
    return f"{'OVER' if worst > 1 else 'ok'} {worst:.3g} ({worst_key})"


def _stored_cell(diffs: dict) -> str:
    """The reference against the stored fixture: informative (gsplat's CUDA kernels are not the torch twin
    the fixture was made with), so never a failure."""
    worst_key = max(diffs, key=lambda k: diffs[k] / gsplat_parity.TOL[k])
    return f"{diffs[worst_key] / gsplat_parity.TOL[worst_key]:.3g} ({worst_key})"


def raster_section(table: Table, column: str, repeat: int, gsplat_ok: bool, gsplat_detail: str) -> None:
    names = fixture_names()
    for name in names:
        table.row(f"raster.{name}.ref_vs_stored", f"{name}: reference vs stored fixture, worst |Δ|/tol", "",
                  "CUDA: gsplat; CPU: torch reference (informative)")
        table.row(f"raster.{name}.torch_vs_ref", f"{name}: torch reference vs gsplat", "",
                  "strict README tolerances; CPU: the torch reference is the reference")
        table.row(f"raster.{name}.cpu_vs_ref", f"{name}: cpu backend vs the reference", "",
                  "CUDA: vs gsplat; CPU: vs the torch reference")
        table.row(f"raster.{name}.fwd_ms", f"{name}: forward", "ms", "CUDA: gsplat; CPU: cpu backend")
        table.row(f"raster.{name}.fwd_bwd_ms", f"{name}: forward + backward", "ms",
                  "fixtures with loss weights (tiny, small)")
    if column == "cuda" and not gsplat_ok:
        for name in names:
            for k in ("ref_vs_stored", "torch_vs_ref", "cpu_vs_ref", "fwd_ms", "fwd_bwd_ms"):
                table.set(f"raster.{name}.{k}", "cuda", f"n/a (gsplat: {gsplat_detail})")
        return
    runs = [("gsplat", "cuda"), ("torch", "cuda"), ("cpu", "cpu")] if column == "cuda" else \
        [("torch", "cpu"), ("cpu", "cpu")]
    for name in names:
        try:
            result = gsplat_parity.compare_scene(name, runs, repeat)
        except Exception as exc:  # noqa: BLE001 - one failed cell, the run goes on
            for k in ("ref_vs_stored", "torch_vs_ref", "cpu_vs_ref", "fwd_ms", "fwd_bwd_ms"):
                table.set(f"raster.{name}.{k}", column, _error(exc))
            continue
        rows = {r["backend"]: r for r in result["rows"]}
        table.set(f"raster.{name}.ref_vs_stored", column, _stored_cell(result["vs_stored"]))
        table.set(f"raster.{name}.torch_vs_ref", column,
                  _parity_cell(rows["torch"]) if column == "cuda" else "- (the reference)")
        table.set(f"raster.{name}.cpu_vs_ref", column, _parity_cell(rows["cpu"]))
        timed = rows["gsplat"] if column == "cuda" else rows["cpu"]
        table.set(f"raster.{name}.fwd_ms", column, 1e3 * timed["fwd_s"])
        table.set(f"raster.{name}.fwd_bwd_ms", column,
                  1e3 * timed["bwd_s"] if timed["bwd_s"] is not None else "- (no loss weights)")


def gsplat_first_call(table: Table, use_cuda: bool, gsplat_ok: bool, gsplat_detail: str) -> None:
    table.row("gsplat.first_call_s", "first gsplat render of the process", "s",
              "builds gsplat's CUDA extension on first use (once, cached), else loads it")
    table.set("gsplat.first_call_s", "cpu", "- (gsplat is CUDA only)")
    if not use_cuda:
        return  # filled with the no-CUDA note at the end
    if not gsplat_ok:
        table.set("gsplat.first_call_s", "cuda", f"n/a (gsplat: {gsplat_detail})")
        return
    from safetensors.torch import load_file

    from structsplat.render import rasterize

    s = load_file(str(FIXTURES / "tiny.safetensors"))
    t0 = time.perf_counter()
    try:
        ins = [s[k].cuda() for k in gsplat_parity.INPUTS]
        rasterize(*ins, s["viewmats"].cuda(), s["Ks"].cuda(), int(s["width"]), int(s["height"]), backend="gsplat")
        torch.cuda.synchronize()
        table.set("gsplat.first_call_s", "cuda", time.perf_counter() - t0)
    except Exception as exc:  # noqa: BLE001
        table.set("gsplat.first_call_s", "cuda", _error(exc))


# -------------------------------------------------------------------------------------------- model
SYNC_OPS = ("aten::_local_scalar_dense", "aten::nonzero")
CUDA_SYNCS = ("cudaStreamSynchronize", "cudaDeviceSynchronize", "cudaEventSynchronize")


def _prepare(net, device: torch.device, dtype: torch.dtype):
    """The network as ``reconstruct`` runs it: on the CPU cast in place (``to_inference``), on CUDA in
    float32 weights with autocast (set up in ``_forward``)."""
    if device.type == "cpu":
        net.to_inference(dtype)
    else:
        net.eval()
    return net


def _forward(net, images: torch.Tensor, device: torch.device, dtype: torch.dtype):
    autocast = device.type == "cuda" and dtype != torch.float32
    with torch.inference_mode(), torch.autocast(device.type, dtype=dtype if autocast else torch.bfloat16,
                                                enabled=autocast):
        return net(images[None])


def _time_forwards(net, images, device, dtype, warmup: int, repeat: int) -> list[float]:
    """Seconds per forward: CUDA events on the GPU, perf_counter on the CPU."""
    for _ in range(warmup):
        _forward(net, images, device, dtype)
    times = []
    for _ in range(repeat):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            _forward(net, images, device, dtype)
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end) / 1e3)
        else:
            t0 = time.perf_counter()
            _forward(net, images, device, dtype)
            times.append(time.perf_counter() - t0)
    return times


def count_host_syncs(net, images, device, dtype) -> tuple[int, dict[str, int]]:
    """Host synchronisations in one forward, from the profiler: (total, count per op name)."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities) as prof:
        _forward(net, images, device, dtype)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
    counts: dict[str, int] = {}
    for e in prof.events():
        if e.name in SYNC_OPS or (device.type == "cuda" and e.name in CUDA_SYNCS):
            counts[e.name] = counts.get(e.name, 0) + 1
    return sum(counts.values()), counts


def model_rows(table: Table, preset: str, size: tuple[int, int]) -> None:
    h, w = size
    table.row("model.build_s", f"{preset} with random weights: build (CPU) and move", "s")
    for views in VIEWS:
        for dt in DTYPES:
            goal = "; paper 164.657 ms on one H100, goal ≤ 110 ms" if views == 2 and dt == "bf16" else ""
            table.row(f"model.{dt}.{views}v.ms", f"source-only forward, {dt}, {views} views {h}×{w}", "ms",
                      "median after warm-up; CUDA events / perf_counter" + goal)
            table.row(f"model.{dt}.{views}v.peak_gib", f"peak GPU memory, {dt}, {views} views", "GiB",
                      "torch.cuda.max_memory_allocated over the forwards")
    table.row("model.host_syncs", "host syncs in one 2-view forward (profiler)", "",
              "aten::_local_scalar_dense + aten::nonzero (+ cuda*Synchronize on CUDA)")


def model_section(table: Table, column: str, net, build_s: float, args, clock: Clock,
                  reserve: float = 0.0) -> None:
    """The forward rows of one column. CUDA: by view count, then dtype (all fit the budget first at 2 views);
    CPU: fp32, then bf16 (cast in place, so last). Nothing starts later than ``reserve`` s before the end."""
    device = torch.device("cuda" if column == "cuda" else "cpu")
    table.set("model.build_s", column, build_s)
    views_here = VIEWS if column == "cuda" else tuple(int(v) for v in args.cpu_views.split(","))
    repeat = args.repeat if column == "cuda" else args.cpu_repeat
    warmup = args.warmup if column == "cuda" else min(args.warmup, 1)
    if column == "cuda":
        plan = [(dt, v) for v in VIEWS for dt in DTYPES]
    else:
        plan = [(dt, v) for dt in ("fp32", "bf16") for v in VIEWS]
    h, w = net.image_size
    g = torch.Generator().manual_seed(1)
    first, prepared = True, None
    for dt_name, views in plan:
        dtype = DTYPES[dt_name]
        ms, peak = f"model.{dt_name}.{views}v.ms", f"model.{dt_name}.{views}v.peak_gib"
        if views not in views_here:
            table.set(ms, column, f"- (--cpu-views {args.cpu_views})")
            continue
        if not clock.left(reserve):
            table.set(ms, column, SKIPPED)
            continue
        if prepared != dtype:
            _prepare(net, device, dtype)
            prepared = dtype
        images = torch.rand(views, 3, h, w, generator=g).to(device)
        try:
            if device.type == "cuda":
                torch.cuda.empty_cache()
                torch.cuda.reset_peak_memory_stats(device)
            times = _time_forwards(net, images, device, dtype, warmup, repeat)
            table.set(ms, column, 1e3 * statistics.median(times))
            if device.type == "cuda":
                table.set(peak, column, torch.cuda.max_memory_allocated(device) / 2**30)
        except torch.OutOfMemoryError:
            table.set(ms, column, "out of memory")
            table.set(peak, column, f"> {torch.cuda.get_device_properties(device).total_memory / 2**30:.0f}")
        except Exception as exc:  # noqa: BLE001
            table.set(ms, column, _error(exc))
        if first and views == 2 and isinstance(table.rows[ms][column], float):
            first = False
            try:
                total, counts = count_host_syncs(net, images, device, dtype)
                table.set("model.host_syncs", column, total)
                table.rows["model.host_syncs"]["note"] += f"; {column} ({dt_name}): {counts or 'none'}"
            except Exception as exc:  # noqa: BLE001
                table.set("model.host_syncs", column, _error(exc))
        del images
        print(f"  {column} {dt_name} {views} views: {_cell(table.rows[ms][column])} ms "
              f"({clock.elapsed():.0f} s)", file=sys.stderr, flush=True)
    if column == "cpu":
        for views in VIEWS:
            for dt in DTYPES:
                if table.rows[f"model.{dt}.{views}v.ms"]["cpu"] is None:
                    table.set(f"model.{dt}.{views}v.ms", "cpu", "- (no fp16 CPU path)")
                table.set(f"model.{dt}.{views}v.peak_gib", "cpu", "- (GPU memory)")


def build_model(preset: str):
    from structsplat.models.presets import create_model

    torch.manual_seed(0)
    t0 = time.perf_counter()
    net = create_model(preset, random_init=True, progress=False).model
    return net, time.perf_counter() - t0


# -------------------------------------------------------------------------------------- reconstruct
def reconstruct_rows(table: Table, frames: int) -> None:
    for k in RECONSTRUCT_STEPS:
        table.row(f"reconstruct.{k}_s", f"reconstruct examples/fox: {k.replace('_', ' ')}", "s")
    table.row("reconstruct.total_s", "reconstruct examples/fox: total", "s", "model auto, default dtype")
    table.row("reconstruct.flythrough_ms_per_frame", f"fly-through per frame ({frames} frames, render + H.264)",
              "ms")
    table.row("reconstruct.flythrough_backend", "the backend auto took for the fly-through")
    table.row("reconstruct.gaussians", "Gaussians written")


def reconstruct_section(table: Table, column: str, frames: int, model: str, warmup: bool = True,
                        refine: str | int = "auto") -> None:
    import structsplat
    from structsplat.outputs.flythrough import FlythroughOptions
    from structsplat.render import resolve_backend

    device = "cuda" if column == "cuda" else "cpu"
    try:
        with tempfile.TemporaryDirectory() as tmp:
            if warmup:  # CUDA init, numba, gsplat
                warm = structsplat.reconstruct(FOX, views=2, model=model, device=device, refine=refine)
                warm.save(Path(tmp) / "warm", flythrough=FlythroughOptions(frames=2))
            t0 = time.perf_counter()
            rec = structsplat.reconstruct(FOX, views=2, model=model, device=device, refine=refine)
            rec.save(Path(tmp) / "out", flythrough=FlythroughOptions(frames=frames))
            total = time.perf_counter() - t0
        for k in RECONSTRUCT_STEPS:
            table.set(f"reconstruct.{k}_s", column, rec.timings.get(k, "-"))
        table.set("reconstruct.total_s", column, total)
        table.set("reconstruct.flythrough_ms_per_frame", column, 1e3 * rec.timings["flythrough"] / frames)
        table.set("reconstruct.flythrough_backend", column, resolve_backend("auto", rec.gaussians.means.device))
        table.set("reconstruct.gaussians", column, len(rec.gaussians))
        table.rows["reconstruct.total_s"]["note"] = f"model {rec.model}; {column}: {rec.settings['dtype']}"
    except Exception as exc:  # noqa: BLE001
        for rid in [r for r in table.rows if r.startswith("reconstruct.")]:
            table.set(rid, column, _error(exc))


# ------------------------------------------------------------------------------------------- refine
REFINE_LAYOUTS = ("lite", "official")


def refine_rows(table: Table) -> None:
    for layout in REFINE_LAYOUTS:
        table.row(f"refine.{layout}.step_ms", f"refinement step, {layout} layout (bench/refine.py: render, "
                  "loss, backward, Adam)", "ms")
        table.row(f"refine.{layout}.peak_gb", f"refinement, {layout} layout: peak resident memory", "GB")


def refine_section(table: Table, column: str, quick: bool, steps: int, warmup: int) -> None:
    """bench/refine.py's measurement per layout, in a subprocess (gsplat on CUDA, the cpu backend on the CPU):
    the median of ``steps`` steps after ``warmup``."""
    import json

    backend, device = ("gsplat", "cuda") if column == "cuda" else ("cpu", "cpu")
    for layout in REFINE_LAYOUTS[:1] if quick else REFINE_LAYOUTS:
        cmd = [sys.executable, str(ROOT / "bench" / "refine.py"), "--json", "--layouts", layout, "--backend", backend,
               "--device", device, "--steps", str(steps), "--warmup", str(warmup)]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT, check=True)
            r = json.loads(proc.stdout.strip().splitlines()[-1])
            table.set(f"refine.{layout}.step_ms", column, 1e3 * r["step"])
            table.set(f"refine.{layout}.peak_gb", column, r["peak_gb"])
            table.rows[f"refine.{layout}.step_ms"]["note"] = f"{r['gaussians']:,} Gaussians at {r['size']}"
        except Exception as exc:  # noqa: BLE001
            detail = exc.stderr.strip().splitlines()[-1] if isinstance(exc, subprocess.CalledProcessError) and \
                exc.stderr.strip() else str(exc)
            table.set(f"refine.{layout}.step_ms", column, f"error: {detail[:200]}")


# -------------------------------------------------------------------------------------------- tests
def gpu_tests(table: Table, timeout: float) -> None:
    table.row("tests.gpu", "pytest -m gpu", "", "the CUDA tests of the suite")
    table.set("tests.gpu", "cpu", "-")
    cmd = [sys.executable, "-m", "pytest", "-q", "-m", "gpu", "-p", "no:cacheprovider", str(ROOT / "tests")]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    except subprocess.TimeoutExpired:
        table.set("tests.gpu", "cuda", f"error: timed out after {timeout:.0f} s")
        return
    summary = (proc.stdout.strip().splitlines() or ["no output"])[-1].strip("= ")
    table.set("tests.gpu", "cuda", summary if proc.returncode in (0, 5) else f"error: {summary}")


# --------------------------------------------------------------------------------------------- main
def environment() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    from structsplat.render.probe import probe_gsplat

    env = {"python": platform.python_version(), "torch": torch.__version__, "cuda": torch.version.cuda,
           "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
           "cpu_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
           "gsplat": probe_gsplat().detail}
    try:
        env["gsplat_version"] = version("gsplat")
    except PackageNotFoundError:
        env["gsplat_version"] = None
    return env


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="auto", choices=["auto", "cuda", "cpu"],
                    help="auto: the CUDA column where CUDA is present, and the CPU column always; cpu: only it")
    ap.add_argument("--quick", action="store_true", help="small preset, sizes and repeats (the CPU smoke run)")
    ap.add_argument("--json", type=Path, default=None, help="write the table as JSON here")
    ap.add_argument("--repeat", type=int, default=None, help="timed forwards per CUDA cell (default 10; quick 2)")
    ap.add_argument("--warmup", type=int, default=None, help="untimed forwards first (default 3; quick 1)")
    ap.add_argument("--cpu-repeat", type=int, default=None, help="timed forwards per CPU cell (default 3; quick 2)")
    ap.add_argument("--cpu-views", default=None, help="view counts timed on the CPU (default 2; quick 2,8,32)")
    ap.add_argument("--raster-repeat", type=int, default=None, help="timed renders per raster cell (default 5; "
                    "quick 1)")
    ap.add_argument("--frames", type=int, default=None, help="fly-through frames (default 60; quick 4)")
    ap.add_argument("--model", default="auto", help="the reconstruct model (default auto)")
    ap.add_argument("--reconstruct-warmup", action=argparse.BooleanOptionalAction, default=True,
                    help="an untimed reconstruct before the timed one (default on)")
    ap.add_argument("--reconstruct-refine", default="auto", help="reconstruct's refine: auto (default), off or a "
                    "step count")
    ap.add_argument("--refine-steps", type=int, default=None, help="timed bench/refine.py steps (default 10; "
                    "quick 3)")
    ap.add_argument("--refine-warmup", type=int, default=None, help="untimed bench/refine.py steps first "
                    "(default 3; quick 1)")
    ap.add_argument("--budget-s", type=float, default=450.0, help="start nothing after this many seconds")
    ap.add_argument("--no-tests", action="store_true", help="do not run pytest -m gpu")
    args = ap.parse_args(argv)
    q = args.quick
    args.repeat = args.repeat or (2 if q else 10)
    args.warmup = args.warmup if args.warmup is not None else (1 if q else 3)
    args.cpu_repeat = args.cpu_repeat or (2 if q else 3)
    args.cpu_views = args.cpu_views or ("2,8,32" if q else "2")
    args.raster_repeat = args.raster_repeat or (1 if q else 5)
    args.frames = args.frames or (4 if q else 60)
    args.refine_steps = args.refine_steps or (3 if q else 10)
    args.refine_warmup = args.refine_warmup if args.refine_warmup is not None else (1 if q else 3)
    refine = args.reconstruct_refine
    if refine not in ("auto", "off"):
        try:
            refine = int(refine)
        except ValueError:
            ap.error(f"--reconstruct-refine {refine}: auto, off or a step count")
    preset = QUICK_PRESET if q else FULL_PRESET
    if args.device == "cuda" and not torch.cuda.is_available():
        print("gpu_check: --device cuda: torch sees no CUDA device here; use --device cpu", file=sys.stderr)
        return 2
    use_cuda = args.device != "cpu" and torch.cuda.is_available()
    no_cuda = NO_CUDA if not torch.cuda.is_available() else "n/a (--device cpu)"

    from structsplat.models.presets import get_preset
    from structsplat.render.probe import probe_gsplat

    gs = probe_gsplat()
    clock = Clock(args.budget_s)
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    settings["preset"] = preset
    table = Table(args.json, settings, environment())
    env = table.environment
    print(f"gpu_check: torch {env['torch']}, GPU {env['gpu'] or 'none'}, {env['cpu_threads']} CPU threads, "
          f"gsplat: {gs.detail}; preset {preset}{' (quick)' if q else ''}", file=sys.stderr, flush=True)

    gsplat_first_call(table, use_cuda, gs.usable, gs.detail)
    for column in (["cuda"] if use_cuda else []) + ["cpu"]:
        raster_section(table, column, args.raster_repeat, gs.usable, gs.detail)
    print(f"raster done ({clock.elapsed():.0f} s)", file=sys.stderr, flush=True)
    table.save()

    size = get_preset(preset).config().image_size
    model_rows(table, preset, size)
    try:
        net, build_s = build_model(preset)
    except Exception as exc:  # noqa: BLE001
        net, build_s = None, 0.0
        table.set("model.build_s", "cpu", _error(exc))
    if net is not None:
        if use_cuda:
            t0 = time.perf_counter()
            net.to("cuda")
            torch.cuda.synchronize()
            model_section(table, "cuda", net, build_s + time.perf_counter() - t0, args, clock,
                          reserve=0.0 if q else 150.0)  # for the CPU forwards, reconstruct and the tests
            net.to("cpu")
            torch.cuda.empty_cache()
        model_section(table, "cpu", net, build_s, args, clock)
        del net
    table.save()

    reconstruct_rows(table, args.frames)
    for column in (["cuda"] if use_cuda else []) + ["cpu"]:
        if clock.left():
            reconstruct_section(table, column, args.frames, args.model, args.reconstruct_warmup, refine)
        else:
            for rid in [r for r in table.rows if r.startswith("reconstruct.")]:
                table.set(rid, column, SKIPPED)
        print(f"reconstruct {column} done ({clock.elapsed():.0f} s)", file=sys.stderr, flush=True)
    table.save()

    refine_rows(table)
    for column in (["cuda"] if use_cuda else []) + ["cpu"]:
        if clock.left():
            refine_section(table, column, q, args.refine_steps, args.refine_warmup)
        print(f"refine {column} done ({clock.elapsed():.0f} s)", file=sys.stderr, flush=True)
    table.save()

    table.row("tests.gpu", "pytest -m gpu", "", "the CUDA tests of the suite")
    if use_cuda and not args.no_tests:
        gpu_tests(table, timeout=max(60.0, args.budget_s + 30 - clock.elapsed()))
    elif use_cuda:
        table.set("tests.gpu", "cuda", "- (--no-tests)")
    table.set("tests.gpu", "cpu", "-")

    table.fill("cuda", "-" if use_cuda else no_cuda)
    table.fill("cpu", "-")
    missing = [r for r in row_ids() if r not in table.rows]
    assert not missing, f"rows not made: {missing}"
    table.settings["seconds"] = round(clock.elapsed(), 1)
    table.save()
    print(table.markdown())
    print(f"\n{len(table.rows)} rows in {clock.elapsed():.0f} s"
          + (f"; written to {args.json}" if args.json else ""), file=sys.stderr)
    if table.failures:
        print("failures:\n  " + "\n  ".join(table.failures), file=sys.stderr)
    return 1 if table.failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
