"""The preview sheet of a reconstruction: one picture of the run (``preview.png``).

Rows: the input views, their colourised depths, and four novel views along the fly-through path,
each with a caption, under a title line (model, number of Gaussians, views, time). Tiles are
scaled to a common height (``tile_height``, never below the views' own), so a 112-pixel model
still gives a readable sheet. Drawn with OpenCV (``cv2.putText``'s Hershey font needs no font
files), written atomically.

Why not matplotlib: it is not a runtime dependency, and a grid of images with captions is a few
array copies.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from structsplat.formats.depth import colorize_depth, robust_near_far
from structsplat.runtime.atomic import atomic_path

__all__ = ["compose_preview", "novel_view_indices", "write_preview"]

_BG = (24, 24, 24)
_FG = (235, 235, 235)
_DIM = (160, 160, 160)


def novel_view_indices(frames: int, count: int = 4) -> list[int]:
    """Frames of a fly-through shown in the sheet: ``count`` evenly spread, away from both ends."""
    if frames < 1:
        return []
    return sorted({min(frames - 1, int((i + 0.5) * frames / count)) for i in range(count)})


def _tile(img: np.ndarray, height: int, caption: str) -> np.ndarray:
    scale = height / img.shape[0]
    width = max(1, round(img.shape[1] * scale))
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    body = cv2.resize(np.ascontiguousarray(img), (width, height), interpolation=interp)
    bar = np.full((22, width, 3), _BG, np.uint8)
    cv2.putText(bar, caption[: max(4, width // 8)], (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.42, _DIM, 1, cv2.LINE_AA)
    return np.concatenate([body, bar], axis=0)


def _row(tiles: Sequence[np.ndarray], gap: int = 6) -> np.ndarray:
    height = max(t.shape[0] for t in tiles)
    parts = []
    for i, t in enumerate(tiles):
        if i:
            parts.append(np.full((height, gap, 3), _BG, np.uint8))
        pad = np.full((height - t.shape[0], t.shape[1], 3), _BG, np.uint8)
        parts.append(np.concatenate([t, pad], axis=0))
    return np.concatenate(parts, axis=1)


def compose_preview(views: Sequence[np.ndarray], depths: Sequence[np.ndarray], novel: Sequence[np.ndarray], *,
                    view_names: Sequence[str], title: str, tile_height: int = 220) -> np.ndarray:
    """The sheet as an RGB image.

    Args:
        views: input views, uint8 RGB, each [H, W, 3] [S]
        depths: their depth maps, float [H, W] [S]
        novel: novel views, uint8 RGB [F]
        view_names: captions of the views [S]
        title: the title line
        tile_height: height of every tile in pixels (at least the views' height)

    Returns:
        uint8 RGB [H_sheet, W_sheet, 3].
    """
    height = max(tile_height, max(v.shape[0] for v in views))
    near, far = robust_near_far(np.concatenate([np.asarray(d, np.float32).reshape(-1) for d in depths])[None])
    rows = [_row([_tile(v, height, f"view {n}") for v, n in zip(views, view_names, strict=True)]),
            _row([_tile(colorize_depth(np.asarray(d, np.float32), near, far), height, f"depth {n}")
                  for d, n in zip(depths, view_names, strict=True)])]
    if novel:
        rows.append(_row([_tile(f, height, f"novel view {i + 1}") for i, f in enumerate(novel)]))
    width = max(r.shape[1] for r in rows) + 16
    head = np.full((34, width, 3), _BG, np.uint8)
    cv2.putText(head, title, (8, 23), cv2.FONT_HERSHEY_SIMPLEX, 0.55, _FG, 1, cv2.LINE_AA)
    body = [head]
    for r in rows:
        pad = np.full((r.shape[0], width - r.shape[1], 3), _BG, np.uint8)
        body += [np.concatenate([np.full((r.shape[0], 8, 3), _BG, np.uint8), r, pad[:, 8:]], axis=1),
                 np.full((8, width, 3), _BG, np.uint8)]
    return np.concatenate(body, axis=0)


def write_preview(path: str | os.PathLike[str], views: Sequence[np.ndarray], depths: Sequence[np.ndarray],
                  novel: Sequence[np.ndarray], *, view_names: Sequence[str], title: str,
                  tile_height: int = 220) -> Path:
    """Write :func:`compose_preview` as a PNG, atomically (arguments as there)."""
    sheet = compose_preview(views, depths, novel, view_names=view_names, title=title, tile_height=tile_height)
    path = Path(path)
    with atomic_path(path) as tmp:
        ok, data = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
        if not ok:
            raise OSError(f"{path}: PNG encoding failed")
        Path(tmp).write_bytes(data.tobytes())
    return path
