"""The Gaussian files a scene folder holds, chosen with ``--export`` (``reconstruct``, ``render``).

========  ===================  ==================  ==========================================
format    file                 key in ``outputs``  writer
========  ===================  ==================  ==========================================
ply       ``gaussians.ply``    ``gaussians``       :func:`structsplat.formats.ply.write_ply`
spz       ``scene.spz``        ``spz``             :func:`structsplat.formats.spz.write_spz`
sog       ``scene.sog``        ``sog``             :func:`structsplat.formats.sog.write_sog`
========  ===================  ==================  ==========================================

``reconstruct`` writes ``ply,spz`` by default; ``render --export`` writes the chosen files into
its output folder.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from structsplat.types import Gaussians

__all__ = ["EXPORT_FORMATS", "DEFAULT_EXPORT", "EXPORT_FILES", "OUTPUT_KEYS", "parse_export", "write_exports"]

EXPORT_FORMATS = ("ply", "spz", "sog")
DEFAULT_EXPORT = ("ply", "spz")
EXPORT_FILES = {"ply": "gaussians.ply", "spz": "scene.spz", "sog": "scene.sog"}
OUTPUT_KEYS = {"ply": "gaussians", "spz": "spz", "sog": "sog"}


def parse_export(text: str | Sequence[str]) -> tuple[str, ...]:
    """The formats of an ``--export`` value, in the order of :data:`EXPORT_FORMATS`.

    Args:
        text: a comma list such as ``"ply,spz"`` (spaces and case ignored, repeats allowed), or
            a sequence of names

    Raises:
        ValueError: an unknown name, or no name at all (the message names the value).
    """
    names = text.split(",") if isinstance(text, str) else list(text)
    wanted = {n.strip().lower() for n in names if n.strip()}
    unknown = sorted(wanted - set(EXPORT_FORMATS))
    if unknown:
        raise ValueError(f"--export {text!r}: unknown format {', '.join(unknown)}; "
                         f"give a comma list of {', '.join(EXPORT_FORMATS)}")
    if not wanted:
        raise ValueError(f"--export {text!r}: give at least one of {', '.join(EXPORT_FORMATS)}")
    return tuple(f for f in EXPORT_FORMATS if f in wanted)


def write_exports(folder: str | os.PathLike[str], gaussians: Gaussians, formats: Sequence[str]) -> dict[str, str]:
    """Write the Gaussians into ``folder`` in each format (atomically, file by file).

    Args:
        folder: an existing folder
        gaussians: the scene [N]
        formats: names from :data:`EXPORT_FORMATS`

    Returns:
        output key -> file name (relative to ``folder``), in the order written.
    """
    folder = Path(folder)
    written: dict[str, str] = {}
    for fmt in parse_export(formats):
        name = EXPORT_FILES[fmt]
        if fmt == "ply":
            from structsplat.formats.ply import write_ply

            write_ply(folder / name, gaussians)
        elif fmt == "spz":
            from structsplat.formats.spz import write_spz

            write_spz(folder / name, gaussians)
        else:
            from structsplat.formats.sog import write_sog

            write_sog(folder / name, gaussians)
        written[OUTPUT_KEYS[fmt]] = name
    return written
