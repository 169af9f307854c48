"""``structsplat info``: versions, devices and which render backends can run here."""

from __future__ import annotations

import json
import platform

import typer
from rich.console import Console
from rich.table import Table

import structsplat
from structsplat.runtime.cpu import cpu_info
from structsplat_cli import options as opt
from structsplat_cli.errors import guarded

KEY_PACKAGES = [
    "torch", "numpy", "transformers", "safetensors", "huggingface-hub", "gsplat", "numba",
    "opencv-python-headless", "av", "plyfile", "rerun-sdk", "typer", "rich",
]


def _version(dist: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version  # not at import: 0.1 s of every command

    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def collect() -> dict:
    """Everything ``info`` shows, as plain data."""
    import torch

    from structsplat.render.probe import backend_status

    devices = ["cpu"]
    if torch.cuda.is_available():
        devices += [f"cuda:{i} ({torch.cuda.get_device_name(i)})" for i in range(torch.cuda.device_count())]
    from structsplat.errors import CheckpointError
    from structsplat.models.presets import PRESETS, bundled_record
    from structsplat.weights.sources import official_cache_status

    cached = official_cache_status()
    presets = {}
    for name, preset in PRESETS.items():
        if preset.bundled is not None:
            try:
                path, record = bundled_record(preset)
                weights = (f"bundled ({record['bytes'] / 1e6:.0f} MB, trained {record['training']['step']} steps, "
                           f"sha256 {record['sha256'][:12]})")
            except CheckpointError as exc:
                weights = f"bundled weights missing: {exc}"
        elif preset.official_weights is None:
            weights = "none released (use a checkpoint)"
        else:
            missing = [f"{role}/{f}" for role in preset.official_weights for f, p in cached[role].items() if p is None]
            weights = "present in the cache" if not missing else "missing: " + ", ".join(missing)
        presets[name] = {"description": preset.description, "weights": weights}
    from structsplat.runtime.allocator import HEAVY_COMMANDS, script_preload_line, status

    alloc = status()
    allocator = {"this_process": alloc.active, "heavy_commands": str(alloc.preload) if alloc.preload else "system",
                 "reason": alloc.reason, "commands": list(HEAVY_COMMANDS)}
    if alloc.preload:
        allocator["for_scripts"] = script_preload_line(alloc.preload)
    return {
        "structsplat": structsplat.__version__,
        "presets": presets,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "packages": {name: _version(name) for name in KEY_PACKAGES},
        "devices": devices,
        "cpu_threads": torch.get_num_threads(),
        "cpu": cpu_info().as_dict(),
        "allocator": allocator,
        "render_backends": {b.name: {"usable": b.usable, "detail": b.detail} for b in backend_status()},
    }


@guarded
def info(json_out: bool = typer.Option(False, "--json", help="Print a JSON object instead of tables."),
         debug: bool = opt.DEBUG) -> None:
    """Show versions, devices and usable render backends."""
    data = collect()
    if json_out:
        print(json.dumps(data, indent=2))
        return
    console = Console()
    console.print(f"structsplat {data['structsplat']}  (Python {data['python']}, {data['platform']})")
    table = Table(title="Packages")
    table.add_column("package")
    table.add_column("version")
    for name, ver in data["packages"].items():
        table.add_row(name, ver or "[dim]not installed[/dim]")
    console.print(table)
    table = Table(title="Model presets")
    for col in ("preset", "description", "weights"):
        table.add_column(col)
    for name, p in data["presets"].items():
        table.add_row(name, p["description"], p["weights"])
    console.print(table)
    console.print("Devices: " + ", ".join(data["devices"]) + f"  (CPU threads: {data['cpu_threads']})")
    cpu = data["cpu"]
    cap = f", oneDNN capped at {cpu['onednn_isa_cap']}" if cpu.get("onednn_isa_cap") else ""
    console.print(f"CPU: {cpu['model']}, {cpu['capability']}{cap}, bf16 "
                  + (f"native ({', '.join(cpu['bf16_flags'])}): --dtype auto runs bf16 here" if cpu["bf16_native"]
                     else "emulated (fp32 is faster): --dtype auto runs fp32 here"))
    alloc = data["allocator"]
    heavy = "the system malloc" if alloc["heavy_commands"] == "system" else f"{alloc['heavy_commands']} preloaded"
    line = f"Memory allocator: {'/'.join(alloc['commands'])} run with {heavy}"
    if alloc["reason"]:
        line += f" ({alloc['reason']})"
    console.print(line, highlight=False, soft_wrap=True)
    if "for_scripts" in alloc:
        console.print(f"  for Python scripts: {alloc['for_scripts']}", highlight=False, soft_wrap=True)
    table = Table(title="Render backends (auto prefers top to bottom)")
    table.add_column("backend")
    table.add_column("usable")
    table.add_column("detail")
    for name, b in data["render_backends"].items():
        table.add_row(name, "yes" if b["usable"] else "no", b["detail"])
    console.print(table)
