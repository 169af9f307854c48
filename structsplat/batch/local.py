"""Batch reconstruction: many inputs, one output folder each, resumable, failures isolated.

Each input's folder is published atomically by ``Reconstruction.save``, so a killed batch loses
nothing finished and leaves no half-written folder (stale temporary folders of a killed run are
removed when the next run starts). An input whose folder holds a ``report.json`` is finished and is
skipped. One input's failure is recorded and the others go on. With ``workers > 0``, the next
inputs are decoded in background threads while the model runs on the current one. The model may be
given as a function that creates it: it is then called once, when the first input has been decoded,
so a batch whose inputs are all finished or unusable never loads it.
"""

from __future__ import annotations

import glob
import os
import shutil
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from structsplat.errors import PartialOutputError
from structsplat.inputs.frames import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS
from structsplat.models.presets import LoadedModel
from structsplat.pipeline import load_views, reconstruct
from structsplat.runtime.atomic import write_json_atomic
from structsplat.runtime.progress import Reporter

MANIFEST_SUFFIXES = (".txt", ".lst", ".list")


@dataclass
class BatchItem:
    """The outcome for one input.

    Args:
        input: the input as given (folder, video, glob or list file)
        name: its output folder name under the root
        status: "done", "skipped" (finished before), "partial" (saved, but an optional output such as
            the fly-through failed; skipped on a resume like "done") or "failed"
        error: one-line reason when failed or partial
        seconds: time spent on it
        gaussians: number of Gaussians written
    """

    input: str
    name: str
    status: str = "pending"
    error: str | None = None
    seconds: float = 0.0
    gaussians: int | None = None


def expand_inputs(items: list[str]) -> list[str]:
    """Folders, videos and images stay; globs expand to their folders and videos; a manifest file
    (``.txt``/``.lst``/``.list`` holding inputs, one per line, ``#`` comments) expands to its lines.

    A manifest that lists only image files is a single input (one scene), as ``reconstruct`` reads it.
    """
    out: list[str] = []
    for item in items:
        path = Path(item)
        if path.suffix.lower() in MANIFEST_SUFFIXES and path.is_file():
            lines = [ln.strip() for ln in path.read_text().splitlines()]
            entries = [ln for ln in lines if ln and not ln.startswith("#")]
            base = path.parent
            resolved = [str(e if Path(e).is_absolute() else base / e) for e in entries]
            if resolved and all(Path(r).suffix.lower() in IMAGE_EXTENSIONS for r in resolved):
                out.append(item)
            else:
                out.extend(resolved)
        elif any(ch in item for ch in "*?[") and not path.exists():
            matches = sorted(glob.glob(item))
            scenes = [m for m in matches if Path(m).is_dir() or Path(m).suffix.lower() in VIDEO_EXTENSIONS]
            out.extend(scenes if scenes else [item])  # a glob of images is one scene
        else:
            out.append(item)
    return out


def output_names(inputs: list[str]) -> list[str]:
    """A unique, readable folder name per input (file or folder stem, de-duplicated)."""
    names: list[str] = []
    seen: dict[str, int] = {}
    for item in inputs:
        stem = Path(item.rstrip("/*")).stem or "scene"
        stem = "".join(c if c.isalnum() or c in "-_." else "_" for c in stem)
        n = seen.get(stem, 0)
        seen[stem] = n + 1
        names.append(stem if n == 0 else f"{stem}-{n + 1}")
    return names


def remove_stale_partials(root: Path) -> list[Path]:
    """Remove temporary folders left by a killed run under ``root``."""
    removed = []
    if root.is_dir():
        for p in root.iterdir():
            if p.is_dir() and p.name.startswith(".") and (".partial-" in p.name or ".old-" in p.name):
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
    return removed


