"""The preview sheet: views, depths and novel views where the caption says, at a readable size."""

from __future__ import annotations

import cv2
import numpy as np

from structsplat.outputs.preview import compose_preview, novel_view_indices, write_preview


def test_novel_views_spread_over_the_path():
    assert novel_view_indices(60) == [7, 22, 37, 52]
    assert novel_view_indices(3) == [0, 1, 2]
    assert novel_view_indices(0) == []


def test_sheet_holds_each_picture_scaled_to_the_tile_height(tmp_path):
    red = np.zeros((56, 98, 3), np.uint8)
    red[..., 0] = 255
    blue = np.zeros((56, 98, 3), np.uint8)
    blue[..., 2] = 255
    depth = np.tile(np.linspace(1, 3, 98, dtype=np.float32), (56, 1))
    green = np.zeros((56, 98, 3), np.uint8)
    green[..., 1] = 200
    sheet = compose_preview([red, blue], [depth, depth], [green] * 4, view_names=["a", "b"], title="t", tile_height=112)
    assert sheet.dtype == np.uint8 and sheet.shape[2] == 3
    # three rows of 112-pixel tiles (+ captions), widths doubled with the height
    rows = sheet[34:]
    first = rows[:112]
    assert (np.abs(first[:, 8:8 + 196].astype(int) - [255, 0, 0]).max(axis=2) < 2).mean() > 0.99
    assert (np.abs(first[:, 8 + 196 + 6:8 + 392 + 6].astype(int) - [0, 0, 255]).max(axis=2) < 2).mean() > 0.99
    depth_row = rows[112 + 22 + 8:112 + 22 + 8 + 112, 8:8 + 196].astype(int)
    assert depth_row[:, :20, 0].mean() > depth_row[:, -20:, 0].mean() + 60  # near is red, far is blue
    assert depth_row[:, :20, 2].mean() + 60 < depth_row[:, -20:, 2].mean()
    novel = rows[2 * (112 + 22 + 8):2 * (112 + 22 + 8) + 112]
    assert novel.shape[1] >= 4 * 196 and (novel[:, 8:8 + 196, 1] == 200).mean() > 0.99
    path = write_preview(tmp_path / "p.png", [red], [depth], [green], view_names=["a"], title="t")
    back = cv2.imread(str(path))
    assert back is not None and back.shape[0] > 220


def test_the_preview_title_counts_each_stage_once(tmp_path, monkeypatch):
    """SfM runs inside the decode stage: the title's seconds count it once, and leave the preview out."""
    from types import SimpleNamespace

    import torch

    import structsplat.outputs.preview as preview_module
    from structsplat.outputs.folder import stage_seconds, write_reconstruction_preview

    timings = {"load_model": 1.0, "decode": 6.0, "sfm": 5.0, "inference": 2.0, "refine": 10.0, "preview": 3.0}
    assert stage_seconds(timings) == 22.0 and stage_seconds(timings, leave_out=("preview",)) == 19.0
    titles = []
    monkeypatch.setattr(preview_module, "write_preview", lambda path, *a, title, **k: titles.append(title))
    rec = SimpleNamespace(model="m", gaussians=[0] * 7, frames=[0, 1], timings=timings,
                          views=torch.zeros(2, 3, 8, 8), depths=torch.ones(2, 8, 8),
                          cameras=SimpleNamespace(names=["a", "b"]))
    write_reconstruction_preview(tmp_path / "p.png", rec, [np.zeros((8, 8, 3), np.uint8)] * 4, None, None)
    assert titles == ["m | 7 Gaussians | 2 views | 19.0 s"]