def plan_batch(inputs: list[str], root: Path, make_item: Callable[[str, str], BatchItem] = BatchItem,
               ) -> tuple[list[BatchItem], list[BatchItem]]:
    """Create ``root``, clear what a killed run left there, and list a batch's items.

    Args:
        inputs: inputs as given on the command line (expanded with :func:`expand_inputs`)
        root: the output folder
        make_item: builds an item from (input, output name)

    Returns:
        (every item, in input order; those still to do). An item whose folder has its
        ``report.json`` was done before: its status is "skipped".
    """
    root.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(root)
    expanded = expand_inputs(inputs)
    items = [make_item(i, n) for i, n in zip(expanded, output_names(expanded), strict=True)]
    todo = []
    for item in items:
        if (root / item.name / "report.json").is_file():
            item.status = "skipped"
        else:
            todo.append(item)
    return items, todo


def run_batch(inputs: list[str], root: str | os.PathLike, *, model: LoadedModel | Callable[[], LoadedModel],
              workers: int = 1,
              reconstruct_options: dict | None = None, save_options: dict | None = None,
              reporter: Reporter | None = None) -> list[BatchItem]:
    """Reconstruct every input into ``root/NAME``.

    Args:
        inputs: inputs as given on the command line (expanded with :func:`expand_inputs`)
        root: output root folder
        model: the loaded model, shared by all inputs, or a function that creates it (called once, after
            the first input decodes; an error creating it stops the batch)
        workers: background decoding threads (0: decode in turn)
        reconstruct_options: keyword arguments for ``reconstruct`` (views, strategy, device, ...)
        save_options: keyword arguments for ``Reconstruction.save`` (flythrough, colmap, ...)
        reporter: progress reporter

    Returns:
        One item per input, in order; ``root/batch_report.json`` holds the same.
    """
    reporter = reporter or Reporter()
    root = Path(root)
    items, todo = plan_batch(inputs, root)
    ropts = dict(reconstruct_options or {})
    view_keys = ("views", "strategy", "start", "end", "every", "skip_bad", "cameras", "max_views")
    view_opts = {k: ropts[k] for k in view_keys if k in ropts}
    task = reporter.task(f"batch ({len(todo)} to do, {len(items) - len(todo)} done before)", total=len(todo))
    pool = ThreadPoolExecutor(max_workers=workers) if workers > 0 else None

    def decode(item: BatchItem):
        t = time.perf_counter()
        return load_views(item.input, **view_opts), time.perf_counter() - t

    futures: dict[int, Future] = {}
    if pool is not None:
        for k, item in enumerate(todo[: workers + 1]):
            futures[k] = pool.submit(decode, item)
    loaded = model if isinstance(model, LoadedModel) else None

    def shared_model() -> LoadedModel:
        nonlocal loaded
        if loaded is None:
            loaded = model()
        return loaded

    def failed(item: BatchItem, exc: Exception) -> None:
        item.status = "failed"
        item.error = (str(exc).splitlines() or [type(exc).__name__])[0]

    try:
        for k, item in enumerate(todo):
            start = time.perf_counter()
            try:
                if pool is not None:
                    nxt = k + workers + 1
                    if nxt < len(todo):
                        futures[nxt] = pool.submit(decode, todo[nxt])
                    prepared, seconds = futures.pop(k).result()
                else:
                    prepared, seconds = decode(item)
            except Exception as exc:  # one input's failure must not stop the others
                failed(item, exc)
            else:
                net = shared_model()  # outside the try: a model that cannot be made stops the batch
                try:
                    rec = reconstruct(item.input, model=net, prepared=prepared, prepared_seconds=seconds, **ropts)
                    rec.save(root / item.name, force=True, **(save_options or {}))
                    item.status, item.gaussians = "done", len(rec.gaussians)
                except PartialOutputError as exc:  # saved (so done on a resume) but without an optional output
                    item.status, item.gaussians = "partial", len(rec.gaussians)
                    item.error = (str(exc).splitlines() or [type(exc).__name__])[0]
                except Exception as exc:
                    failed(item, exc)
            item.seconds = time.perf_counter() - start
            reporter.advance(task)
            write_json_atomic(root / "batch_report.json", {"items": [i.__dict__ for i in items]})
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    reporter.done(task)
    write_json_atomic(root / "batch_report.json", {"items": [i.__dict__ for i in items]})
    return items
